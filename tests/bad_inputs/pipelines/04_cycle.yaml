# expect: 9:5: stages[0].after: cyclic dependency in the chain [ k -> e -> k ]
sources:
  - {id: c, type: drive_cycle, path: ../../../data/cycles/udds.csv}
vehicles:
  - {id: leaf, preset: nissan_leaf_2016}
stages:
  - id: k
    type: kinematics
    after: [e]
  - id: e
    type: energy
    after: [k]
