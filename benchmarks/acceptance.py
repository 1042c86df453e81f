"""The acceptance numbers of the pipeline, arm and image issues, from the shipped scenarios.

    .venv/bin/python benchmarks/acceptance.py            # noise-free free camera, ~10 s
    .venv/bin/python benchmarks/acceptance.py --arm      # + DART arm with images, ~90 s

Prints, per Table 1 case: frames, final errors, the largest increase of V (39), the largest
|w| (pure translation), the path's largest distance from the straight segment, the largest
|w_x|, |w_y| relative to |w_z| (large rotation); the near-Omega_2 rotation error over time;
the rms of e_T, e_Q at the goal under 1 px noise; blob centroids against the true
projections of the dot centres along a servo; and with --arm the three cases on the arm
closing the loop through rendered images.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from tfvs_cli.config.scenario import load_config, with_overrides
from tfvs_cli.control.base import Observation
from tfvs_cli.control.proposed import ProposedController
from tfvs_cli.geometry import add_pixel_noise, se3_inverse
from tfvs_cli.logs import read_log
from tfvs_cli.pipeline.record import teach
from tfvs_cli.pipeline.reference import compute_reference
from tfvs_cli.pipeline.servo import build_task, run_servo
from tfvs_cli.vision.conics import disc_centroid_bias
from tfvs_cli.world.scenario import pose_error, view_of

SCENARIOS = Path(__file__).resolve().parents[1] / "configs" / "scenarios"
CASES = ("pure_translation", "large_rotation", "general_motion", "near_omega2")


def _run(name, **cfg_patch):
    cfg = load_config(SCENARIOS / f"{name}.yaml")
    cfg = with_overrides(cfg, {k.replace("__", "."): v for k, v in cfg_patch.items()})
    ds, _ = teach(cfg)
    return ds, compute_reference(ds), cfg


def noise_free() -> None:
    print("noise-free, free camera (stop at error 1e-8)")
    for name in CASES:
        ds, ref, _ = _run(name)
        with tempfile.TemporaryDirectory() as d:
            res = run_servo(ds, ref, out=Path(d) / "run.mcap", keep_trajectory=True)
            V = np.array([m["V"] for _, m in read_log(Path(d) / "run.mcap")
                          .messages("/servo/lyapunov")])
        s, tr = res.summary, res.trajectory
        w = tr["twist"][:, 3:]
        p = tr["w_T_c"][:, :3, 3]
        seg = ds.scenario.w_T_d[:3, 3] - p[0]
        dev = np.linalg.norm(np.cross(p - p[0], seg / np.linalg.norm(seg)), axis=1).max()
        moving = np.abs(w[:, 2]) > 1e-6
        ratio = (np.abs(w[moving, :2]).max(axis=1) / np.abs(w[moving, 2])).max() \
            if moving.any() else float("nan")
        print(f"  {name:17s} {s['status']:10s} {s['iterations']:5d} frames  "
              f"|t-t_d| {s['final_translation_error_m']:.1e} m  "
              f"rot {s['final_rotation_error_rad']:.1e} rad  max dV {np.diff(V).max():.1e}  "
              f"max|w| {np.abs(w).max():.1e}  path dev {100 * dev / np.linalg.norm(seg):.3f} %  "
              f"max |w_xy|/|w_z| {ratio:.1e}")
        if name == "near_omega2":
            ang = [np.rad2deg(pose_error(T, ds.scenario.w_T_d)[1]) for T in tr["w_T_c"]]
            marks = {f"{k / 30:.0f}s": round(ang[k], 1) for k in (0, 90, 150, 300, 600, 900)
                     if k < len(ang)}
            print(f"    rotation error (deg) over time: {marks}; |w_z| at start "
                  f"{abs(w[0, 2]):.3f} rad/s")


def noise_gain() -> None:
    ds, ref, cfg = _run("general_motion")
    scn = ds.scenario
    ctl = ProposedController(build_task(ds, ref))
    rng = np.random.default_rng(0)
    uv_d = view_of(scn, scn.w_T_d)[0]
    E = np.array([np.concatenate([u.diag.e_T, u.diag.e_Q]) for u in (
        ctl.step(Observation(k, scn.dt, scn.camera.pixels_to_normalized(
            add_pixel_noise(uv_d, 1.0, rng)))) for k in range(300))])
    print(f"1 px noise at the goal (exact teach): rms |e_T| "
          f"{np.sqrt((E[:, :3] ** 2).sum(1).mean()):.3f}, rms |e_Q| "
          f"{np.sqrt((E[:, 3:] ** 2).sum(1).mean()):.3f}")


def centroids() -> None:
    ds, ref, cfg = _run("general_motion", camera__mode="image", stop__max_iterations=600)
    tr = run_servo(ds, ref, keep_trajectory=True).trajectory
    scn = ds.scenario
    bias = np.array([disc_centroid_bias(scn.camera, se3_inverse(T)[:3, :3],
                                        se3_inverse(T)[:3, 3], scn.points_w, scn.normals_w,
                                        cfg.scene.dot_radius_m) for T in tr["w_T_c"]])
    err = np.linalg.norm(tr["uv_meas"] - tr["uv"], axis=2)
    res = np.linalg.norm(tr["uv_meas"] - tr["uv"] - bias, axis=2)
    b = np.linalg.norm(bias, axis=2)
    print(f"blob centroids over {len(err)} servo frames: |tracked - centre projection| mean "
          f"{err.mean():.4f} max {err.max():.4f} px; perspective bias mean {b.mean():.4f} max "
          f"{b.max():.4f} px; |tracked - ellipse centroid| mean {res.mean():.4f} max "
          f"{res.max():.4f} px")


def arm_images() -> None:
    print("DART arm, rendered images, blob tracking")
    for name in CASES[:3]:
        ds, ref, _ = _run(name, plant__type="arm", camera__mode="image", stop__stall_frames=300)
        s = run_servo(ds, ref).summary
        print(f"  {name:17s} {s['status']:10s} {s['iterations']:5d} frames  "
              f"|t-t_d| {1e3 * s['final_translation_error_m']:.3f} mm  "
              f"rot {np.rad2deg(s['final_rotation_error_rad']):.4f} deg  "
              f"{s['final_feature_error_px']:.3f} px  ({s['wall_s']:.0f} s wall)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arm", action="store_true", help="also the arm with images (~90 s)")
    args = ap.parse_args()
    noise_free()
    noise_gain()
    centroids()
    if args.arm:
        arm_images()


if __name__ == "__main__":
    main()
