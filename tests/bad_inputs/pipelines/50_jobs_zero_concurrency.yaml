# expect: 9:16: valhalla.concurrency: expected 1 to 64 requests in flight, found 0
sources:
  - {id: c, type: drive_cycle, path: ../../../data/cycles/udds.csv}
vehicles:
  - {id: v, preset: nissan_leaf_2016}
stages:
  - {id: k, type: kinematics}
valhalla:
  concurrency: 0
  tiles: ../../../data/valhalla/helsinki
