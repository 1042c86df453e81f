# Section 6.2.2, Figs. 12-13: starts near the unstable equilibria.
name: equilibria
description: >
  Section 6.2.2 (Figs. 12, 13): initial rotation errors of 170-179 deg about z (near Omega_2)
  with the near_omega2 translation (^dt_i = [-0.10, 0.05, 0.20] m, Fig. 12) and with none
  (pure_rotation_178: ^dt_i = 0, ^dt_* = [0.4, -0.3, -0.6] m and real reference points,
  Fig. 13). Every method, noise-free, free camera, up to 4000 frames (133 s). Omega_3 and
  Omega_4 (180 deg about y or x): the camera then faces away from the target, so the initial
  view cannot be taught (`out_of_view`); the x and y sweeps show up to which angle the target
  stays in view at all.
scenarios:
  - ../scenarios/near_omega2.yaml
  - ../scenarios/pure_rotation_178.yaml
plant: free
methods: [all]
perturbation:
  type: initial_rotation
  axes:
    - z
    - {axis: y, angles_deg: [20.0, 28.0, 30.0, 90.0, 178.0]}
    - {axis: x, angles_deg: [10.0, 16.0, 18.0, 90.0, 178.0]}
  angles_deg: [170.0, 172.0, 174.0, 176.0, 178.0, 179.0]
seeds: 1
figures: {keep: all, match: {rot_axis: z}}
report:
  errors_over: all
  pivot: {columns: rot_deg, values: [status, settle_time_s, path_length_m]}
  metrics: [success_rate, status, settle_time_s, path_length_m, rotation_path_rad,
            unneeded_rotation_rad, min_border_distance_px, err_T, err_R]
