# expect: 11:13: stages[1].after[0]: `after` names unknown stage `kinematic`; stages are: k, e
sources:
  - {id: c, type: drive_cycle, path: ../../../data/cycles/udds.csv}
vehicles:
  - {id: leaf, preset: nissan_leaf_2016}
stages:
  - id: k
    type: kinematics
  - id: e
    type: energy
    after: [kinematic]
