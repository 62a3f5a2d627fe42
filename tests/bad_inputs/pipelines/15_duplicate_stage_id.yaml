# expect: 9:9: stages[1].id: duplicate stage id `k`
sources:
  - {id: c, type: drive_cycle, path: ../../../data/cycles/udds.csv}
vehicles:
  - {id: leaf, preset: nissan_leaf_2016}
stages:
  - id: k
    type: kinematics
  - id: k
    type: kinematics
