# expect: 16:10: stages[6].id: stage `uncertainty` reads columns `ensemble.member` (i64, -), `ensemble.speed_mps` (f64, m/s), `ensemble.speed_ref_mps` (f64, m/s) but no geojson source or stage before it produces them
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
  - {id: driver, type: driver, after: [pid]}
  - {id: kin, type: kinematics, after: [driver], profile: predicted}
  - {id: energy, type: energy, after: [kin], profile: predicted}
  - {id: uncertainty, type: uncertainty, after: [energy], ensemble: true}
