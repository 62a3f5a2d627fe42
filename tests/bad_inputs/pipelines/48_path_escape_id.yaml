# expect: 3:10: sources[0].id: source id `../../etc` must be
sources:
  - {id: ../../etc, type: drive_cycle, path: ../../../data/cycles/udds.csv}
vehicles:
  - {id: v, preset: nissan_leaf_2016}
stages:
  - {id: k, type: kinematics}
