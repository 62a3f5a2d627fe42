# expect: 6:1: valhalla: give exactly one of `tiles:` (a dir made by `bev-batch valhalla build`) or `url:`
sources:
  - {id: r, type: geojson, path: ../../../data/routes/urban_helsinki.geojson}
vehicles:
  - {id: leaf, preset: nissan_leaf_2016}
valhalla:
  tiles: somewhere
  url: http://127.0.0.1:8002
stages:
  - {id: f, type: features}
