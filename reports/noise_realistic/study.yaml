# copied from configs/studies/noise_realistic.yaml
name: noise_realistic
description: 'Section 6.2.1 (Table 2) under the realistic teach-by-showing protocol: Gaussian pixel noise
  of sigma px on every view, the taught desired view m_d included (measurement.desired_noise_std = null,
  i.e. the same sigma). Noise on m_d moves the loop''s resting point: the loop converges to the noisy
  desired image, not to the desired pose. Otherwise as the study `noise` (paper''s protocol): general
  motion, free camera, points mode, 50 seeds, 1500 frames with no early stop, default gains, the same
  methods.

  '
scenarios:
- ../scenarios/general_motion.yaml
plant: free
overrides:
  camera.mode: points
  measurement.desired_noise_std: null
  stop.max_iterations: 1500
  stop.error_tol: 0.0
methods:
- proposed
- tensor-pose
- 2.5d
- label: proposed-real
  method: proposed
  overrides:
    reference.real_points: true
- ibvs
- label: recommended
  method: proposed
  preset: recommended
perturbation:
  type: pixel_noise
  sigma_px:
  - 0.0
  - 0.5
  - 1.0
  - 2.0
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
  paper:
    match:
      sigma_px: 1.0
    ratio_to: proposed
    note: 'The paper''s Table 2 (1 px noise, 50 runs; e_T in m, e_R the norm of the rotation-vector difference,
      e_I in normalised coordinates) and the real-points result of 6.2.1, under a different protocol:
      the paper''s m_d was exact, ours is noisy. The paper''s runs all converged; our means are over the
      runs that completed the 1500 frames (`n_completed`); runs that lost a point are left out and counted
      in `statuses`.

      '
    values:
      proposed:
        err_T: 0.0255
        err_R: 0.0488
        err_I: 0.0333
      tensor-pose:
        err_T: 0.0246
        err_R: 0.0647
        err_I: 0.0623
      2.5d:
        err_T: 0.0654
        err_R: 0.0573
        err_I: 0.019
      proposed-real:
        err_T: 0.0252
        err_R: 0.0379
        err_I: 0.0227
