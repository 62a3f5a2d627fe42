# expect: 6:1: stagse: unknown key `stagse`; valid keys are: name, description, output, sources, drivers, vehicles, stages, valhalla, cache
sources:
  - {id: c, type: drive_cycle, path: ../../../data/cycles/udds.csv}
vehicles:
  - {id: leaf, preset: nissan_leaf_2016}
stagse:
  - {id: k, type: kinematics}
