# copied from configs/studies/replay_coarse.yaml
name: replay_coarse
description: 'Open-loop replay of the shipped arm run datasets/replay_demo.proposed.mcap (150 frames recorded
  by the proposed method) under the calibration errors of sections 6.2.3 and 6.2.4: the reference regenerated
  from the recorded teach views with 5 deg about each axis added to ^dR_i and 5 % of |^dt_i| to each axis
  of ^dt_i (one random sign pattern of the 64 per seed), and the recorded pixels normalised with focal
  lengths off by 10 % (random signs per seed) and the principal point at the image centre, crossed with
  each other and with the exact values. Methods: the proposed method, Method 2 (tensor-all) and Method
  3 (tensor-pose), which depend on F*, and Method 4 (2.5d) and point IBVS, which do not (a coarse pose
  leaves them unchanged: zero deviation). Deviations against each method''s replay with the exact values.
  No simulation runs.

  '
replay:
  logs:
  - ../../datasets/replay_demo.proposed.mcap
methods:
- proposed
- tensor-all
- tensor-pose
- 2.5d
- ibvs
perturbation:
- type: coarse_pose
  rotation_deg: 5.0
  translation_frac: 0.05
  draw: random_signs
- type: coarse_K
  focal_frac: 0.1
  principal_point: centre
  draw: random_signs
seeds: 8
report:
  closed_loop: reports/closed_loop_coarse
  metrics:
  - status
  - twist_dev_rms
  - twist_dev_max
  - v_dev_rms
  - w_dev_rms
  - error_dev_rms
  - drift_translation_m
  - drift_rotation_rad
  - max_drift_translation_m
  - max_drift_rotation_rad
