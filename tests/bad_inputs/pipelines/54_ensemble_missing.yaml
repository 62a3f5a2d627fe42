# expect: 8:6: drivers[1]: driver `aggressive` has no `ensemble:` models; stage `driver` has `ensemble: true`
# expect: 7:98: drivers[0].ensemble[1]: ensemble model file `../../../models/no_such.r2.onnx` not found
valhalla: {url: "http://127.0.0.1:9", dataset: x}
sources:
  - {id: r, type: geojson, path: ../../../data/routes/urban_helsinki.geojson}
drivers:
  - {id: calm, model: ../../../models/sumo_calm.onnx, ensemble: [../../../models/sumo_calm.onnx, ../../../models/no_such.r2.onnx]}
  - {id: aggressive, model: ../../../models/sumo_aggressive.onnx}
vehicles:
  - {id: leaf, preset: nissan_leaf_2016}
stages:
  - {id: features, type: features}
  - {id: reference, type: reference, after: [features]}
  - {id: pid, type: pid, after: [reference]}
  - {id: driver, type: driver, after: [pid], ensemble: true}
