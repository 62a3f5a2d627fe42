# expect: 2:1: YAML syntax error: duplicate entry with key "stages"
sources:
  - {id: c, type: drive_cycle, path: ../../../data/cycles/udds.csv}
vehicles:
  - {id: v, preset: nissan_leaf_2016}
stages:
  - {id: k, type: kinematics}
stages:
  - {id: e, type: energy}
