# The closed-loop counterpart of replay_noise: the same scenario as the shipped replay log
# (configs/scenarios/replay_demo.yaml: general motion, 320x240, f = 250 px), closed through
# the simulator with pixel noise, so that open-loop sensitivity can be set beside closed-loop
# robustness (README, "Open loop against closed loop").
name: closed_loop_noise
description: >
  Closed-loop counterpart of the open-loop study replay_noise, on the replay log's scenario
  (general motion, 320x240 image, f = 250 px) with a free camera in points mode: Gaussian
  pixel noise of sigma px on F_i and on every servo frame, the desired image exact (in the
  replay the taught views are the recorded ones), 5 seeds, 1500 frames with no early stop.
  Methods as in replay_noise.
scenarios:
  - ../scenarios/replay_demo.yaml
plant: free
overrides:
  camera.mode: points
  measurement.desired_noise_std: 0.0
  stop.max_iterations: 1500
  stop.error_tol: 0.0
  stop.stall_frames: 0
methods: [proposed, tensor-pose, 2.5d, ibvs]
perturbation:
  type: pixel_noise
  sigma_px: [0.0, 0.5, 1.0]
seeds: 5
figures: {keep: none}
report:
  pivot: {columns: sigma_px, values: [err_T, err_R, status]}
  metrics: [success_rate, status, err_T, err_R, err_I]
