# expect: bad_vehicle.yaml:5:59: rolling.c1_speed_unit: unknown variant `mph`, expected `kph` or `mps`
sources:
  - {id: c, type: drive_cycle, path: ../../../data/cycles/udds.csv}
vehicles:
  - {id: v, path: bad_vehicle.yaml}
stages:
  - {id: k, type: kinematics}
