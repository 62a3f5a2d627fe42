# Eco-delta against a driver instead of the PID: every driver's Wh/km on a
# route and vehicle against the calm driver's on the same route and vehicle
# (the driver stage's `reference_driver: calm` gives every item the calm
# driver's profile as frame `reference_driver`; docs/insights.md,
# "Eco-delta"). The report ranks drivers and routes by that avoidable energy.
name: eco_vs_calm
description: Each driver against the calm driver on the demo's routes
output:
  dir: ../out/eco_vs_calm
valhalla:
  tiles: ../data/valhalla/helsinki
  dataset: 0154bf4c968ebf07
cache: ../data/cache
weather: ../data/weather/demo.csv
sources:
  - id: demo
    type: geojson
    path: ../data/routes/*.geojson
drivers:
  - id: calm
    model: ../models/sumo_calm.onnx
  - id: normal
    model: ../models/sumo_normal.onnx
  - id: aggressive
    model: ../models/sumo_aggressive.onnx
vehicles:
  - id: leaf
    preset: nissan_leaf_2016
  - id: model3
    preset: tesla_model3_sr_2019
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
  - id: driver
    type: driver
    after: [pid]
    reference_driver: calm
  - id: kinematics_predicted
    type: kinematics
    after: [driver]
    profile: predicted
  - id: energy_predicted
    type: energy
    after: [kinematics_predicted]
    profile: predicted
  # The calm driver's profile on this item's route, on this item's vehicle.
  - id: kinematics_calm
    type: kinematics
    after: [driver]
    profile: reference_driver
  - id: energy_calm
    type: energy
    after: [kinematics_calm]
    profile: reference_driver
  - id: eco
    type: eco
    after: [energy_predicted, energy_calm]
    profile: predicted
    reference: reference_driver
