# expect: 5:9: vehicles[0].id: vehicle id `my leaf` must be 1–64 characters
sources:
  - {id: c, type: drive_cycle, path: ../../../data/cycles/udds.csv}
vehicles:
  - id: my leaf
    preset: nissan_leaf_2016
stages:
  - {id: k, type: kinematics}
