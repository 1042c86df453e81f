# Beyond the paper: delay margins. Measurement latency of 0-4 frames (tfvs_cli/world/latency.py)
# crossed with a gain scale that multiplies every loop gain of a method (controller.gain_scale,
# control.registry.LOOP_GAINS); the largest converging scale per method and delay is compared
# with the first-order loop x_{k+1} = x_k - g x_{k-d} (stable for g < 2 sin(pi/(2(2d+1))))
# and with the continuous lambda tau < pi/2 (tfvs_cli/reports/figures/delay.py).
name: delay_margins
description: >
  Delay margins: for each method and a measurement delay of 0-4 frames (33-133 ms at 30 Hz,
  no jitter), the largest gain scale at which the loop still converges and its final error,
  against the first-order-loop bounds. Shipped gains times the scale: proposed k1 = 0.15,
  k2 = 0.3 (k3 = 1 unscaled); tensor-pose k_v = k_w = 0.3; IBVS (mean depth), PBVS (estimated
  pose), 2.5D k = 0.3. Noise-free (no pixel noise on any view), free camera, points mode,
  one seed. Two starts: Table 1's general motion (0.85 m, 47 deg) and the same error scaled
  by 1/10 (near_goal: 8.5 cm, 4.7 deg), where the loop is close to linear. Up to 3000
  frames (100 s); a run stops early when the method's own error falls below 1e-8.
scenarios:
  - ../scenarios/general_motion.yaml
  - path: ../scenarios/general_motion.yaml
    label: near_goal
    overrides:
      initial_error.translation_m: [-0.057, 0.053, 0.030]
      initial_error.rotation_deg: [3.1, 2.4, 2.7]
plant: free
overrides:
  camera.mode: points
  measurement.pixel_noise_std: 0.0
  measurement.desired_noise_std: 0.0
methods: [proposed, tensor-pose, ibvs, pbvs, 2.5d]
perturbation:
  type: latency
  frames: [0, 1, 2, 3, 4]
  jitter_frames: 0
  # 2^(k/2) up to 8, then 2^(k/4) up to 512: the boundary resolved to 19 %
  gain_scales: [1, 1.4142, 2, 2.8284, 4, 5.6569, 8, 9.5137, 11.31, 13.45, 16, 19.03, 22.63,
                26.91, 32, 38.05, 45.25, 53.82, 64, 76.11, 90.51, 107.63, 128, 152.22, 181.02,
                215.27, 256, 304.44, 362.04, 430.54, 512]
seeds: 1
executor: {type: processes, workers: 2}
figures: {keep: none}
report:
  metrics: [success_rate, status, iterations, err_T, err_R, err_I, min_border_distance_px]
