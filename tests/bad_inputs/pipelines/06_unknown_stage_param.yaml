# expect: 11:5: stages[1].soc_strat: unknown field `soc_strat`, expected one of `profile`, `soc_start`, `soc_min`, `soc_max`
sources:
  - {id: c, type: drive_cycle, path: ../../../data/cycles/udds.csv}
vehicles:
  - {id: leaf, preset: nissan_leaf_2016}
stages:
  - id: k
    type: kinematics
  - id: e
    type: energy
    soc_strat: 0.9
    after: [k]
