# expect: 9:9: stages[1].id: columns `cycle.dt_s` (f64, s), `cycle.speed_mean_mps` (f64, m/s), `cycle.accel_mps2` (f64, m/s²), `cycle.distance_m` (f64, m) written by both `k` and `k2`
sources:
  - {id: c, type: drive_cycle, path: ../../../data/cycles/udds.csv}
vehicles:
  - {id: leaf, preset: nissan_leaf_2016}
stages:
  - id: k
    type: kinematics
  - id: k2
    type: kinematics
