# expect: 8:12: stages[0].after: invalid type: string "features", expected a sequence
sources:
  - {id: c, type: drive_cycle, path: ../../../data/cycles/udds.csv}
vehicles:
  - {id: v, preset: nissan_leaf_2016}
stages:
  - id: k
    after: features
    type: kinematics
