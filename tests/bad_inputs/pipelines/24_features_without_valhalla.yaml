# expect: 2:1: (document): stage `f` needs a `valhalla:` section (tiles: DIR or url: URL)
sources:
  - {id: r, type: geojson, path: ../../../data/routes/urban_helsinki.geojson}
vehicles:
  - {id: leaf, preset: nissan_leaf_2016}
stages:
  - {id: f, type: features}
