# copied from configs/studies/replay_noise.yaml
name: replay_noise
description: 'Open-loop replay of the shipped arm run datasets/replay_demo.proposed.mcap (DART UR5, 320x240
  rendered images, blob tracking, 150 frames recorded by the proposed method): Gaussian noise of sigma
  px is added to the recorded pixels of every frame, and the proposed method, Method 3 (tensor-pose),
  Method 4 (2.5d) and point IBVS recompute their twists on the same recorded camera path. Deviations are
  measured against each method''s own replay without noise (for proposed, the logged twist, reproduced
  bit for bit); the drift is the deviation integrated on SE(3) over the 5 s horizon. No simulation runs.

  '
replay:
  logs:
  - ../../datasets/replay_demo.proposed.mcap
methods:
- proposed
- tensor-pose
- 2.5d
- ibvs
perturbation:
  type: pixel_noise
  sigma_px:
  - 0.0
  - 0.5
  - 1.0
seeds: 5
report:
  closed_loop: reports/closed_loop_noise
  metrics:
  - twist_dev_rms
  - twist_dev_max
  - v_dev_rms
  - w_dev_rms
  - error_dev_rms
  - drift_translation_m
  - drift_rotation_rad
  - max_drift_translation_m
  - max_drift_rotation_rad
