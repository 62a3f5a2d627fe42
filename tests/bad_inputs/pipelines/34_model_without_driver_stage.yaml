# expect: 8:23: drivers[0].model: driver `calm` has a model but no stage of type `driver` runs it (add one after `pid`)
# expect: 9:24: drivers[1].model: driver model file `../../../models/ghost.onnx` not found
# expect: 9:24: drivers[1].model: driver `ghost` has a model but no stage of type `driver` runs it (add one after `pid`)
valhalla: {url: "http://127.0.0.1:9", dataset: x}
sources:
  - {id: r, type: geojson, path: ../../../data/routes/urban_helsinki.geojson}
drivers:
  - {id: calm, model: ../../../models/calm.onnx}
  - {id: ghost, model: ../../../models/ghost.onnx}
vehicles:
  - {id: leaf, preset: nissan_leaf_2016}
stages:
  - {id: features, type: features}
  - {id: reference, type: reference, after: [features]}
  - {id: pid, type: pid, after: [reference]}
