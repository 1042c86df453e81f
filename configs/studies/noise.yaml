# Section 6.2.1 / Table 2 under the paper's protocol: robustness to image noise.
name: noise
description: >
  Section 6.2.1 (Table 2) under the paper's protocol: the desired image m_d is exact (ViSP's
  simulations compute s* from the desired pose: measurement.desired_noise_std = 0), and
  Gaussian pixel noise of sigma px is added to the initial view F_i and to every servo frame.
  General motion, free camera, points mode, 50 seeds, 1500 frames (50 s at 30 Hz) with no
  early stop: long enough that every method's noise-free run ends below 1e-6 m (the last
  one, tensor-pose, passes 1e-6 m at frame 1415). Methods: the proposed method, Method 3
  (tensor-pose), Method 4 (2.5d), the proposed method with "real" reference points captured
  at F* (exact, like m_d), point IBVS, and the `recommended` preset (design-gn estimator,
  30 averaged teach frames, Sampson-refined ^dR_i, ^dt_i). Every method keeps its default
  gains. The realistic protocol, with noise on m_d as well, is the study `noise_realistic`.
scenarios:
  - ../scenarios/general_motion.yaml
plant: free
overrides:
  camera.mode: points
  measurement.desired_noise_std: 0.0
  stop.max_iterations: 1500
  stop.error_tol: 0.0
methods:
  - proposed
  - tensor-pose
  - 2.5d
  - {label: proposed-real, method: proposed, overrides: {reference.real_points: true}}
  - ibvs
  - {label: recommended, method: proposed, preset: recommended}
perturbation:
  type: pixel_noise
  sigma_px: [0.0, 0.5, 1.0, 2.0]
seeds: 50
figures:
  keep: first_seed
  match: {sigma_px: 1.0}
report:
  pivot: {columns: sigma_px, values: [err_T, err_R, err_I, status]}
  metrics: [success_rate, status, err_T, err_R, err_I, final_feature_error_px, max_rate_rad_s]
  paper:
    match: {sigma_px: 1.0}
    ratio_to: proposed
    note: >
      The paper's Table 2 (1 px noise, 50 runs; e_T in m, e_R the norm of the rotation-vector
      difference, e_I in normalised coordinates) and the real-points result of 6.2.1, under
      the same protocol (exact m_d). The paper's runs all converged; our means are over the
      runs that completed the 1500 frames (`n_completed`); runs that lost a point are left out
      and counted in `statuses`.
    values:
      proposed: {err_T: 0.0255, err_R: 0.0488, err_I: 0.0333}
      tensor-pose: {err_T: 0.0246, err_R: 0.0647, err_I: 0.0623}
      2.5d: {err_T: 0.0654, err_R: 0.0573, err_I: 0.0190}
      proposed-real: {err_T: 0.0252, err_R: 0.0379, err_I: 0.0227}
