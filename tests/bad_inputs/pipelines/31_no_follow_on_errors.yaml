# expect: 10:16: stages[1].soc_start: invalid type: string "full", expected f64
sources:
  - {id: c, type: drive_cycle, path: ../../../data/cycles/udds.csv}
vehicles:
  - {id: leaf, preset: nissan_leaf_2016}
stages:
  - {id: k, type: kinematics}
  - id: e
    type: energy
    soc_start: full
    after: [k]
  - {id: e2, type: energy, profile: cycle, soc_start: 0.9, after: [e]}
