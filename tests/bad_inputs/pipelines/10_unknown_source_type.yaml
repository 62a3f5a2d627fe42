# expect: 4:11: sources[0].type: unknown source type `cycle`; valid types are: drive_cycle, geojson, od_pairs, od_generate
sources:
  - id: c
    type: cycle
    path: ../../../data/cycles/udds.csv
vehicles:
  - {id: leaf, preset: nissan_leaf_2016}
stages:
  - {id: k, type: kinematics}
