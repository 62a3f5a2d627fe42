# expect: 4:9: YAML syntax error: did not find expected ',' or '}', while parsing a flow mapping at line 3 column 5
sources:
  - {id: c, type: drive_cycle, path: ../../../data/cycles/udds.csv
vehicles:
  - {id: leaf, preset: nissan_leaf_2016}
stages:
  - {id: k, type: kinematics}
