# copied from configs/studies/comparison.yaml
name: comparison
description: 'Section 6.1 comparison (Figs. 3-11): Table 1''s pure translation, large rotation (120 deg
  about z) and general motion; every method of the registry; noise-free, free camera, points mode. Gain
  rule: the proposed method keeps the scenarios'' k1 = 0.15, k2 = 0.3; every other method has one gain
  for all its error components (Method 1: lambda_v = lambda_w, as Benhimane & Malis write one lambda;
  Method 3: k_v = k_w), scaled so that its initial translational speed on the general-motion case equals
  the proposed method''s, 0.353 m/s (checked by tests/test_studies.py::test_comparison_gains_follow_the_rule).
  A run stops when the method''s own error falls below the scenario''s error_tol (1e-8), at most after
  the scenario''s max_iterations. `unneeded_rotation_rad` integrates |w_j| over the axes that needed no
  rotation (all three for pure translation, x and y for large rotation).

  '
scenarios:
- ../scenarios/pure_translation.yaml
- ../scenarios/large_rotation.yaml
- ../scenarios/general_motion.yaml
plant: free
overrides:
  camera.mode: points
  measurement.pixel_noise_std: 0.0
  controller.params.homography:
    lambda_v: 0.986
    lambda_w: 0.986
  controller.params.tensor-all:
    k: 0.331
  controller.params.tensor-pose:
    k_v: 0.441
    k_w: 0.441
  controller.params.2.5d:
    k: 0.214
  controller.params.ibvs:
    k: 0.365
  controller.params.pbvs:
    k: 0.423
methods:
- all
perturbation:
  type: none
seeds: 1
figures:
  keep: all
report:
  metrics:
  - success_rate
  - iterations
  - time_s
  - settle_time_s
  - path_length_m
  - path_ratio
  - line_deviation_m
  - translation_overshoot
  - rotation_overshoot_deg
  - max_speed_m_s
  - max_rate_rad_s
  - unneeded_rotation_rad
  - min_border_distance_px
  - err_T
  - err_R
  - err_I
