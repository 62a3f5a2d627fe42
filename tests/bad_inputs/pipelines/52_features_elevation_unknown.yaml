# expect: 8:47: stages[0].elevation: unknown variant `srtm`, expected `dem` or `flat`
valhalla: {url: "http://127.0.0.1:9", dataset: x}
sources:
  - {id: r, type: geojson, path: ../../../data/routes/urban_helsinki.geojson}
vehicles:
  - {id: leaf, preset: nissan_leaf_2016}
stages:
  - {id: features, type: features, elevation: srtm}
