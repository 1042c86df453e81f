# Section 6.2.3, Fig. 14: robustness to a coarse ^dR_i and ^dt_i.
name: coarse_pose
description: >
  Section 6.2.3 (Fig. 14): 5 deg about each axis added to ^dR_i (theta-u vector) and 5 % of
  |^dt_i| added to each axis of the unit ^dt_i (then renormalised) before Algorithm 1 designs
  F* from them, so that ^dR_* = ^dR_i is biased too. All 64 sign patterns ("coarse", pooled
  in the table; each pattern is a row of runs.csv) against the exact pose, noise-free and
  with 0.5 px pixel noise, general motion, free camera, 1500 frames (50 s). The methods that
  depend on F*: proposed, Method 2 (tensor-all) and Method 3 (tensor-pose).
scenarios:
  - ../scenarios/general_motion.yaml
plant: free
overrides:
  stop.max_iterations: 1500
methods: [proposed, tensor-all, tensor-pose]
perturbation:
  - type: coarse_pose
    rotation_deg: 5.0
    translation_frac: 0.05
    draw: patterns
  - type: pixel_noise
    sigma_px: [0.0, 0.5]
seeds: 1
figures: {keep: all}
report:
  metrics: [success_rate, status, iterations, err_T, err_R, final_dx_m, final_dy_m, final_dz_m,
            final_rx_deg, final_ry_deg, final_rz_deg, path_length_m, path_deviation_m]
  paper:
    match: {pose_error: coarse}
    note: >
      The paper's final positioning error of its real-robot run with a coarse ^dR_i, ^dt_i
      (Fig. 14): [0.003 m, -0.002 m, 0.016 m, -0.011 deg, -0.016 deg, 0.001 deg], i.e.
      e_T = 0.0164 m and e_R = 3.4e-4 rad, with real image noise and one unknown sign pattern.
      Ours: the mean over the 64 sign patterns.
    values:
      proposed: {final_dx_m: 0.003, final_dy_m: -0.002, final_dz_m: 0.016,
                 final_rx_deg: -0.011, final_ry_deg: -0.016, final_rz_deg: 0.001,
                 err_T: 0.0164, err_R: 0.00034}
