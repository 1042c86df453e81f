"""Re-measuring pixels from a log's images (tfvs_cli.pipeline.image_replay).

* A foreign log (plain ``mcap`` + ``mcap-protobuf-support`` + ``foxglove-schemas-protobuf``,
  other topic names, PNG/JPEG ``CompressedImage`` or ``RawImage`` mono8/rgb8/bgr8, and a JSON
  encoded one) of dots rendered along a short camera path: the recovered pixels match the true
  projections of the disc centres (the gap is the perspective centroid bias, <= 0.046 px here)
  and, tighter, the centroids of the projected ellipses.
* One of our own run logs in the image mode, made with the CLI: the re-detected pixels equal
  the logged ``/servo/features`` ``uv`` exactly (same images, same detector, same tracker).
* Refusals (``LogFormatError`` naming the file and the channel, exit 2 through ``cli_errors``)
  and the format-version rule.
"""

from __future__ import annotations

import base64
import json

import cv2
import numpy as np
import pytest
import typer
import yaml
from conftest import DOT_RADIUS, SCENARIOS, dot_target, vision_camera
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.writer import Writer as McapWriter
from mcap_protobuf.writer import Writer as ProtobufWriter
from typer.testing import CliRunner

from tfvs_cli.cli.app import app
from tfvs_cli.cli.common import cli_errors
from tfvs_cli.errors import ConfigError, LogFormatError
from tfvs_cli.geometry import so3_exp
from tfvs_cli.logs import FORMAT_VERSION, LogWriter, Topic, read_log
from tfvs_cli.pipeline.image_replay import measurements_from_images
from tfvs_cli.vision.conics import projected_disc_centroids
from tfvs_cli.vision.render import render_dots

T0 = 1_700_000_000_000_000_000  # a wall-clock epoch, as a real recorder's
DT = 33_333_333
IMAGE_TOPIC, INFO_TOPIC = "/cam/color/image_raw", "/cam/color/camera_info"

#: Pixel tolerances, px, with the values measured when they were set (6 frames, 9 dots, the
#: 800 px camera of the vision tests at 0.6 m: dots of ~16 px radius).
TOL = {
    # detected blob centroid vs the projection of the disc centre; the perspective centroid
    # bias alone is up to 0.046 px on this path. Measured max 0.049 (mean 0.039) in every
    # format, blur 0 and noise 0 or blur 0.8 and noise 2 grey levels
    "blobs_vs_projection": 0.06,
    # vs the centroid of the projected ellipse (the bias removed); measured max 0.005 (PNG
    # and raw, no noise), 0.007 (JPEG q95), 0.011 (blur 0.8, noise 2)
    "blobs_vs_centroid": 0.02,
    # KLT (41 px window) from the associated blobs; measured max 0.067 vs the projections
    "klt_vs_projection": 0.1,
    # our run log: same images, same chain; measured 0.0 exactly
    "same_chain": 1e-9,
}


# ------------------------------------------------------------------------------------------
# a foreign log


def _camera_path(n: int, *, leave: bool = False):
    """Poses (c_R_w, c_t_w) of the target in the camera: a slow general motion (~3 px per
    frame), or (``leave``) a sideways slide that takes dot 0 over the left border at frame 3."""
    for k in range(n):
        if leave:
            yield np.eye(3), np.array([-0.13 - 0.006 * k, 0.0, 0.6])
        else:
            yield (so3_exp(np.array([0.1 + 0.004 * k, -0.05 - 0.003 * k, 0.03 + 0.002 * k])),
                   np.array([0.002 * k - 0.02, 0.01 - 0.001 * k, 0.6 + 0.002 * k]))


def _stamp(t_ns: int) -> Timestamp:
    return Timestamp(seconds=t_ns // 10**9, nanos=t_ns % 10**9)


def _calibration(K, t_ns, width=640, height=480):
    return CameraCalibration(timestamp=_stamp(t_ns), frame_id="cam_color", width=width,
                             height=height, distortion_model="plumb_bob", D=[0.0] * 5,
                             K=np.asarray(K, float).ravel().tolist(),
                             R=np.eye(3).ravel().tolist(),
                             P=np.hstack([K, np.zeros((3, 1))]).ravel().tolist())


def _image_message(img: np.ndarray, fmt: str, t_ns: int):
    """A Foxglove image of a grey render: CompressedImage (png/jpeg of a colour copy) or
    RawImage (mono8, rgb8, bgr8)."""
    rgb = np.dstack([img] * 3)
    if fmt in ("png", "jpeg"):
        ok, buf = cv2.imencode(".png" if fmt == "png" else ".jpg", rgb[:, :, ::-1],
                               [cv2.IMWRITE_JPEG_QUALITY, 95] if fmt == "jpeg" else [])
        assert ok
        return CompressedImage(timestamp=_stamp(t_ns), frame_id="cam_color",
                               data=buf.tobytes(), format=fmt)
    arr = {"mono8": img, "rgb8": rgb, "bgr8": rgb[:, :, ::-1]}[fmt]
    h, w = arr.shape[:2]
    return RawImage(timestamp=_stamp(t_ns), frame_id="cam_color", width=w, height=h,
                    encoding=fmt, step=arr.strides[0], data=np.ascontiguousarray(arr).tobytes())


def _render(n, *, leave=False, blur=0.0, noise=0.0):
    cam = vision_camera()
    C, N = dot_target()
    rng = np.random.default_rng(7)
    images, truth, centroids = [], [], []
    for R, t in _camera_path(n, leave=leave):
        images.append(render_dots(cam, R, t, C, N, DOT_RADIUS, blur_sigma_px=blur,
                                  noise_std=noise, rng=rng))
        truth.append(cam.project(R, t, C)[1])
        centroids.append(projected_disc_centroids(cam, R, t, C, N, DOT_RADIUS))
    return cam, images, np.array(truth), np.array(centroids)


def write_foreign_log(path, fmt="png", n=6, *, leave=False, blur=0.0, noise=0.0, order=None):
    """A log of another recorder: mcap-protobuf-support's writer (its own profile, no tfvs
    metadata), a camera-info channel per frame, a second camera's calibration as a
    distractor, an unrelated channel. ``order``: the frame order in the file."""
    cam, images, truth, centroids = _render(n, leave=leave, blur=blur, noise=noise)
    other_K = np.array([[400.0, 0, 160], [0, 400.0, 120], [0, 0, 1]])
    with open(path, "wb") as f:
        w = ProtobufWriter(f)
        for k in (range(n) if order is None else order):
            t = T0 + k * DT
            w.write_message(INFO_TOPIC, _calibration(cam.K, t), log_time=t, publish_time=t)
            w.write_message("/cam/depth/camera_info", _calibration(other_K, t, 320, 240),
                            log_time=t, publish_time=t)
            w.write_message(IMAGE_TOPIC, _image_message(images[k], fmt, t), log_time=t,
                            publish_time=t)
        w.finish()
    return cam, truth, centroids


def write_json_log(path, n=6):
    """The same frames, JSON encoded (base64 image data), with the plain mcap writer."""
    cam, images, truth, centroids = _render(n)
    with open(path, "wb") as f:
        w = McapWriter(f)
        w.start(profile="", library="a json recorder")
        s_img = w.register_schema("foxglove.CompressedImage", "jsonschema", b"{}")
        s_cal = w.register_schema("foxglove.CameraCalibration", "jsonschema", b"{}")
        c_img = w.register_channel("/front/image", "json", s_img)
        c_cal = w.register_channel("/front/calibration", "json", s_cal)
        for k in range(n):
            t = T0 + k * DT
            stamp = {"sec": t // 10**9, "nsec": t % 10**9}
            cal = {"timestamp": stamp, "frame_id": "front", "width": 640, "height": 480,
                   "distortion_model": "", "D": [], "K": cam.K.ravel().tolist()}
            ok, buf = cv2.imencode(".png", images[k])
            img = {"timestamp": stamp, "frame_id": "front", "format": "png",
                   "data": base64.b64encode(buf.tobytes()).decode()}
            w.add_message(c_cal, log_time=t, data=json.dumps(cal).encode(), publish_time=t)
            w.add_message(c_img, log_time=t, data=json.dumps(img).encode(), publish_time=t)
        w.finish()
    return cam, truth, centroids


def _errors(uv, ref):
    e = np.linalg.norm(uv - ref, axis=2)
    return float(e.mean()), float(e.max())


@pytest.mark.parametrize("fmt", ["png", "jpeg", "mono8", "rgb8", "bgr8"])
@pytest.mark.parametrize("blur, noise", [(0.0, 0.0), (0.8, 2.0)])
def test_foreign_log_pixels_match_the_true_projections(tmp_path, fmt, blur, noise):
    path = tmp_path / f"foreign_{fmt}.mcap"
    cam, truth, centroids = write_foreign_log(path, fmt, blur=blur, noise=noise)
    # the user's initial points are a click away from the dots: nearest-blob association
    meas = measurements_from_images(path, initial_uv=truth[0] + [2.0, -1.5])
    assert meas.camera_topic == IMAGE_TOPIC and meas.calibration_topic == INFO_TOPIC
    assert meas.image_schema == ("foxglove.CompressedImage" if fmt in ("png", "jpeg")
                                 else "foxglove.RawImage")
    np.testing.assert_array_equal(meas.K, cam.K)  # not the distractor's
    assert (meas.width, meas.height) == (640, 480) and meas.initial_source == "given"
    assert meas.status == ("tracked",) * 6 and meas.first_loss is None and meas.valid.all()
    np.testing.assert_array_equal(meas.t_ns, T0 + DT * np.arange(6))
    np.testing.assert_array_equal(meas.stamp_ns, meas.t_ns)
    assert meas.uv.shape == (6, 9, 2) and meas.uv_logged is None and meas.format_version is None
    _, worst = _errors(meas.uv, truth)
    assert worst < TOL["blobs_vs_projection"], worst
    _, worst = _errors(meas.uv, centroids)
    assert worst < TOL["blobs_vs_centroid"], worst
    m = meas.normalized()
    np.testing.assert_allclose(m[..., :2] * cam.K[0, 0] + cam.K[:2, 2], meas.uv, atol=1e-9)


def test_foreign_formats_decode_to_the_same_grey_image(tmp_path):
    """Lossless encodings of the same grey render give bit-identical pixels."""
    results = {}
    for fmt in ("png", "mono8", "rgb8", "bgr8"):
        _, truth, _ = write_foreign_log(tmp_path / f"{fmt}.mcap", fmt)
        results[fmt] = measurements_from_images(tmp_path / f"{fmt}.mcap",
                                                initial_uv=truth[0]).uv
    for fmt in ("mono8", "rgb8", "bgr8"):
        np.testing.assert_array_equal(results[fmt], results["png"])


def test_foreign_log_with_klt(tmp_path):
    path = tmp_path / "klt.mcap"
    _, truth, _ = write_foreign_log(path, "png")
    # a 41 px window: the default 21 px one fits inside a 16 px-radius dot (no texture)
    meas = measurements_from_images(path, tracker="klt", initial_uv=truth[0],
                                    tracker_params={"win_size": 41})
    assert meas.status == ("tracked",) * 6
    _, worst = _errors(meas.uv, truth)
    assert worst < TOL["klt_vs_projection"], worst
    small = measurements_from_images(path, tracker="klt", initial_uv=truth[0])
    assert small.status[0] == "lost" and "KLT lost point(s)" in small.reason[0]
    assert set(small.status[1:]) == {"skipped"}


def test_json_encoded_foreign_log(tmp_path):
    path = tmp_path / "json.mcap"
    cam, truth, _ = write_json_log(path)
    meas = measurements_from_images(path, initial_uv=truth[0])
    assert meas.camera_topic == "/front/image" and meas.status == ("tracked",) * 6
    np.testing.assert_array_equal(meas.K, cam.K)
    np.testing.assert_array_equal(meas.stamp_ns, T0 + DT * np.arange(6))
    assert _errors(meas.uv, truth)[1] < TOL["blobs_vs_projection"]


def test_without_initial_points_the_first_frame_blobs_are_the_points(tmp_path):
    path = tmp_path / "f.mcap"
    _, truth, _ = write_foreign_log(path, "png")
    meas = measurements_from_images(path)
    assert meas.initial_source == "detected" and "row order" in meas.notes[-1]
    assert meas.status == ("tracked",) * 6
    order = np.argmin(np.linalg.norm(meas.uv[0][:, None] - truth[0][None], axis=2), axis=1)
    assert sorted(order.tolist()) == list(range(9))
    assert _errors(meas.uv, truth[:, order])[1] < TOL["blobs_vs_projection"]


def test_frames_stored_out_of_time_order_are_tracked_in_time_order(tmp_path):
    path = tmp_path / "shuffled.mcap"
    _, truth, _ = write_foreign_log(path, "png", order=[0, 2, 1, 3, 5, 4])
    meas = measurements_from_images(path, initial_uv=truth[0])
    np.testing.assert_array_equal(meas.t_ns, T0 + DT * np.arange(6))
    assert meas.status == ("tracked",) * 6
    assert _errors(meas.uv, truth)[1] < TOL["blobs_vs_projection"]


def test_a_dot_leaving_the_image_is_a_lost_frame(tmp_path):
    path = tmp_path / "leave.mcap"
    _, truth, _ = write_foreign_log(path, "png", n=8, leave=True)
    meas = measurements_from_images(path, initial_uv=truth[0])
    assert meas.status == ("tracked",) * 3 + ("lost",) + ("skipped",) * 4
    assert meas.first_loss == 3 and "dot 0: reached the image border" in meas.reason[3]
    assert meas.reason[4] == "after the loss at frame 3"
    assert meas.lost[3].tolist() == [True] + [False] * 8
    assert meas.valid[:3].all() and not meas.valid[3:].any() and np.isnan(meas.uv[3:]).all()
    assert meas.summary()["first_loss_reason"] == meas.reason[3]
    # going on: the blob tracker retries from its last state
    cont = measurements_from_images(path, initial_uv=truth[0], on_loss="continue")
    assert cont.status == ("tracked",) * 3 + ("lost",) * 5
    # KLT keeps the points it still has
    klt = measurements_from_images(path, initial_uv=truth[0], tracker="klt",
                                   tracker_params={"win_size": 41}, on_loss="continue")
    first = klt.first_loss
    assert first is not None and klt.status[first] == "lost"
    assert klt.lost[first, 0] and klt.valid[first].sum() == 8
    assert np.isnan(klt.uv[first, 0]).all() and np.isfinite(klt.uv[first, 1:]).all()


def test_detector_params_reach_the_detector(tmp_path):
    path = tmp_path / "f.mcap"
    _, truth, _ = write_foreign_log(path, "png", blur=0.8, noise=2.0)
    base = measurements_from_images(path, initial_uv=truth[0])
    binary = measurements_from_images(path, initial_uv=truth[0],
                                      detector_params={"weighting": "binary"})
    assert binary.status == ("tracked",) * 6 and binary.detector_params == {"weighting": "binary"}
    diff = np.abs(binary.uv - base.uv).max()
    assert 1e-3 < diff < 0.5, diff  # binary centroids are coarser, same dots
    none = measurements_from_images(path, initial_uv=truth[0],
                                    detector_params={"min_area_px": 5000})
    assert none.status[0] == "lost" and "only 0 of 9 dots detected" in none.reason[0]
    with pytest.raises(ConfigError, match="detector_params.thresh: unknown key"):
        measurements_from_images(path, detector_params={"thresh": 100})
    with pytest.raises(ConfigError, match="tracker_params.win_size: unknown key"):
        measurements_from_images(path, tracker_params={"win_size": 5})
    with pytest.raises(ConfigError, match="tracker: must be one of blobs, klt"):
        measurements_from_images(path, tracker="orb")
    far = measurements_from_images(path, initial_uv=truth[0] + 40.0)
    assert far.status[0] == "lost" and "from its initial point" in far.reason[0]


# ------------------------------------------------------------------------------------------
# our own run log


@pytest.fixture(scope="module")
def run_log(tmp_path_factory):
    """A 20-frame run of the Quick start demo (DART arm, image mode), made with the CLI."""
    d = tmp_path_factory.mktemp("demo")
    cfg = yaml.safe_load((SCENARIOS / "demo_general_motion_arm.yaml").read_text())
    cfg["stop"]["max_iterations"] = 20
    (d / "demo.yaml").write_text(yaml.safe_dump(cfg))
    runner = CliRunner()
    for argv in (["record", str(d / "demo.yaml"), "--out", str(d / "demo.mcap")],
                 ["servo", str(d / "demo.mcap"), "--out", str(d / "run.mcap"),
                  "--no-progress"]):
        r = runner.invoke(app, argv)
        assert r.exit_code in (0, 1), r.output  # 1: the 20-frame run does not converge
    return d / "run.mcap"


def test_our_run_log_redetection_equals_the_logged_features(run_log):
    meas = measurements_from_images(run_log)
    log = read_log(run_log, topics=[Topic.FEATURES])
    logged = np.array([m["uv"] for _, m in log.messages(Topic.FEATURES)])
    assert meas.camera_topic == Topic.IMAGE and meas.calibration_topic == Topic.CALIBRATION
    assert meas.initial_source == "views" and meas.kind == "run"
    assert meas.format_version == FORMAT_VERSION and not meas.notes
    assert meas.status == ("tracked",) * 20 and logged.shape == meas.uv.shape == (20, 9, 2)
    np.testing.assert_array_equal(meas.t_ns, [t for t, _ in log.messages(Topic.FEATURES)])
    assert np.abs(meas.uv - logged).max() <= TOL["same_chain"]
    np.testing.assert_array_equal(meas.uv_logged, logged)
    views = json.loads(log.metadata["views"]["json"])
    np.testing.assert_array_equal(meas.initial_uv, views["initial"]["uv"])
    np.testing.assert_array_equal(meas.K, [[500, 0, 320], [0, 500, 240], [0, 0, 1]])
    # a log already read gives the same numbers, whether it holds the images or not
    for given in (read_log(run_log), log):
        np.testing.assert_array_equal(measurements_from_images(given).uv, meas.uv)
    # another tracker on the same frames: KLT from the same teach-time points
    klt = measurements_from_images(run_log, tracker="klt")
    assert klt.status == ("tracked",) * 20
    assert np.abs(klt.uv - logged).max() < 0.1  # measured 0.068 px


# ------------------------------------------------------------------------------------------
# refusals and format versions


def _cli(func):
    """A command as the CLI wraps it: bad input -> one line and exit 2."""
    sub = typer.Typer()
    sub.command()(cli_errors(func))
    sub.command("other")(lambda: None)  # a group, so the command is named
    return sub


def _expect_refusal(path, match, **kwargs):
    with pytest.raises(LogFormatError, match=match) as exc:
        measurements_from_images(path, **kwargs)
    assert str(path) in str(exc.value) and "\n" not in str(exc.value)

    def replay(log: str):
        measurements_from_images(log, **kwargs)

    r = CliRunner().invoke(_cli(replay), ["replay", str(path)])
    assert r.exit_code == 2, r.output
    assert "tfvs: error:" in r.output and str(path) in r.output
    assert "Traceback" not in r.output and len(r.output.strip().splitlines()) == 1
    return str(exc.value)


def _tfvs_log(path, *, version=FORMAT_VERSION, image=True, calibration=True, views=False):
    K = vision_camera().K
    img = np.full((480, 640), 255, np.uint8)
    cv2.circle(img, (320, 240), 12, 0, -1)
    with LogWriter(path, kind="run", format_version=version) as w:
        if views:  # any pixels: an old log's views are not used
            w.write_metadata("views", {"json": json.dumps({"initial": {"uv": [[1.0, 2.0]]}})})
        if calibration:
            w.write_camera_calibration(Topic.CALIBRATION, "camera", K, 640, 480, 0)
        if image:
            for k in range(3):
                w.write_raw_image(Topic.IMAGE, "camera", img, k * DT)


def test_refusals_name_the_file_and_the_channel(tmp_path):
    no_image = tmp_path / "no_image.mcap"
    _tfvs_log(no_image, image=False)
    msg = _expect_refusal(no_image, "no image channel")
    assert "foxglove.RawImage or foxglove.CompressedImage" in msg and Topic.CALIBRATION in msg

    no_cal = tmp_path / "no_calibration.mcap"
    _tfvs_log(no_cal, calibration=False)
    assert "/camera/image" in _expect_refusal(no_cal, "no calibration channel")

    bad_png = tmp_path / "bad_png.mcap"
    with open(bad_png, "wb") as f:
        w = ProtobufWriter(f)
        w.write_message(INFO_TOPIC, _calibration(vision_camera().K, T0), log_time=T0)
        w.write_message(IMAGE_TOPIC, CompressedImage(data=b"\x89PNG not really", format="png"),
                        log_time=T0)
        w.finish()
    msg = _expect_refusal(bad_png, "cannot decode the image on '/cam/color/image_raw' at")
    assert "cv2.imdecode" in msg and "'png'" in msg

    bad_raw = tmp_path / "bad_raw.mcap"
    with open(bad_raw, "wb") as f:
        w = ProtobufWriter(f)
        w.write_message(INFO_TOPIC, _calibration(vision_camera().K, T0), log_time=T0)
        w.write_message(IMAGE_TOPIC, RawImage(width=4, height=2, step=4, encoding="yuv422",
                                              data=bytes(8)), log_time=T0)
        w.finish()
    assert "unsupported RawImage encoding 'yuv422'" in _expect_refusal(bad_raw, IMAGE_TOPIC)

    short_raw = tmp_path / "short_raw.mcap"
    with open(short_raw, "wb") as f:
        w = ProtobufWriter(f)
        w.write_message(INFO_TOPIC, _calibration(vision_camera().K, T0), log_time=T0)
        w.write_message(IMAGE_TOPIC, RawImage(width=640, height=480, step=640,
                                              encoding="mono8", data=bytes(100)), log_time=T0)
        w.finish()
    assert "shorter than height * step" in _expect_refusal(short_raw, IMAGE_TOPIC)

    zero_k = tmp_path / "uncalibrated.mcap"
    with open(zero_k, "wb") as f:
        w = ProtobufWriter(f)
        w.write_message(INFO_TOPIC, CameraCalibration(width=640, height=480, K=[0.0] * 9),
                        log_time=T0)
        w.write_message(IMAGE_TOPIC, _image_message(np.full((480, 640), 255, np.uint8),
                                                    "png", T0), log_time=T0)
        w.finish()
    assert "uncalibrated" in _expect_refusal(zero_k, INFO_TOPIC)

    other_size = tmp_path / "other_size.mcap"
    with open(other_size, "wb") as f:
        w = ProtobufWriter(f)
        w.write_message(INFO_TOPIC, _calibration(vision_camera().K, T0, 1280, 720),
                        log_time=T0)
        w.write_message(IMAGE_TOPIC, _image_message(np.full((480, 640), 255, np.uint8),
                                                    "png", T0), log_time=T0)
        w.finish()
    assert "1280 x 720" in _expect_refusal(other_size, "are 640 x 480 px")

    _expect_refusal(no_image, "no channel '/nope'", camera_topic="/nope")
    _expect_refusal(no_cal, "has schema 'foxglove.RawImage', not foxglove.CameraCalibration",
                    calibration_topic=Topic.IMAGE)
    not_mcap = tmp_path / "text.mcap"
    not_mcap.write_text("hello")
    _expect_refusal(not_mcap, "not an MCAP file")


def test_format_versions(tmp_path):
    """Version 0 (older than any tfvs release) is refused by read_log but its Foxglove
    channels are read, views ignored; a newer version is refused, naming it."""
    old = tmp_path / "v0.mcap"
    _tfvs_log(old, version=0, views=True)
    with pytest.raises(LogFormatError, match="invalid tfvs log format_version 0: older than "
                                             "the supported 1"):
        read_log(old)
    meas = measurements_from_images(old)
    assert meas.format_version == 0 and meas.status == ("tracked",) * 3
    assert "format_version 0 is older than the supported 1" in meas.notes[0]
    assert meas.initial_source == "detected"  # the old views are not trusted
    np.testing.assert_allclose(meas.uv, [[[320.0, 240.0]]] * 3, atol=1e-9)  # a drawn circle

    old_no_cal = tmp_path / "v0_no_calibration.mcap"
    _tfvs_log(old_no_cal, version=0, calibration=False)
    msg = _expect_refusal(old_no_cal, "no calibration channel")
    assert "format_version 0" in msg

    new = tmp_path / "v_next.mcap"
    _tfvs_log(new, version=FORMAT_VERSION + 1)
    msg = _expect_refusal(new, f"format_version {FORMAT_VERSION + 1}, newer than the "
                               f"supported {FORMAT_VERSION}: upgrade tfvs")
    with pytest.raises(LogFormatError, match="newer"):
        read_log(new, foreign=True)

    current = read_log(tmp_path / "v0.mcap", foreign=True)
    assert not current.tfvs and current.format_version == 0 and current.kind == "run"


def test_our_textured_run_log_with_klt_equals_the_logged_features(tmp_path):
    """The textured scene: KLT from the taught pixels as they are, the servo's settings."""
    cfg = yaml.safe_load((SCENARIOS / "textured_general_motion.yaml").read_text())
    cfg.setdefault("stop", {})["max_iterations"] = 10
    (tmp_path / "tex.yaml").write_text(yaml.safe_dump(cfg))
    runner = CliRunner()
    for argv in (["record", str(tmp_path / "tex.yaml"), "--out", str(tmp_path / "tex.mcap")],
                 ["servo", str(tmp_path / "tex.mcap"), "--out", str(tmp_path / "run.mcap"),
                  "--no-progress"]):
        r = runner.invoke(app, argv)
        assert r.exit_code in (0, 1), r.output
    meas = measurements_from_images(tmp_path / "run.mcap", tracker="klt")
    assert meas.status == ("tracked",) * 10 and meas.uv.shape[1] == meas.initial_uv.shape[0]
    assert np.abs(meas.uv - meas.uv_logged).max() <= TOL["same_chain"]
    blobs = measurements_from_images(tmp_path / "run.mcap")  # no dots in a textured scene
    assert blobs.status[0] == "lost" and "dots detected" in blobs.reason[0]
