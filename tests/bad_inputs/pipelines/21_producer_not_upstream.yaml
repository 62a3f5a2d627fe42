# expect: 7:9: stages[0].id: stage `e` reads columns `cycle.dt_s` (f64, s), `cycle.speed_mean_mps` (f64, m/s), `cycle.accel_mps2` (f64, m/s²), `cycle.distance_m` (f64, m) but no drive_cycle source or stage before it produces them; written by `k`: add to `after:`
sources:
  - {id: c, type: drive_cycle, path: ../../../data/cycles/udds.csv}
vehicles:
  - {id: leaf, preset: nissan_leaf_2016}
stages:
  - id: e
    type: energy
  - id: k
    type: kinematics
