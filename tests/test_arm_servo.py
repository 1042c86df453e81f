"""Closed loops on the DART arm and through rendered images."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import TOL, servo_run

from tfvs_cli.logs import read_log


def _run(name, *, plant="free", mode="points", max_iterations=None, out=None):
    ovr = {"plant.type": plant, "camera.mode": mode}
    if max_iterations is not None:
        ovr["stop.max_iterations"] = max_iterations
    ds, _, res = servo_run(name, ovr, out=out)  # validated: a rejected combination fails
    return ds, res


def test_arm_servo_converges_with_gravity_and_servo_actuators():
    ds, res = _run("pure_translation", plant="arm")
    s = res.summary
    assert s["converged"] and s["status"] == "converged", s["message"]
    assert s["final_translation_error_m"] < 1e-6
    assert s["final_rotation_error_rad"] < 1e-6
    # the arm, not a free camera, moved: joints were recorded at teach time
    assert len(ds.initial.joints["q"]) == 6 and ds.initial.joints["q"] != ds.desired.joints["q"]


@pytest.mark.slow
def test_image_mode_tracks_and_converges(tmp_path):
    log_path = tmp_path / "img.mcap"
    ds, res = _run("pure_translation", plant="arm", mode="image", max_iterations=450,
                   out=log_path)
    s = res.summary
    assert s["converged"], s["message"]
    assert s["final_translation_error_m"] < TOL["image_translation_m"]
    assert s["final_feature_error_px"] < TOL["image_feature_px"]
    # tracked blob centroids stay within a pixel of the true projections of the dot centres
    # (the disc's centroid is not its centre's projection: the difference is the bias)
    err = np.linalg.norm(res.trajectory["uv_meas"] - res.trajectory["uv"], axis=2)
    assert err.max() < TOL["blob_vs_truth_px"]
    log = read_log(log_path)
    topics = set(log.topics)
    assert {"/camera/image", "/camera/points", "/robot/joint_states", "/robot/skeleton",
            "/tf"} <= topics
    (_, first), = log.messages("/robot/joint_states")[:1]
    assert len(first["q"]) == 6 and "link_transforms" in first


def test_textured_scene_is_followed_by_klt():
    # image mode: the textured scene is rendered and its corners are tracked by KLT
    ds, res = _run("textured_general_motion", mode="image", max_iterations=30)
    assert ds.cfg.camera.mode == "image" and ds.cfg.scene.type == "textured"
    assert len(ds.scenario.points_w) == 40  # more than the nine dots
    assert res.summary["status"] == "max_iterations", res.summary["message"]
    err = np.linalg.norm(res.trajectory["uv_meas"] - res.trajectory["uv"], axis=2)
    assert np.median(err) < 0.1 and err.max() < 1.0
    # the loop is making progress through KLT
    assert res.trajectory["error"][-1] < 0.8 * res.trajectory["error"][0]
