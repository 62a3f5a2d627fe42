# expect: 6:13: vehicles[0].preset: unknown vehicle preset `nissan_leaf`; presets are: nissan_leaf_2016, chevrolet_bolt_2017, tesla_model3_sr_2019
sources:
  - {id: c, type: drive_cycle, path: ../../../data/cycles/udds.csv}
vehicles:
  - id: leaf
    preset: nissan_leaf
stages:
  - {id: k, type: kinematics}
