# Trained driver models (SUMO personas on the Helsinki network, docs/driver-training.md)
# on the demo's urban route. `bev-batch ingest` and
# `bev-batch evaluate` also read this file: its Valhalla, cache and
# route-phase stages process recorded trips, its drivers name the
# personalized model of each driver id, its first vehicle is the one the
# evaluation's Wh/km are computed for.
name: drivers_helsinki
description: Personalized BiLSTM drivers (trained on SUMO EIDM personas) vs the generic model and the PID
output:
  dir: ../out/drivers_helsinki
valhalla:
  tiles: ../data/valhalla/helsinki
  dataset: 0154bf4c968ebf07
cache: ../data/cache/drivers   # gitignored: one entry per ingested trip
sources:
  - id: demo
    type: geojson
    path: ../data/routes/urban_helsinki.geojson
drivers:
  - id: calm
    model: ../models/sumo_calm.onnx
  - id: normal
    model: ../models/sumo_normal.onnx
  - id: aggressive
    model: ../models/sumo_aggressive.onnx
  - id: generic
    model: ../models/generic.onnx
vehicles:
  - id: leaf
    preset: nissan_leaf_2016
stages:
  - id: features
    type: features
  - id: reference
    type: reference
    after: [features]
    turn_angle_deg: 60
    curvature_threshold: 11
  - id: pid
    type: pid
    after: [reference]
    h_s: 0.01
  - id: kinematics
    type: kinematics
    after: [pid]
    profile: pid
  - id: energy
    type: energy
    after: [kinematics]
    profile: pid
  - id: driver
    type: driver
    after: [pid]
    cutoff_per_m: 0.1
    batch_size: 512
  - id: kinematics_predicted
    type: kinematics
    after: [driver]
    profile: predicted
  - id: energy_predicted
    type: energy
    after: [kinematics_predicted]
    profile: predicted
