# expect: 8:7: vehicles[0].set.mass: `mass` is not a vehicle parameter of preset:nissan_leaf_2016
sources:
  - {id: c, type: drive_cycle, path: ../../../data/cycles/udds.csv}
vehicles:
  - id: leaf
    preset: nissan_leaf_2016
    set:
      mass: 1600
stages:
  - {id: k, type: kinematics}
