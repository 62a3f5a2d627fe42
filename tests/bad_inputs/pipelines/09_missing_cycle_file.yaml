# expect: 5:11: sources[0].path: file not found:
sources:
  - id: c
    type: drive_cycle
    path: ../../../data/cycles/nonexistent.csv
vehicles:
  - {id: leaf, preset: nissan_leaf_2016}
stages:
  - {id: k, type: kinematics}
