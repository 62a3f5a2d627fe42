# expect: 19:5: stages[5].after: stage `driver` (type driver) runs once per route and driver, before the per-vehicle stages; it cannot come 
# expect: 20:19: stages[5].cutoff_per_m: expected 0 < cutoff < 0.5 cycles/m (Nyquist), found 0.7
# expect: 21:17: stages[5].batch_size: expected 1–65536 windows, found 0
valhalla: {url: "http://127.0.0.1:9", dataset: x}
sources:
  - {id: r, type: geojson, path: ../../../data/routes/urban_helsinki.geojson}
drivers:
  - {id: calm, model: ../../../models/calm.onnx}
vehicles:
  - {id: leaf, preset: nissan_leaf_2016}
stages:
  - {id: features, type: features}
  - {id: reference, type: reference, after: [features]}
  - {id: pid, type: pid, after: [reference]}
  - {id: kinematics, type: kinematics, after: [pid], profile: pid}
  - {id: energy, type: energy, after: [kinematics], profile: pid}
  - id: driver
    type: driver
    after: [pid, energy]
    cutoff_per_m: 0.7
    batch_size: 0
