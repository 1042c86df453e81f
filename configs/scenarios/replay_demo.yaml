# The shipped recorded run of datasets/replay_demo*.mcap (robustness studies on recorded logs,
# configs/studies/replay_*.yaml): the Quick start demo (Table 1 general motion on the DART UR5,
# rendered images of the nine dots, blob detection and tracking) shrunk to stay small: a
# 320x240 image with the same field of view (f = 250 px instead of 500 px at 640x480) and
# the first 150 frames (5 s at 30 Hz) of the closed loop, every image logged.
name: replay_demo
description: Table 1 general motion on the DART UR5, 320x240 rendered images, first 150 frames (shipped replay log)
seed: 0
desired:
  # F_d in the target frame; chosen so that all nine dots stay in view along the path
  position_m: [-0.2, 0.0, -1.1]
  rotation_deg: [0, 0, 0]
initial_error:
  translation_m: [-0.57, 0.53, 0.30]
  rotation_deg: [31, 24, 27]
plant:
  type: arm
camera:
  mode: image
  width: 320
  height: 240
  fx: 250.0
  fy: 250.0
  cx: 160.0
  cy: 120.0
measurement:
  pixel_noise_std: 0.0
controller:
  method: proposed
  params:
    proposed: {k1: 0.15, k2: 0.3, k3: 1.0, d_star_hat0: 0.4}
stop:
  max_iterations: 150
  error_tol: 1.0e-8
  stall_frames: 300
log:
  images: true
