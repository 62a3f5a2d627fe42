# expect: 8:18: vehicles[0].set.eta_motor: an efficiency must be in (0, 1], found 1.2
sources:
  - {id: c, type: drive_cycle, path: ../../../data/cycles/udds.csv}
vehicles:
  - id: leaf
    preset: nissan_leaf_2016
    set:
      eta_motor: 1.2
stages:
  - {id: k, type: kinematics}
