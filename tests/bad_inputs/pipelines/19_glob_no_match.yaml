# expect: 3:38: sources[0].path: glob
sources:
  - {id: c, type: drive_cycle, path: ../../../data/cycles/*.tsv}
vehicles:
  - {id: leaf, preset: nissan_leaf_2016}
stages:
  - {id: k, type: kinematics}
