# How `bev-batch ingest` turns recorded trips into training data (docs/driver-training.md):
# the Valhalla, the cache and the route-phase stages
# (features → reference → PID) that every ingested trip goes through, the
# same settings as pipelines/drivers_helsinki.yaml, whose drivers are then
# trained on the result. Run on its own, it computes the PID profile of
# the demo's urban route.
name: driver_data
description: Route phase for recorded trips (map matching, reference velocity, PID)
output:
  dir: ../out/driver_data
valhalla:
  tiles: ../data/valhalla/helsinki
  dataset: 0154bf4c968ebf07
cache: ../data/cache/drivers   # gitignored: one entry per ingested trip
sources:
  - id: demo
    type: geojson
    path: ../data/routes/urban_helsinki.geojson
vehicles:
  - id: leaf
    preset: nissan_leaf_2016
stages:
  - id: features
    type: features
    shape_match: map_snap   # GPS traces: HMM map matching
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
