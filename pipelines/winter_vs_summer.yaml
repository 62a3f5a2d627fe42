# The demo's routes and drivers in three climates: a Helsinki winter day
# (−10 °C: the cabin heater draws ~3.5 kW and the air is denser), a mild day
# (no heating or cooling) and a hot summer day (32 °C: air conditioning).
# The climate is the vehicle's `ambient_temperature_c` (docs/energy-model.md,
# "Climate"); a source's `temperature_c:` or a `weather:` table would set it
# per route instead.
name: winter_vs_summer
description: The same routes, drivers and car at −10 °C, 20 °C and 32 °C
output:
  dir: ../out/winter_vs_summer
valhalla:
  tiles: ../data/valhalla/helsinki
  dataset: 0154bf4c968ebf07
cache: ../data/cache
sources:
  - id: demo
    type: geojson
    path: ../data/routes/*.geojson
drivers:
  - id: calm
    model: ../models/sumo_calm.onnx
  - id: aggressive
    model: ../models/sumo_aggressive.onnx
vehicles:
  - id: leaf_winter
    preset: nissan_leaf_2016
    set: {ambient_temperature_c: -10}
  - id: leaf_mild
    preset: nissan_leaf_2016
    set: {ambient_temperature_c: 20}
  - id: leaf_summer
    preset: nissan_leaf_2016
    set: {ambient_temperature_c: 32}
stages:
  - id: features
    type: features
  - id: reference
    type: reference
    after: [features]
  - id: pid
    type: pid
    after: [reference]
  - id: driver
    type: driver
    after: [pid]
  - id: kinematics
    type: kinematics
    after: [driver]
    profile: predicted
  - id: energy
    type: energy
    after: [kinematics]
    profile: predicted
  - id: attribution
    type: attribution
    after: [energy]
    profile: predicted
