"""The fast paths of one servo frame give the bits of their references: the compiled world
stages (world/_batch_kernels.py) those of the numpy stages (world/batch.py), the sensor's
visibility test and border distance those of the masks, and the run log's pose error,
timestamps, annotations and transforms those of the functions and protobuf builders they
replace."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import load_scenario
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations

from tfvs_cli import jit
from tfvs_cli.errors import OutOfView
from tfvs_cli.geometry import make_T, so3_exp
from tfvs_cli.logs import foxglove as fx
from tfvs_cli.pipeline.runlog import pose_error
from tfvs_cli.world import batch
from tfvs_cli.world import scenario as world_scenario
from tfvs_cli.world.scenario import build_scenario
from tfvs_cli.world.sensors import border_min, check_visible, in_view


def _poses(rng, B):
    return np.stack([make_T(so3_exp(rng.normal(0.0, 1.0, 3)),
                            rng.normal(0.0, 0.3, 3) + [0.0, 0.0, -1.0]) for _ in range(B)])


def _stages(T, X, K, K_inv, D, twist, dt):
    uv, Z = batch.project(T, X, K)
    return (uv, Z, batch.normalize(uv, K_inv), batch.relative_poses(T, D),
            batch.integrate_free(T, twist, dt), batch.translation_steps(T, D))


@pytest.mark.parametrize("B", [1, 7])
def test_compiled_stages_give_the_numpy_stages_bits(B):
    """Seeded poses and points, with a point in the camera's plane (inf/NaN pixels), one
    behind the camera, and twists of zero, 1e-9 rad (the series) and ordinary size."""
    if not jit.available():
        pytest.skip("compiled kernels are off")
    rng = np.random.default_rng(B)
    T, D = _poses(rng, B), _poses(rng, B)
    X = rng.uniform(-0.2, 0.2, (B, 12, 3))
    T[0] = make_T(np.eye(3), [0.0, 0.0, -1.0])
    X[0, 0], X[0, 1] = [1.0, 0.0, -1.0], [0.0, 0.1, -1.5]  # Z = 0 exactly; behind
    K = np.repeat(np.array([[[800.0, 0.0, 319.5], [0.0, 790.0, 239.5], [0.0, 0.0, 1.0]]]),
                  B, 0)
    twist = rng.normal(0.0, 0.5, (B, 6))
    twist[0, 3:] = 1e-9 / 0.04
    if B > 2:
        twist[1] = 0.0
    dt = np.full(B, 0.04)
    args = (T, X, K, np.linalg.inv(K), D, twist, dt)
    compiled = _stages(*args)
    with jit.suspended():
        reference = _stages(*args)
    assert not np.isfinite(compiled[0][0, 0]).any() and compiled[1][0, 1] < 0
    for got, want in zip(compiled, reference, strict=True):
        np.testing.assert_array_equal(got, want)


def test_in_view_and_border_min_are_the_masks():
    """``in_view`` is True exactly where ``check_visible`` does not raise, on the edges, off
    them, with NaN, inf and points behind; ``border_min`` is the masks' minimum."""
    scn = build_scenario(load_scenario("general_motion"))
    cam, margin = scn.camera, 5.0
    rng = np.random.default_rng(3)
    edges = [margin, cam.width - 1 - margin, cam.height - 1 - margin]
    for trial in range(400):
        uv = rng.uniform(-20.0, cam.width + 20.0, (9, 2)) if trial % 2 else \
            rng.uniform(margin, cam.height - 1 - margin, (9, 2))
        Z = rng.uniform(0.2, 2.0, 9)
        if trial % 5 == 0:
            uv[trial % 9, trial % 2] = edges[trial % 3]
        if trial % 7 == 0:
            uv[2, 1] = [np.nan, np.inf, -np.inf][trial % 3]
        if trial % 11 == 0:
            Z[4] = [1e-3, -0.5, np.nan][trial % 3]
        try:
            check_visible(scn, uv, Z, margin)
        except OutOfView:
            passed = False
        else:
            passed = True
        assert in_view(cam, uv, Z, margin) is passed
        if np.isfinite(uv).all():
            assert border_min(cam, uv) == cam.border_distance(uv).min()


def _rotations(rng):
    Rs = [np.eye(3), np.diag([1.0, -1.0, -1.0])]
    for angle in [1e-12, 1e-9, 1e-7, 2e-6, 1e-3, 0.3, 1.0, 2.5, math.pi - 1e-3,
                  math.pi - 1e-9, math.pi]:
        Rs += [so3_exp(angle * u / np.linalg.norm(u)) for u in rng.normal(size=(20, 3))]
    return Rs


def test_the_run_logs_pose_error_is_the_scenarios():
    rng = np.random.default_rng(4)
    w_T_d = make_T(so3_exp([0.2, -0.1, 0.3]), [0.0, 0.0, -0.8])
    for R in _rotations(rng):
        for dt in (np.zeros(3), rng.normal(0.0, 0.3, 3)):
            w_T_c = make_T(w_T_d[:3, :3] @ R, w_T_d[:3, 3] + dt)
            assert pose_error(w_T_c, w_T_d) == world_scenario.pose_error(w_T_c, w_T_d)


def test_timestamps_and_transforms_are_the_protobuf_bytes():
    for t in [0, 1, 999_999_999, 10**9, 10**9 + 1, 33_333_333, 12_345_678_901, 2**63,
              2**64 - 1]:
        assert fx.timestamp_bytes(t) == fx.timestamp_from_ns(t).SerializeToString()
    for bad in (True, -1, 2**64, 1.0):
        with pytest.raises((TypeError, ValueError)):
            fx.timestamp_bytes(bad)
    rng = np.random.default_rng(5)
    fixed = make_T(so3_exp([0.1, 0.2, 0.3]), [0.0, 0.1, -0.9])
    for t in (0, 40_000_000, 12_040_000_000):
        T = make_T(so3_exp(rng.normal(size=3)), rng.normal(size=3))
        tuples = [("world", "camera", T), ("world", "desired", fixed)]
        pre = [tuples[0], fx.transform_tail("world", "desired", fixed)]
        assert fx.encode_frame_transforms(pre, t) == fx.encode_frame_transforms(tuples, t)
        got = FrameTransforms.FromString(fx.encode_frame_transforms(pre, t))
        assert [(tf.parent_frame_id, tf.child_frame_id) for tf in got.transforms] == \
            [("world", "camera"), ("world", "desired")]


@pytest.mark.parametrize("n", [1, 9, 300])
def test_annotation_layouts_give_the_builders_message(n):
    """Every timestamp length (a layout each, reused) and rows with NaN (a layout built for
    the frame): the message parses equal to the protobuf builder's."""
    rng = np.random.default_rng(n)
    labels = [str(i) for i in range(n)]
    for lab in (labels, None):
        enc = fx.AnnotationEncoder(lab, color=(0.0, 1.0, 0.0, 1.0))
        for t in (0, 5, 40_000_000, 960_000_000, 1_000_000_000, 12_040_000_000,
                  40_000_000, 0):
            uv = rng.uniform(-5.0, 640.0, (n, 2))
            uv[0] = [-0.5, 0.0]  # zeros after the offset
            for rows in (uv, np.where(np.arange(n)[:, None] % 3 == 1, np.nan, uv)):
                got = ImageAnnotations.FromString(enc.encode(rows, t))
                assert got == fx.image_annotations(rows, t, labels=lab,
                                                   color=(0.0, 1.0, 0.0, 1.0))
        assert len(enc._layouts) == 5  # timestamp lengths 0, 2, 5, 6 and 7 bytes


def _frame_args(name, overrides, method, tmp_path):
    """The arguments of every ``frame_messages`` call of a short logged run."""
    from tfvs_cli.pipeline import runlog

    calls, saved = [], runlog.frame_messages

    def keep(*args, **kwargs):
        calls.append(args)
        return saved(*args, **kwargs)

    runlog.frame_messages = keep
    try:
        from conftest import servo_run
        servo_run(name, {"stop.max_iterations": 6, **overrides}, method=method,
                  out=tmp_path / f"{method}.mcap")
    finally:
        runlog.frame_messages = saved
    assert len(calls) == 6
    return calls


@pytest.mark.parametrize("name, overrides, method", [
    *[("general_motion", {}, m) for m in ("proposed", "homography", "tensor-all",
                                          "tensor-pose", "2.5d", "ibvs", "pbvs")],
    ("general_motion", {"measurement.partial_visibility": {
        "enabled": True, "margin_px": 5.0, "ramp_px": 400.0}}, "proposed"),
    ("pure_translation", {"plant.type": "arm"}, "proposed"),
])
def test_the_frame_payload_is_the_frame_records(name, overrides, method, tmp_path):
    """The per-frame JSON built directly (``frame_payload``) encodes to the bytes of its
    typed reference ``payload(frame_record(...))``: every method's diagnostics, partial
    visibility (weights, a ramp wide enough to weight points down) and the arm's joints."""
    from tfvs_cli.logs import codec, records
    from tfvs_cli.pipeline.runlog import frame_payload, frame_record

    for call in _frame_args(name, overrides, method, tmp_path):
        args = call[1:11]  # (k, ds, meas, m_c, w_T_c, u, d_star, V, state, uv_d_true)
        direct = codec.encode_json(frame_payload(*args))
        assert direct == codec.encode_json(records.payload(frame_record(*args)))
    assert ("weights" in direct.decode()) == bool(overrides.get(
        "measurement.partial_visibility")) and ('"joints"' in direct.decode()) == (
            overrides.get("plant.type") == "arm")


def _messages(path):
    """(topic, log time, bytes) of every message of a run log but its summary (wall time)."""
    from mcap.reader import make_reader

    from tfvs_cli.logs import Topic

    with open(path, "rb") as f:
        return [(c.topic, m.log_time, m.data) for _, c, m in make_reader(f).iter_messages()
                if c.topic != Topic.SUMMARY]


@pytest.mark.parametrize("name, overrides, method", [
    ("general_motion", {}, "proposed"), ("general_motion", {}, "2.5d"),
    ("general_motion", {}, "tensor-pose"),
    ("general_motion", {"measurement.partial_visibility": {
        "enabled": True, "margin_px": 5.0, "ramp_px": 400.0}}, "proposed"),
    ("general_motion", {"measurement.latency_frames": 2}, "ibvs"),
    ("pure_translation", {"plant.type": "arm"}, "proposed"),
    # tracked in rendered images (not logged): the tracker's arrays are held in a batch
    ("general_motion", {"camera.mode": "image", "log.images": False}, "proposed"),
    ("textured_general_motion", {"log.images": False}, "proposed"),
])
def test_frames_in_batches_are_the_frames_one_by_one(name, overrides, method, tmp_path,
                                                     monkeypatch):
    """A run log whose frames are encoded 4 at a time (FrameLog) holds the messages, bytes
    and order, of the same run written frame by frame: 10 frames, so 2 full batches and a
    partial one drained before the summary."""
    from conftest import servo_run

    from tfvs_cli.pipeline import servo

    logs = {}
    for n in (1, 4):
        monkeypatch.setattr(servo, "FRAME_BATCH", n)
        out = tmp_path / f"batch{n}.mcap"
        servo_run(name, {"stop.max_iterations": 10, "stop.error_tol": 0.0, **overrides},
                  method=method, out=out)
        logs[n] = _messages(out)
    assert len([m for m in logs[1] if m[0] == "/servo/frame"]) == 10
    assert logs[4] == logs[1]


def test_a_batch_error_on_the_flusher_thread_reaches_the_loop(tmp_path, monkeypatch):
    """A batch that fails while the writer's flusher thread writes it raises at the loop's
    next add, not never."""
    from conftest import load_scenario

    from tfvs_cli.logs import LogWriter
    from tfvs_cli.pipeline import runlog
    from tfvs_cli.pipeline.record import teach

    ds, _ = teach(load_scenario("general_motion"))
    w = LogWriter(tmp_path / "e.mcap", kind="run", background_flush=False)
    frames = runlog.FrameLog(w, ds, ds.desired.uv, batch=8)

    def fail(*args):
        raise OSError("disk full")

    monkeypatch.setattr(runlog.FrameLog, "_encode", fail)
    frames.add(0, 0, None, None, None, None, 0.0, None, None)
    w.flush()  # as the flusher thread would: the drain fails there, the error is kept
    with pytest.raises(OSError, match="disk full"):
        frames.add(1, 1, None, None, None, None, 0.0, None, None)
    w.close()


def test_batched_encoders_give_the_frame_encoders_bytes():
    """AnnotationEncoder.encode_many and encode_frame_transforms_many give, frame for frame,
    the bytes of encode and encode_frame_transforms: timestamp lengths 0 to 9 bytes in one
    batch, a frame with a NaN row (its own layout), and rotations in each Shepperd branch
    (180° about x, y and z, the identity) among seeded ones; the batched quaternions equal
    the scalar ones bit for bit over 20000 seeded rotations."""
    rng = np.random.default_rng(11)
    ts = [0, 5, 40_000_000, 960_000_000, 1_000_000_000, 12_040_000_000, 40_000_000, 2**63]
    for labels in ([str(i) for i in range(9)], None):
        enc = fx.AnnotationEncoder(labels)
        uv = rng.uniform(-5.0, 640.0, (len(ts), 9, 2))
        uv[2, 3] = np.nan
        stamps = [fx.timestamp_bytes(t) for t in ts]
        assert enc.encode_many(uv, ts, stamps) == [enc.encode(uv[i], t)
                                                   for i, t in enumerate(ts)]
    T = np.array([make_T(so3_exp(rng.normal(size=3)), rng.normal(size=3)) for _ in ts])
    for i, w in enumerate(([np.pi, 0, 0], [0, np.pi, 0], [0, 0, np.pi], [0, 0, 0])):
        T[2 * i + 1, :3, :3] = so3_exp(np.array(w, dtype=float))
    fixed = [fx.transform_tail("world", "desired", make_T(so3_exp([0.1, 0.2, 0.3]),
                                                          [0.0, 0.1, -0.9]))]
    stamps = [fx.timestamp_bytes(t) for t in ts]
    assert fx.encode_frame_transforms_many("world", "camera", T, fixed, stamps) == [
        fx.encode_frame_transforms([("world", "camera", T[i]), *fixed], t)
        for i, t in enumerate(ts)]
    R = np.array([so3_exp(rng.normal(size=3) * 3.0) for _ in range(20000)])
    q = fx._quaternions(R)
    assert np.array_equal(q, np.array([fx._quaternion(r.tolist()) for r in R]))
    assert np.array_equal(np.signbit(q), np.signbit(np.array(
        [fx._quaternion(r.tolist()) for r in R])))
