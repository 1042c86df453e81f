# Beyond the paper: tensor features under image noise with better estimators. The paper's linear
# estimate (3) beside the 12-unknown estimate that uses the designed ^dR_*, ^dt_* and its
# Gauss-Newton refinement; with the paper's teaching (one frame per view, linear ^dR_i, ^dt_i)
# and with careful teaching (30 averaged frames of the still camera, Sampson-refined ^dR_i,
# ^dt_i). Every variant keeps the features e_T, e_Q of (31) and the law (35)-(36).
name: estimators
description: >
  1 px of pixel noise on every view, general motion, free camera, points mode, 50 seeds, 1800
  frames (60 s) without early stop. Methods: the proposed controller with the linear (paper),
  constrained (H&Z Alg. 16.2), design and design-gn estimators, each with the paper's teaching and with careful teaching
  (reference.refine_pose, measurement.teach_frames = 30); IBVS for scale.
scenarios:
  - ../scenarios/general_motion.yaml
plant: free
overrides:
  camera.mode: points
  stop.max_iterations: 1800
  stop.error_tol: 0.0
methods:
  - {label: linear, method: proposed}
  - {label: constrained, method: proposed,
     overrides: {controller.params.proposed.estimator: constrained}}
  - {label: design, method: proposed,
     overrides: {controller.params.proposed.estimator: design}}
  - {label: design-gn, method: proposed,
     overrides: {controller.params.proposed.estimator: design-gn}}
  - {label: linear+teach, method: proposed,
     overrides: {reference.refine_pose: true, measurement.teach_frames: 30}}
  - {label: design+teach, method: proposed,
     overrides: {controller.params.proposed.estimator: design, reference.refine_pose: true,
                 measurement.teach_frames: 30}}
  - {label: design-gn+teach, method: proposed,
     overrides: {controller.params.proposed.estimator: design-gn, reference.refine_pose: true,
                 measurement.teach_frames: 30}}
  - {label: ibvs+teach, method: ibvs,
     overrides: {reference.refine_pose: true, measurement.teach_frames: 30}}
perturbation:
  type: pixel_noise
  sigma_px: [1.0]
seeds: 50
figures: {keep: first_seed}
report:
  metrics: [success_rate, status, err_T, err_R, err_I, final_feature_error_px]
  paper:
    match: {sigma_px: 1.0}
    ratio_to: linear
    note: >
      The paper's Table 2 value for the proposed method (1 px, 50 runs) beside each variant;
      the target for the best estimator is err_T <= 0.005 m, err_R <= 0.01 rad,
      err_I <= 0.007.
    values:
      linear: {err_T: 0.0255, err_R: 0.0488, err_I: 0.0333}
