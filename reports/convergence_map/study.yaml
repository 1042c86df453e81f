# copied from configs/studies/convergence_map.yaml
name: convergence_map
description: 'Convergence domain: success rate, settling time and closest approach of any point to the
  image border against the initial rotation (about z, and about axes tilted 4 and 8 deg towards x and
  y), for the proposed method, IBVS, PBVS and 2.5D, with the near_omega2 translation (0.23 m) and a larger
  one (0.37 m). Noise-free, free camera, up to 4000 frames (133 s at 30 Hz). Starts from which the target
  is not in view are `out_of_view` and count neither as successes nor as failures.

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
- label: proposed-design-gn
  method: proposed
  overrides:
    controller.params.proposed.estimator: design-gn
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
