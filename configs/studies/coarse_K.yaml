# Section 6.2.4, Fig. 15: robustness to coarse intrinsics K.
name: coarse_K
description: >
  Section 6.2.4 (Fig. 15): the controller believes the principal point is the image centre
  (320, 240) px while the true one is (334, 229) px, and focal lengths off by 10 % (the four
  sign patterns of (fx, fy)), against the true K. Method 4 (2.5d) and the proposed method,
  general motion, free camera, noise-free. `path_deviation_m` is the largest distance of the
  camera path from the path with the true K (the paper's Fig. 15 comparison).
scenarios:
  - path: ../scenarios/general_motion.yaml
    overrides:
      # an off-centre true principal point, so that "the image centre" is a coarse guess
      camera.cx: 334.0
      camera.cy: 229.0
plant: free
methods: [2.5d, proposed]
perturbation:
  type: coarse_K
  focal_frac: 0.10
  principal_point: centre
  draw: patterns
seeds: 1
figures: {keep: all}
report:
  metrics: [success_rate, status, iterations, err_T, err_R, err_I, path_length_m, path_ratio,
            path_deviation_m, min_border_distance_px]
