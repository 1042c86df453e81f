# The closed-loop counterpart of replay_coarse on the replay log's scenario.
name: closed_loop_coarse
description: >
  Closed-loop counterpart of the open-loop study replay_coarse, on the replay log's scenario
  (general motion, 320x240 image, f = 250 px), free camera, points mode, noise-free: 5 deg /
  5 % on ^dR_i, ^dt_i (random signs per seed) and focal lengths off by 10 % with the
  principal point at the centre (random signs per seed), crossed with the exact values,
  8 seeds, 1500 frames with no early stop. Methods as in replay_coarse. The path deviation
  from the exact run's path is the closed-loop counterpart of the open-loop drift.
scenarios:
  - ../scenarios/replay_demo.yaml
plant: free
overrides:
  camera.mode: points
  stop.max_iterations: 1500
  stop.error_tol: 0.0
  stop.stall_frames: 0
methods: [proposed, tensor-all, tensor-pose, 2.5d, ibvs]
perturbation:
  - type: coarse_pose
    rotation_deg: 5.0
    translation_frac: 0.05
    draw: random_signs
  - type: coarse_K
    focal_frac: 0.10
    principal_point: centre
    draw: random_signs
seeds: 8
figures: {keep: all}
report:
  metrics: [success_rate, status, err_T, err_R, path_length_m, path_deviation_m]
