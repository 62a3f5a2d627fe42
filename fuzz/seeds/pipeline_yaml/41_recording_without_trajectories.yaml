# expect: 10:14: output.recording: the recording is built from the trajectories
sources:
  - {id: c, type: drive_cycle, path: ../../../data/cycles/udds.csv}
vehicles:
  - {id: v, preset: nissan_leaf_2016}
stages:
  - {id: k, type: kinematics}
output:
  trajectories: false
  recording: true
