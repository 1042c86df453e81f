# copied from configs/studies/single_frame_teach.yaml
name: single_frame_teach
description: 'Single-frame teaching at 1 px (the noise_realistic protocol: Gaussian pixel noise of 1 px
  on the initial view, every servo frame and the taught desired view; measurement.teach_frames 1), general
  motion, free camera, points mode, 50 seeds, 1500 frames with no early stop. IBVS as the reference; the
  proposed method with the design-gn estimator and partial visibility (margin 5 px, ramp 30 px), with
  the paper''s rotation feature (31) or the geodesic one, with and without ^dR_i, ^dt_i refined on the
  Sampson error.

  '
scenarios:
- ../scenarios/general_motion.yaml
plant: free
overrides:
  camera.mode: points
  measurement.desired_noise_std: null
  measurement.teach_frames: 1
  stop.max_iterations: 1500
  stop.error_tol: 0.0
methods:
- ibvs
- label: dgn-pv
  method: proposed
  overrides:
    controller.params.proposed.estimator: design-gn
    measurement.partial_visibility:
      enabled: true
      margin_px: 5.0
      ramp_px: 30.0
- label: dgn-pv-refined
  method: proposed
  overrides:
    controller.params.proposed.estimator: design-gn
    reference.refine_pose: true
    measurement.partial_visibility:
      enabled: true
      margin_px: 5.0
      ramp_px: 30.0
- label: dgn-pv-refined-geodesic
  method: proposed
  overrides:
    controller.params.proposed.estimator: design-gn
    controller.params.proposed.rotation_feature: geodesic
    reference.refine_pose: true
    measurement.partial_visibility:
      enabled: true
      margin_px: 5.0
      ramp_px: 30.0
perturbation:
  type: pixel_noise
  sigma_px:
  - 1.0
seeds: 50
figures:
  keep: first_seed
  match:
    sigma_px: 1.0
report:
  pivot:
    columns: sigma_px
    values:
    - err_T
    - err_R
    - err_I
    - status
  metrics:
  - success_rate
  - status
  - err_T
  - err_R
  - err_I
  - final_feature_error_px
  - max_rate_rad_s
