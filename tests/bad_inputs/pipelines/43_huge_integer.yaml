# expect: 9:12: YAML syntax error: valhalla.retries: invalid type: integer
sources:
  - {id: c, type: drive_cycle, path: ../../../data/cycles/udds.csv}
vehicles:
  - {id: v, preset: nissan_leaf_2016}
stages:
  - {id: k, type: kinematics}
valhalla:
  retries: 99999999999999999999999
  tiles: ../../../data/valhalla/helsinki
