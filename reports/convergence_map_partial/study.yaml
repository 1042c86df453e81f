# copied from configs/studies/convergence_map_partial.yaml
name: convergence_map_partial
description: 'Convergence domain with partial visibility: success rate, settling time and closest approach
  of any point to the image border against the initial rotation (about z, and about axes tilted 4 and
  8 deg towards x and y) with the near_omega2 translation (0.23 m) and a larger one (0.37 m), for the
  proposed method as today (`proposed`), with partial visibility (`proposed-pv`; margin 5 px, ramp 30
  px), with partial visibility and the geodesic rotation feature (`proposed-geodesic-pv`), and for IBVS,
  PBVS and 2.5D as in `convergence_map` (stopped by the first point that leaves the image). Noise-free,
  free camera, up to 4000 frames (133 s at 30 Hz). Starts from which the target is not in view are `out_of_view`
  and count neither as successes nor as failures; a negative closest approach means that points left the
  image and were dropped.

  '
scenarios:
- ../scenarios/near_omega2.yaml
- path: ../scenarios/near_omega2.yaml
  label: translation_0.37m
  overrides:
    initial_error.translation_m:
    - -0.2
    - 0.1
    - 0.3
plant: free
overrides:
  stop.max_iterations: 4000
  stop.error_tol: 1.0e-08
methods:
- proposed
- label: proposed-pv
  method: proposed
  overrides:
    measurement.partial_visibility:
      enabled: true
      margin_px: 5.0
      ramp_px: 30.0
- label: proposed-geodesic-pv
  method: proposed
  overrides:
    measurement.partial_visibility:
      enabled: true
      margin_px: 5.0
      ramp_px: 30.0
    controller.params.proposed.rotation_feature: geodesic
- ibvs
- pbvs
- 2.5d
perturbation:
  type: initial_rotation
  axes:
  - axis: z
    angles_deg:
    - 0.0
    - 30.0
    - 60.0
    - 90.0
    - 120.0
    - 150.0
    - 165.0
    - 175.0
    - 179.0
  - - 0.0698
    - 0.0
    - 0.9976
  - - 0.1392
    - 0.0
    - 0.9903
  - - 0.0
    - 0.0698
    - 0.9976
  - - 0.0
    - 0.1392
    - 0.9903
  angles_deg:
  - 30.0
  - 60.0
  - 90.0
  - 120.0
  - 150.0
  - 165.0
  - 175.0
  - 179.0
seeds: 1
figures:
  keep: none
report:
  errors_over: all
  pivot:
    columns: rot_deg
    values:
    - status
    - settle_time_s
    - min_border_distance_px
  metrics:
  - success_rate
  - status
  - settle_time_s
  - path_length_m
  - min_border_distance_px
  - err_T
  - err_R
