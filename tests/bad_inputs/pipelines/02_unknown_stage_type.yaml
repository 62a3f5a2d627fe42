# expect: 8:11: stages[0].type: unknown stage type `kinematic`; valid types are: features, reference, pid, driver, kinematics, energy, eco, attribution, uncertainty
sources:
  - {id: c, type: drive_cycle, path: ../../../data/cycles/udds.csv}
vehicles:
  - {id: leaf, preset: nissan_leaf_2016}
stages:
  - id: k
    type: kinematic
