# expect: 9:3: output.pdf: unknown field `pdf`
sources:
  - {id: c, type: drive_cycle, path: ../../../data/cycles/udds.csv}
vehicles:
  - {id: v, preset: nissan_leaf_2016}
stages:
  - {id: k, type: kinematics}
output:
  pdf: true
