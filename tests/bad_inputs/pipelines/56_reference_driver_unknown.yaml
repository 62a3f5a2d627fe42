# expect: 14:64: stages[3].reference_driver: `reference_driver: eco` is not one of the drivers (calm, aggressive)
valhalla: {url: "http://127.0.0.1:9", dataset: x}
sources:
  - {id: r, type: geojson, path: ../../../data/routes/urban_helsinki.geojson}
drivers:
  - {id: calm, model: ../../../models/sumo_calm.onnx}
  - {id: aggressive, model: ../../../models/sumo_aggressive.onnx}
vehicles:
  - {id: leaf, preset: nissan_leaf_2016}
stages:
  - {id: features, type: features}
  - {id: reference, type: reference, after: [features]}
  - {id: pid, type: pid, after: [reference]}
  - {id: driver, type: driver, after: [pid], reference_driver: eco}
