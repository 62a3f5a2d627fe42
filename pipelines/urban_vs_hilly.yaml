# The paper's comparison: an urban Helsinki route through traffic signals, a
# hilly route over the SYNTHETIC terrain (a generated 50 m hill: no real DEM
# can be fetched here), and the fastest road of the region (40 km/h).
# Features come from a local Valhalla built by `just tiles`; they are cached
# in data/cache, so a run with the committed cache sends no request.
name: urban_vs_hilly
description: Urban vs hilly vs fastest road, reference velocity → PID → driver models → VT-CPEM
output:
  dir: ../out/urban_vs_hilly
valhalla:
  tiles: ../data/valhalla/helsinki
  dataset: 0154bf4c968ebf07
cache: ../data/cache
# Ambient temperature per route (°C): a mild day, so no cabin heating or
# cooling; the air density is that of 20 °C. `just winter` runs these routes
# at −10, 20 and 32 °C (docs/insights.md, "Climate").
weather: ../data/weather/demo.csv
sources:
  - id: demo
    type: geojson
    path: ../data/routes/*.geojson   # urban_helsinki, hilly_synthetic, fastest_road
# Two drivers: models trained by `bev-batch train` on SUMO persona traces
# (EIDM calm and aggressive, fine-tuned from the generic model; docs/driver-training.md).
# The analytic personas of earlier versions are still
# shipped (models/calm.onnx, brisk.onnx) and used by fleet_helsinki.yaml.
# Each driver's ensemble: two more restarts of its training (seeds 8 and 9,
# `just train`), run beside the model by the driver stage's `ensemble: true`;
# the uncertainty stage spreads its draws over the three.
drivers:
  - id: calm
    model: ../models/sumo_calm.onnx
    ensemble: [../models/sumo_calm.r1.onnx, ../models/sumo_calm.r2.onnx]
  - id: aggressive
    model: ../models/sumo_aggressive.onnx
    ensemble: [../models/sumo_aggressive.r1.onnx, ../models/sumo_aggressive.r2.onnx]
vehicles:
  - id: leaf
    preset: nissan_leaf_2016
  - id: model3
    preset: tesla_model3_sr_2019
  # The Leaf fitted to its EPA dyno energy by `just calibrate`
  # (docs/calibration.md): lower road load and auxiliaries (the dyno runs
  # with accessories off) than the paper's Leaf above.
  - id: leaf_epa
    path: ../data/vehicles/nissan_leaf_2016_epa.yaml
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
    ensemble: true
  - id: kinematics_predicted
    type: kinematics
    after: [driver]
    profile: predicted
  - id: energy_predicted
    type: energy
    after: [kinematics_predicted]
    profile: predicted
  # The driver's Wh/km against the PID profile's on the same route and
  # vehicle, and the 100 m segment where the driver used the most extra.
  - id: eco
    type: eco
    after: [energy, energy_predicted]
  # What each profile's energy goes to, by cause (stops at signals, stop
  # signs, yields and junctions; curves; speeding; style against the PID;
  # grade; auxiliaries while standing; the base), each against a
  # counterfactual the engine computes; the parts add up to the total.
  - id: attribution
    type: attribution
    after: [energy_predicted]
    profile: predicted
  - id: attribution_pid
    type: attribution
    after: [energy]
    profile: pid
  # P10/P50/P90 of Wh/km and SOC at arrival over 100 seeded draws of the
  # signals (stopped at with the driver's learned share, braking and standing
  # time), the auxiliary load, the payload and the driver's model (its
  # ensemble's members in turn).
  - id: uncertainty
    type: uncertainty
    after: [energy_predicted]
    profile: predicted
    draws: 100
    ensemble: true
