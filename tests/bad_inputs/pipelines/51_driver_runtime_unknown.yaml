# expect: 13:74: stages[3].runtime: unknown variant `gpu`, expected one of `auto`, `native`, `ort`
valhalla: {url: "http://127.0.0.1:9", dataset: x}
sources:
  - {id: r, type: geojson, path: ../../../data/routes/urban_helsinki.geojson}
drivers:
  - {id: calm, model: ../../../models/sumo_calm.onnx}
vehicles:
  - {id: leaf, preset: nissan_leaf_2016}
stages:
  - {id: features, type: features}
  - {id: reference, type: reference, after: [features]}
  - {id: pid, type: pid, after: [reference]}
  - {id: driver, type: driver, after: [pid], cutoff_per_m: 0.1, runtime: gpu}
