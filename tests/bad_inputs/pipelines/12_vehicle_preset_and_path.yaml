# expect: 5:5: vehicles[0]: a vehicle needs exactly one of `preset:` or `path:`
sources:
  - {id: c, type: drive_cycle, path: ../../../data/cycles/udds.csv}
vehicles:
  - id: leaf
    preset: nissan_leaf_2016
    path: ../../../data/vehicles/nissan_leaf_2016.yaml
stages:
  - {id: k, type: kinematics}
