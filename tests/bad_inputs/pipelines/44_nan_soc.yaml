# expect: 11:16: stages[1].soc_start: expected a fraction in [0, 1], found NaN
sources:
  - {id: c, type: drive_cycle, path: ../../../data/cycles/udds.csv}
vehicles:
  - {id: v, preset: nissan_leaf_2016}
stages:
  - {id: k, type: kinematics}
  - id: e
    type: energy
    after: [k]
    soc_start: .nan
