# expect: 7:8: valhalla.url: expected an http:// URL (TLS is not built in), found `https://valhalla.example/`
sources:
  - {id: r, type: geojson, path: ../../../data/routes/urban_helsinki.geojson}
vehicles:
  - {id: leaf, preset: nissan_leaf_2016}
valhalla:
  url: https://valhalla.example/
  dataset: x
stages:
  - {id: f, type: features}
