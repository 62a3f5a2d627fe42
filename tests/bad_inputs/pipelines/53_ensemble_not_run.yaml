# expect: 6:55: drivers[0].ensemble: driver `calm` has `ensemble:` models but stage `driver` does not run them (give it `ensemble: true`)
valhalla: {url: "http://127.0.0.1:9", dataset: x}
sources:
  - {id: r, type: geojson, path: ../../../data/routes/urban_helsinki.geojson}
drivers:
  - {id: calm, model: ../../../models/sumo_calm.onnx, ensemble: [../../../models/sumo_calm.onnx]}
vehicles:
  - {id: leaf, preset: nissan_leaf_2016}
stages:
  - {id: features, type: features}
  - {id: reference, type: reference, after: [features]}
  - {id: pid, type: pid, after: [reference]}
  - {id: driver, type: driver, after: [pid]}
