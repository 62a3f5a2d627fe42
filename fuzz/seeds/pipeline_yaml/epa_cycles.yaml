# The three EPA drive cycles × three BEV presets through VT-CPEM.
# Run: bev-batch run pipelines/epa_cycles.yaml
name: epa_cycles
description: UDDS, HWFET and US06 on the Nissan Leaf, Chevrolet Bolt and Tesla Model 3 presets
output:
  dir: ../out/epa_cycles
  trajectories: true
sources:
  - id: epa
    type: drive_cycle
    path: ../data/cycles/*.csv     # udds.csv, hwfet.csv, us06.csv → route ids udds, hwfet, us06
vehicles:
  - id: leaf
    preset: nissan_leaf_2016
  - id: bolt
    preset: chevrolet_bolt_2017
  - id: model3
    preset: tesla_model3_sr_2019
stages:
  - id: kinematics
    type: kinematics
    profile: cycle
  - id: energy
    type: energy
    after: [kinematics]
    profile: cycle
    soc_start: 0.95
