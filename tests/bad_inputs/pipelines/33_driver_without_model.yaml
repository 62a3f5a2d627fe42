# expect: 7:6: drivers[1]: driver `nomodel` has no `model:`; stage `driver` (type driver) needs one per driver
valhalla: {url: "http://127.0.0.1:9", dataset: x}
sources:
  - {id: r, type: geojson, path: ../../../data/routes/urban_helsinki.geojson}
drivers:
  - {id: calm, model: ../../../models/calm.onnx}
  - {id: nomodel}
vehicles:
  - {id: leaf, preset: nissan_leaf_2016}
stages:
  - {id: features, type: features}
  - {id: reference, type: reference, after: [features]}
  - {id: pid, type: pid, after: [reference]}
  - {id: driver, type: driver, after: [pid]}
