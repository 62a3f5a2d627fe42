# expect: 11:16: stages[1].soc_start: soc_start 0.99 is outside [soc_min, soc_max] = [0.2, 0.95]
sources:
  - {id: c, type: drive_cycle, path: ../../../data/cycles/udds.csv}
vehicles:
  - {id: leaf, preset: nissan_leaf_2016}
stages:
  - id: k
    type: kinematics
  - id: e
    type: energy
    soc_start: 0.99
    after: [k]
