# expect: 2:1: (document): missing required key `vehicles` (a list)
sources:
  - {id: c, type: drive_cycle, path: ../../../data/cycles/udds.csv}
stages:
  - {id: k, type: kinematics}
