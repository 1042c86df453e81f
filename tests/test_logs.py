"""Tests of the logs layer: round trips, truncated and killed writers, bad files, repair."""

from __future__ import annotations

import errno
import json
import os
import re
import shutil
import signal
import struct
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import load_scenario
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_protobuf.decoder import DecoderFactory

from tfvs_cli.logs import (
    FORMAT_VERSION,
    LogFormatError,
    LogWriter,
    iter_log,
    read_log,
    repair_log,
)
from tfvs_cli.logs import foxglove as fx

T0 = 1_700_000_000_123_456_789  # a realistic ns time: exercises the Timestamp split


def _bits(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64).view(np.uint64)


def _rodrigues(axis, angle) -> np.ndarray:
    """Rotation about a unit axis, built independently of the quaternion code."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)


def _test_rotations(rng) -> list[np.ndarray]:
    Rs = [np.eye(3)]
    for _ in range(200):
        Rs.append(_rodrigues(rng.normal(size=3), rng.uniform(0, np.pi)))
    for k in range(1, 13):  # approach 180 degrees, where naive trace formulas lose accuracy
        Rs.append(_rodrigues(rng.normal(size=3), np.pi - 10.0**-k))
    for axis in np.eye(3).tolist() + [rng.normal(size=3) for _ in range(5)]:
        Rs.append(_rodrigues(axis, np.pi))
    Rs.append(np.diag([1.0, -1.0, -1.0]))
    Rs.append(np.diag([-1.0, -1.0, 1.0]))
    return Rs


# ------------------------------------------------------------------------------------- JSON


def test_json_round_trip_bit_exact(tmp_path):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(3, 3, 3)) * 10.0 ** rng.integers(-300, 300, size=(3, 3, 3))
    specials = np.array([0.1, -0.0, 5e-324, 2.2250738585072014e-308, 1.7976931348623157e308])
    f32 = rng.normal(size=7).astype(np.float32)
    payload = {
        "T": x,
        "specials": specials,
        "f32": f32,
        "ints": np.arange(5, dtype=np.int64),
        "scalar": np.float64(1.0) / 3.0,
        "int_scalar": np.int32(-7),
        "flag": np.bool_(True),
        "nested": {"list": [np.float64(2.0) ** 0.5, (1, 2)], "s": "ok", "none": None},
    }
    path = tmp_path / "j.mcap"
    with LogWriter(path, kind="run") as w:
        for i in range(3):
            w.write_json("/servo/tensor", "tfvs.TrifocalTensor", payload, T0 + i)
    log = read_log(path)
    msgs = log.messages("/servo/tensor")
    assert [t for t, _ in msgs] == [T0, T0 + 1, T0 + 2]
    d = msgs[0][1]
    np.testing.assert_array_equal(_bits(d["T"]), _bits(x))
    np.testing.assert_array_equal(_bits(d["specials"]), _bits(specials))
    np.testing.assert_array_equal(np.array(d["f32"], dtype=np.float32), f32)
    assert d["ints"] == [0, 1, 2, 3, 4]
    assert _bits(d["scalar"]) == _bits(1.0 / 3.0)
    assert d["int_scalar"] == -7 and d["flag"] is True
    assert d["nested"] == {"list": [2.0**0.5, [1, 2]], "s": "ok", "none": None}
    assert log.channels["/servo/tensor"].schema_name == "tfvs.TrifocalTensor"
    assert log.channels["/servo/tensor"].message_encoding == "json"


def test_json_schema_has_title(tmp_path):
    path = tmp_path / "s.mcap"
    with LogWriter(path, kind="run") as w:
        w.write_json("/servo/twist", "tfvs.Twist", {"v": [0.0, 0.0, 0.0]}, 0)
    with open(path, "rb") as f:
        schemas = list(make_reader(f).get_summary().schemas.values())
    assert [(s.name, s.encoding) for s in schemas] == [("tfvs.Twist", "jsonschema")]
    assert json.loads(schemas[0].data) == {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "tfvs.Twist",
        "type": "object",
    }


def test_json_nonfinite_policy(tmp_path):
    path = tmp_path / "n.mcap"
    with LogWriter(path, kind="run") as w:
        w.write_json("/x", "tfvs.X", {"a": np.array([1.0, np.nan, np.inf, -np.inf])}, 0)
    assert read_log(path).messages("/x")[0][1] == {"a": [1.0, None, None, None]}
    with LogWriter(tmp_path / "r.mcap", kind="run", nonfinite="raise") as w:
        with pytest.raises(ValueError, match="non-finite"):
            w.write_json("/x", "tfvs.X", {"a": [1.0, float("nan")]}, 0)


@pytest.mark.parametrize(
    "payload, err",
    [
        ([1, 2], TypeError),
        ({"a": b"bytes"}, TypeError),
        ({1: 2.0}, TypeError),
        ({"a": np.array(["x"])}, TypeError),
        ({"a": 1j}, TypeError),
    ],
)
def test_json_rejects_unencodable(tmp_path, payload, err):
    with LogWriter(tmp_path / "e.mcap", kind="run") as w, pytest.raises(err):
        w.write_json("/x", "tfvs.X", payload, 0)


# ---------------------------------------------------------------------------------- protobuf


def test_raw_image_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    mono = rng.integers(0, 256, size=(48, 64), dtype=np.uint8)
    rgb = rng.integers(0, 256, size=(48, 64, 3), dtype=np.uint8)
    mono16 = rng.integers(0, 65536, size=(10, 12), dtype=np.uint16)
    strided = rng.integers(0, 256, size=(30, 80), dtype=np.uint8)[:, ::2]  # non-contiguous
    path = tmp_path / "img.mcap"
    with LogWriter(path, kind="dataset") as w:
        w.write_raw_image("/a", "camera", mono, T0)
        w.write_raw_image("/b", "camera", rgb, T0 + 1)
        w.write_raw_image("/c", "camera", mono16, T0 + 2)
        w.write_raw_image("/d", "camera", strided, T0 + 3)
        w.write_compressed_image("/e", "camera", b"\xff\xd8fakejpeg", T0 + 4)
    log = read_log(path)
    assert log.kind == "dataset" and log.format_version == FORMAT_VERSION and not log.truncated
    (t, msg), = log.messages("/a")
    assert isinstance(msg, RawImage)
    assert (t, fx.timestamp_to_ns(msg.timestamp)) == (T0, T0)
    assert (msg.encoding, msg.width, msg.height, msg.step, msg.frame_id) == (
        "mono8", 64, 48, 64, "camera"
    )
    np.testing.assert_array_equal(fx.image_to_array(msg), mono)
    msg = log.messages("/b")[0][1]
    assert (msg.encoding, msg.step) == ("rgb8", 192)
    np.testing.assert_array_equal(fx.image_to_array(msg), rgb)
    msg = log.messages("/c")[0][1]
    assert msg.encoding == "mono16"
    np.testing.assert_array_equal(fx.image_to_array(msg), mono16)
    np.testing.assert_array_equal(fx.image_to_array(log.messages("/d")[0][1]), strided)
    msg = log.messages("/e")[0][1]
    assert (msg.format, msg.data) == ("jpeg", b"\xff\xd8fakejpeg")
    assert log.channels["/a"].schema_name == "foxglove.RawImage"
    assert log.channels["/e"].schema_name == "foxglove.CompressedImage"


def test_raw_image_rejects_bad_dtype(tmp_path):
    with LogWriter(tmp_path / "x.mcap", kind="run") as w, pytest.raises(ValueError, match="image"):
        w.write_raw_image("/a", "camera", np.zeros((4, 4)), 0)


def test_frame_transforms_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    Ts = []
    for R in _test_rotations(rng):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, rng.normal(size=3)
        Ts.append(T)
    path = tmp_path / "tf.mcap"
    with LogWriter(path, kind="run") as w:
        for i, T in enumerate(Ts):
            w.write_frame_transform("/tf", "world", "camera", T, T0 + i)
        w.write_frame_transforms(
            "/tf", [("world", "target", Ts[5]), ("target", "desired", Ts[-3])], T0 + len(Ts)
        )
    msgs = read_log(path).messages("/tf")
    assert len(msgs) == len(Ts) + 1
    for (t, msg), T in zip(msgs, Ts, strict=False):
        assert isinstance(msg, FrameTransforms) and len(msg.transforms) == 1
        tf = msg.transforms[0]
        assert (tf.parent_frame_id, tf.child_frame_id) == ("world", "camera")
        assert fx.timestamp_to_ns(tf.timestamp) == t
        np.testing.assert_array_equal(
            [tf.translation.x, tf.translation.y, tf.translation.z], T[:3, 3]
        )
        np.testing.assert_allclose(fx.transform_to_matrix(tf), T, rtol=0, atol=1e-12)
    d = fx.transforms_to_dict(msgs[-1][1])
    assert list(d) == [("world", "target"), ("target", "desired")]
    np.testing.assert_allclose(d[("target", "desired")], Ts[-3], rtol=0, atol=1e-12)


def test_frame_transform_rejects_non_rigid(tmp_path):
    T = np.eye(4)
    T[0, 0] = 2.0
    with LogWriter(tmp_path / "x.mcap", kind="run") as w:
        with pytest.raises(ValueError, match=r"world_T_camera\[:3, :3\] is not a rotation"):
            w.write_frame_transform("/tf", "world", "camera", T, 0)
        T = np.eye(4)
        T[3, 2] = 0.5
        with pytest.raises(ValueError, match="world_T_camera last row"):
            w.write_frame_transforms("/tf", [("world", "camera", T)], 0)


def test_image_annotations_round_trip(tmp_path):
    rng = np.random.default_rng(4)
    uv = rng.uniform(0, 640, size=(9, 2))
    uv[4] = np.nan  # a lost point is not drawn
    labels = [f"p{i}" for i in range(9)]
    path = tmp_path / "ann.mcap"
    with LogWriter(path, kind="run") as w:
        w.write_image_annotations("/camera/points", uv, T0, labels=labels, color=(0, 1, 0, 1))
        w.write_image_annotations("/camera/desired_points", uv[:3], T0, thickness=5)
    log = read_log(path)
    msg = log.messages("/camera/points")[0][1]
    assert isinstance(msg, ImageAnnotations) and len(msg.points) == 1
    pts = msg.points[0]
    assert pts.type == PointsAnnotation.Type.POINTS and pts.thickness == fx.POINT_SIZE_PX > 2
    assert (pts.outline_color.g, pts.outline_color.r) == (1.0, 0.0)
    keep = np.isfinite(uv).all(axis=1)
    np.testing.assert_allclose(fx.annotation_points(msg), uv[keep], rtol=0, atol=1e-12)
    np.testing.assert_allclose(pts.points[0].x, uv[0, 0] + 0.5, rtol=0, atol=1e-12)
    assert [t.text for t in msg.texts] == [lab for lab, k in zip(labels, keep, strict=True) if k]
    assert fx.timestamp_to_ns(msg.timestamp) == T0
    msg = log.messages("/camera/desired_points")[0][1]
    assert len(msg.texts) == 0 and msg.points[0].thickness == 5.0
    np.testing.assert_allclose(fx.annotation_points(msg), uv[:3], rtol=0, atol=1e-12)


def test_calibration_and_scene_points(tmp_path):
    K = np.array([[800.0, 0.0, 320.5], [0.0, 790.0, 240.25], [0.0, 0.0, 1.0]])
    X = np.random.default_rng(5).normal(size=(9, 3))
    path = tmp_path / "cal.mcap"
    with LogWriter(path, kind="dataset") as w:
        w.write_camera_calibration("/camera/calibration", "camera", K, 640, 480, T0)
        w.write_scene_points("/scene", "target", X, T0, diameter=0.02)
    log = read_log(path)
    cal = log.messages("/camera/calibration")[0][1]
    np.testing.assert_array_equal(fx.calibration_to_K(cal), K)
    assert (cal.width, cal.height, cal.distortion_model, list(cal.D)) == (
        640, 480, "plumb_bob", [0.0] * 5
    )
    np.testing.assert_array_equal(np.array(cal.P).reshape(3, 4)[:, :3], K)
    scene = log.messages("/scene")[0][1]
    np.testing.assert_array_equal(fx.scene_points_array(scene), X)
    ent = scene.entities[0]
    assert ent.frame_id == "target" and ent.spheres[0].size.x == 0.02


def test_independent_decoders_read_our_files(tmp_path):
    """mcap's own indexed reader and mcap_protobuf's decoder accept what we write."""
    path = tmp_path / "ind.mcap"
    img = np.arange(12, dtype=np.uint8).reshape(3, 4)
    with LogWriter(path, kind="run") as w:
        w.write_raw_image("/camera/image", "camera", img, T0)
        w.write_frame_transform("/tf", "world", "camera", np.eye(4), T0)
        w.write_json("/servo/twist", "tfvs.Twist", {"v": [1.0, 2.0, 3.0]}, T0)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "tfvs"
        got = {}
        for _, channel, message, decoded in reader.iter_decoded_messages(
            topics=["/camera/image", "/tf"]
        ):
            got[channel.topic] = (message.log_time, decoded)
    assert got["/camera/image"][0] == T0 and got["/camera/image"][1].data == img.tobytes()
    assert got["/tf"][1].transforms[0].rotation.w == 1.0


# -------------------------------------------------------------------------------- lifecycle


def test_metadata_and_lifecycle(tmp_path):
    path = tmp_path / "m.mcap"
    w = LogWriter(path, kind="run")
    w.write_metadata("config", {"yaml": "a: 1\n"})
    w.write_metadata("provenance", {"git": "abc", "seed": "7"})
    with pytest.raises(ValueError, match="already"):
        w.write_metadata("config", {"x": "y"})
    with pytest.raises(ValueError, match="already"):
        w.write_metadata("tfvs", {"x": "y"})
    with pytest.raises(TypeError):
        w.write_metadata("bad", {"x": 1})
    w.write_json("/a", "tfvs.A", {"x": 1}, 0)
    with pytest.raises(ValueError, match="already carries"):
        w.write_json("/a", "tfvs.B", {"x": 1}, 1)
    with pytest.raises(ValueError, match="already carries"):
        w.write_raw_image("/a", "camera", np.zeros((2, 2), np.uint8), 1)
    with pytest.raises((TypeError, ValueError)):
        w.write_json("/a", "tfvs.A", {"x": 1}, -1)
    w.close()
    w.close()  # idempotent
    assert w.closed
    with pytest.raises(ValueError, match="closed"):
        w.write_json("/a", "tfvs.A", {"x": 1}, 2)
    log = read_log(path)
    assert log.metadata == {
        "tfvs": {"format_version": str(FORMAT_VERSION), "kind": "run"},
        "config": {"yaml": "a: 1\n"},
        "provenance": {"git": "abc", "seed": "7"},
    }
    assert log.profile == "tfvs" and log.library.startswith("foxglove-sdk-python/")
    with pytest.raises(ValueError, match="kind"):
        LogWriter(tmp_path / "k.mcap", kind="other")


def test_exit_closes_on_keyboard_interrupt(tmp_path):
    path = tmp_path / "ki.mcap"
    with pytest.raises(KeyboardInterrupt), LogWriter(path, kind="run") as w:
        w.write_json("/a", "tfvs.A", {"x": 1.5}, 10)
        raise KeyboardInterrupt
    log = read_log(path)
    assert not log.truncated and log.messages("/a") == [(10, {"x": 1.5})]


def test_topics_filter_and_iter_log(tmp_path):
    path = tmp_path / "f.mcap"
    with LogWriter(path, kind="run") as w:
        for i in range(4):
            w.write_json("/a", "tfvs.A", {"i": i}, 100 + i)
            w.write_raw_image("/img", "camera", np.full((2, 2), i, np.uint8), 100 + i)
    log = read_log(path, topics=["/a"])
    assert log.topics == ["/a", "/img"] and log.n_messages == 8
    assert log.channels["/img"].n_messages == 4
    assert [m["i"] for _, m in log.messages("/a")] == [0, 1, 2, 3]
    with pytest.raises(ValueError, match="not loaded"):
        log.messages("/img")
    with pytest.raises(KeyError, match="no topic"):
        log.messages("/nope")
    streamed = list(iter_log(path))
    assert [(topic, t) for topic, t, _ in streamed][:3] == [("/a", 100), ("/img", 100), ("/a", 101)]
    assert [m["i"] for topic, _, m in streamed if topic == "/a"] == [0, 1, 2, 3]


# -------------------------------------------------------------------------- truncated logs


def _write_reference_log(path) -> list[dict]:
    """A log with one chunk per message (flush_interval_s=0) and mixed channels."""
    payloads = []
    with LogWriter(path, kind="run", flush_interval_s=0) as w:
        w.write_metadata("config", {"k": "v"})
        for i in range(12):
            p = {"i": i, "x": np.random.default_rng(i).normal(size=3)}
            payloads.append(p)
            w.write_json("/a", "tfvs.A", p, T0 + i)
            if i % 3 == 0:
                w.write_raw_image("/img", "camera", np.full((4, 6), i, np.uint8), T0 + i)
    return payloads


def test_truncated_at_many_offsets(tmp_path):
    path = tmp_path / "full.mcap"
    payloads = _write_reference_log(path)
    data = path.read_bytes()
    # independent oracle: mcap's indexed reader says where each chunk ends
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary.statistics.chunk_count == summary.statistics.message_count == 16
    chunk_ends = sorted(c.chunk_start_offset + c.chunk_length for c in summary.chunk_indexes)
    md_end = min(m.offset + m.length for m in summary.metadata_indexes if m.name == "tfvs")
    offsets = set(range(0, md_end + 2))
    for e in chunk_ends:
        offsets |= {e - 2, e - 1, e, e + 1, e + 30}
    offsets |= set(range(0, len(data), 41)) | set(range(len(data) - 100, len(data) + 1))
    cut = tmp_path / "cut.mcap"
    n_checked = 0
    for n in sorted(o for o in offsets if 0 <= o <= len(data)):
        cut.write_bytes(data[:n])
        if n < md_end:
            with pytest.raises(LogFormatError) as exc:
                read_log(cut)
            assert "\n" not in str(exc.value)
            continue
        log = read_log(cut)
        assert log.truncated == (n < len(data)), n
        assert log.n_messages == sum(e <= n for e in chunk_ends), n
        msgs = log.messages("/a") if "/a" in log.channels else []
        assert [m["i"] for _, m in msgs] == list(range(len(msgs)))
        for (_, m), p in zip(msgs, payloads, strict=False):
            np.testing.assert_array_equal(_bits(m["x"]), _bits(p["x"]))
        n_checked += 1
    assert n_checked > 100


def test_repair_log(tmp_path):
    path = tmp_path / "full.mcap"
    _write_reference_log(path)
    with open(path, "rb") as f:
        c = make_reader(f).get_summary().chunk_indexes[9]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: c.chunk_start_offset + c.chunk_length // 2])
    broken = read_log(cut)
    assert broken.truncated and broken.n_messages == 9
    fixed_path = tmp_path / "fixed.mcap"
    assert repair_log(cut, fixed_path) == broken.n_messages
    fixed = read_log(fixed_path)
    assert not fixed.truncated and fixed.n_messages == broken.n_messages
    assert fixed.messages("/a") == broken.messages("/a")
    assert fixed.metadata["config"] == {"k": "v"}
    assert fixed.metadata["tfvs.repair"]["source_truncated"] == "true"
    with open(fixed_path, "rb") as f:  # a complete, indexed file for mcap's seeking reader
        stats = make_reader(f).get_summary().statistics
    assert stats.message_count == broken.n_messages
    repair_log(cut, cut)  # in place
    assert not read_log(cut).truncated


_CHILD = textwrap.dedent(
    """
    import sys, time
    from tfvs_cli.logs import LogWriter
    w = LogWriter(sys.argv[1], kind="run", flush_interval_s=0.05)
    for i in range(20):
        w.write_json("/a", "tfvs.A", {"i": i, "t": time.time()}, i)
    print("idle", flush=True)
    time.sleep(0.2)
    print("busy", flush=True)
    i = 20
    while True:
        w.write_json("/a", "tfvs.A", {"i": i, "t": time.time()}, i)
        i += 1
        time.sleep(0.002)
    """
)


def test_killed_writer_keeps_messages_older_than_flush_interval(tmp_path):
    path = tmp_path / "killed.mcap"
    with subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(path)], stdout=subprocess.PIPE, text=True
    ) as proc:
        try:
            assert proc.stdout.readline().strip() == "idle"
            # the writer is idle: the background flusher must still get all 20 messages out
            time.sleep(0.12)
            idle = read_log(path)
            assert idle.truncated and idle.n_messages == 20
            assert proc.stdout.readline().strip() == "busy"
            time.sleep(0.3)
            t_kill = time.time()
            os.kill(proc.pid, signal.SIGKILL)
        finally:
            proc.kill()
            proc.wait()
    log = read_log(path)
    assert log.truncated
    msgs = [m for _, m in log.messages("/a")]
    assert [m["i"] for m in msgs] == list(range(len(msgs)))
    assert len(msgs) > 20 + 50
    # every message written more than flush_interval_s (0.05 s) before the kill is on disk;
    # 0.03 s of slack covers the 2 ms write period and scheduling jitter
    assert msgs[-1]["t"] > t_kill - 0.05 - 0.03


_HOLD_CHILD = textwrap.dedent(
    """
    import sys, time
    from tfvs_cli.logs import LogWriter
    w = LogWriter(sys.argv[1], kind="run", flush_interval_s=0.05)
    held = []
    def drain():
        while held:
            i = held.pop(0)
            w.write_json("/a", "tfvs.A", {"i": i}, i)
    w.defer(drain)
    held.extend(range(20))
    w.hold()
    print("held", flush=True)
    time.sleep(30)
    """
)


def test_held_data_reach_the_file_within_the_flush_interval(tmp_path):
    """Data an owner holds back (LogWriter.defer / hold, as a run's batched frames) are
    written by the background flusher within the flush interval, though the owner writes
    nothing more: a kill after it loses none of them."""
    path = tmp_path / "held.mcap"
    with subprocess.Popen(
        [sys.executable, "-c", _HOLD_CHILD, str(path)], stdout=subprocess.PIPE, text=True
    ) as proc:
        try:
            assert proc.stdout.readline().strip() == "held"
            time.sleep(0.12)
            os.kill(proc.pid, signal.SIGKILL)
        finally:
            proc.kill()
            proc.wait()
    log = read_log(path)
    assert log.truncated
    assert [m["i"] for _, m in log.messages("/a")] == list(range(20))


def test_held_data_are_written_at_close_and_before_each_flush(tmp_path):
    path = tmp_path / "held.mcap"
    w = LogWriter(path, kind="run", background_flush=False)
    held = []

    def drain():
        while held:
            i = held.pop(0)
            w.write_json("/a", "tfvs.A", {"i": i}, i)

    w.defer(drain)
    held.extend(range(3))
    w.flush()
    assert not held and w.n_messages == 3
    held.extend(range(3, 5))
    w.close()
    assert [m["i"] for _, m in read_log(path).messages("/a")] == list(range(5))
    with pytest.raises(ValueError, match="closed"):
        w.defer(drain)


# ------------------------------------------------------------------------------- bad files


def _mcap(path, profile, metadata=None):
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile=profile, library="other")
        if metadata is not None:
            w.add_metadata(*metadata)
        sid = w.register_schema("X", "jsonschema", b"{}")
        cid = w.register_channel("/x", "json", sid)
        w.add_message(cid, log_time=0, data=b"{}", publish_time=0)
        w.finish()


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda p: p.write_bytes(b""), "empty"),
        (lambda p: p.write_bytes(b"hello world, not an mcap file\n"), "not an MCAP"),
        (lambda p: p.write_bytes(np.random.default_rng(0).bytes(5000)), "not an MCAP"),
        (lambda p: p.write_bytes(b"\x89MCA"), "truncated"),
        (lambda p: p.write_bytes(b"\x89MCAP0\r\n"), "truncated"),
        (lambda p: _mcap(p, "ros2"), "profile is 'ros2'"),
        (lambda p: _mcap(p, "tfvs"), "no 'tfvs' metadata"),
        (lambda p: _mcap(p, "tfvs", ("tfvs", {"format_version": "x"})), "format_version"),
        (lambda p: LogWriter(p, kind="run", format_version=FORMAT_VERSION + 1).close(),
         "newer"),
        (lambda p: p.mkdir(), "directory"),
    ],
)
def test_bad_files_raise_log_format_error(tmp_path, make, match):
    path = tmp_path / "bad.mcap"
    make(path)
    with pytest.raises(LogFormatError, match=match) as exc:
        read_log(path)
    assert "\n" not in str(exc.value) and str(path) in str(exc.value)
    assert isinstance(exc.value, ValueError)
    with pytest.raises(LogFormatError):
        repair_log(path, tmp_path / "out.mcap")
    assert not (tmp_path / "out.mcap").exists()


def test_corrupt_chunk_is_damage_not_truncation(tmp_path):
    """A chunk wholly inside the file that fails its checks is damage: read_log raises
    instead of passing the file off as an interrupted recording (truncated)."""
    path = tmp_path / "c.mcap"
    _write_reference_log(path)
    data = bytearray(path.read_bytes())
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    c = chunks[5]
    assert struct.unpack("<B", bytes(data[c.chunk_start_offset : c.chunk_start_offset + 1]))[0] == 6
    data[c.chunk_start_offset + c.chunk_length - 3] ^= 0xFF  # flip bits inside chunk 5's data
    path.write_bytes(bytes(data))
    with pytest.raises(LogFormatError, match=f"damaged: chunk at byte {c.chunk_start_offset}"):
        read_log(path)
    # the same chunk cut off by the end of the file is truncation
    path.write_bytes(bytes(data[: c.chunk_start_offset + c.chunk_length - 1]))
    log = read_log(path)
    assert log.truncated and log.n_messages == 5
    assert "cut off" in log.problem and str(c.chunk_start_offset) in log.problem


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork")
def test_forked_child_never_writes_into_parent_file(tmp_path):
    path = tmp_path / "fork.mcap"
    with LogWriter(path, kind="run") as w:
        w.write_json("/a", "tfvs.A", {"i": 0}, 0)
        pid = os.fork()
        if pid == 0:  # child: writes refuse, close is a no-op on the shared descriptor
            code = 0
            try:
                w.write_json("/a", "tfvs.A", {"i": 99}, 1)
                code = 1
            except RuntimeError:
                w.close()
            os._exit(code)
        _, status = os.waitpid(pid, 0)
        assert os.waitstatus_to_exitcode(status) == 0
        w.write_json("/a", "tfvs.A", {"i": 1}, 2)
    log = read_log(path)
    assert not log.truncated and [m["i"] for _, m in log.messages("/a")] == [0, 1]


# --- format version 2: one typed record per frame, generated schemas, v1 logs, Foxglove -----

ROOT = Path(__file__).resolve().parents[1]
V1_LOGS = sorted((ROOT / "tests" / "data").glob("v1_*.mcap"))
LAYOUT = ROOT / "configs" / "foxglove" / "demo_layout.json"
FOREIGN = ROOT / "tests" / "foreign"


@pytest.fixture(scope="module")
def v2_logs(tmp_path_factory):
    """Logs of every kind the tool writes, small: the demo's dataset and a 4-frame demo run
    (arm, image mode, proposed; trajectory kept), and a 4-frame run of every method on the
    free camera in points mode."""
    from tfvs_cli.control.registry import METHODS
    from tfvs_cli.pipeline.record import load_dataset, record_dataset, teach
    from tfvs_cli.pipeline.reference import compute_reference
    from tfvs_cli.pipeline.servo import run_servo

    d = tmp_path_factory.mktemp("v2")
    demo_cfg = load_scenario("demo_general_motion_arm", {"stop.max_iterations": 4})
    logs = {"dataset": record_dataset(demo_cfg, d / "demo.mcap")}
    ds = load_dataset(logs["dataset"])
    logs["demo"] = d / "demo.proposed.mcap"
    demo = run_servo(ds, compute_reference(ds), out=logs["demo"], keep_trajectory=True)
    free, _ = teach(load_scenario("general_motion", {"stop.max_iterations": 4,
                                                     "plant.type": "free",
                                                     "camera.mode": "points"}))
    ref = compute_reference(free)
    for method in METHODS:
        logs[method] = d / f"free.{method}.mcap"
        run_servo(free, ref, method=method, out=logs[method])
    return logs, demo


def _json_messages(path):
    """``(topic, schema dict, message dict)`` of every JSON message, read with mcap's reader."""
    with open(path, "rb") as f:
        for schema, channel, msg in make_reader(f).iter_messages():
            if channel.message_encoding == "json":
                yield channel.topic, json.loads(schema.data), json.loads(msg.data)


def _undeclared(value, schema, path="") -> list[str]:
    """Key paths of ``value`` that ``schema`` does not list (objects with
    ``additionalProperties: false`` only; free-keyed objects are open by design)."""
    out = []
    if isinstance(value, dict) and schema.get("type") == "object":
        props = schema.get("properties", {})
        for key, v in value.items():
            if key in props:
                out += _undeclared(v, props[key], f"{path}.{key}")
            elif schema.get("additionalProperties", True) is False and not any(
                    re.match(p, key) for p in schema.get("patternProperties", {})):
                out.append(f"{path}.{key}")
    elif isinstance(value, list) and schema.get("type") == "array":
        for i, v in enumerate(value):
            out += _undeclared(v, schema.get("items", {}), f"{path}[{i}]")
    return out


def _foxglove_problems(schema, path="") -> list[str]:
    """Twin of Foxglove's JSON Schema parser's rules (foxglove/mcap,
    typescript/support/src/parseJsonSchema.ts): an object has one ``type: object`` and
    ``properties``; a field has one scalar, object or array type; array items are scalars or
    objects (no arrays of arrays, no unions, no null)."""
    scalars = {"boolean", "string", "number", "integer"}
    if schema.get("type") != "object" or not isinstance(schema.get("properties"), dict):
        return [f"{path}: not an object with properties"]
    out = []
    for name, f in schema["properties"].items():
        t = f.get("type")
        t = t if isinstance(t, str) else repr(t)  # a list of types is a union
        if t == "object":
            out += _foxglove_problems(f, f"{path}.{name}")
        elif t == "array":
            it = f.get("items", {}).get("type")
            if it == "object":
                out += _foxglove_problems(f["items"], f"{path}.{name}[]")
            elif not isinstance(it, str) or it not in scalars:
                out.append(f"{path}.{name}: array items of type {it!r}")
        elif t not in scalars:
            out.append(f"{path}.{name}: type {t}")
    return out


@pytest.mark.parametrize("path", V1_LOGS, ids=lambda p: p.name)
def test_format_version_1_logs_still_replay(path):
    from tfvs_cli.pipeline.replay import replay_run

    log = read_log(path)
    assert log.format_version == 1 < FORMAT_VERSION and "/servo/frame" not in log.channels
    out = replay_run(path)
    assert out["frames"] == len(log.messages("/servo/twist")) > 0
    assert not out["truncated"]
    # equal to rounding, not to the bit: the fixtures were written on another CPU (numpy's
    # OpenBLAS picks its kernels by CPU; measured here 2.6e-16 for IBVS), and the proposed one
    # before the null-vector deflation fix (tensor/trifocal.py), which changes the numpy
    # path's rounding on noise-free data. A log written here replays bit for bit (below).
    assert out["max_abs_diff"] < 1e-12


def test_a_run_log_has_one_json_record_per_frame_and_replays_bit_exact(v2_logs):
    from tfvs_cli.pipeline.replay import replay_run

    logs, demo = v2_logs
    n = demo.summary["iterations"]
    log = read_log(logs["demo"])
    assert log.format_version == FORMAT_VERSION and n == 4
    per_topic = {}
    for topic, _, _ in _json_messages(logs["demo"]):
        per_topic[topic] = per_topic.get(topic, 0) + 1
    assert per_topic == {"/run/config": 1, "/scene/points": 1, "/servo/frame": n,
                         "/run/summary": 1}
    assert replay_run(logs["demo"])["max_abs_diff"] == 0.0
    # the v1 per-frame topics are views of the records, bit for bit the run's own numbers
    tr = demo.trajectory
    tw = np.array([m["v"] + m["w"] for _, m in log.messages("/servo/twist")])
    np.testing.assert_array_equal(_bits(tw), _bits(tr["twist"]))
    pose = np.array([m["w_T_c"] for _, m in log.messages("/truth/pose")])
    np.testing.assert_array_equal(_bits(pose), _bits(tr["w_T_c"]))
    feats = log.messages("/servo/features")
    np.testing.assert_array_equal(_bits([m["uv"] for _, m in feats]), _bits(tr["uv_meas"]))
    assert [m["k"] for _, m in feats] == list(range(n))
    assert [t for t, _ in feats] == [t for t, _ in log.messages("/servo/frame")]
    assert log.channels["/servo/features"].view_of == "/servo/frame"
    (_, joints), = log.messages("/robot/joint_states")[:1]
    assert np.array(joints["w_T_c"]).shape == (4, 4) and len(joints["q"]) == 6
    streamed = [(t, m) for tp, t, m in iter_log(logs["demo"], topics=["/servo/twist"])]
    assert streamed == log.messages("/servo/twist")


def test_every_json_message_validates_against_its_generated_schema(v2_logs):
    import jsonschema

    logs, _ = v2_logs
    seen = set()
    for name, path in logs.items():
        for topic, schema, msg in _json_messages(path):
            assert schema["properties"], (name, topic)  # a real schema, not {"type": "object"}
            jsonschema.Draft202012Validator(schema).validate(msg)
            assert _undeclared(msg, schema) == [], (name, topic)
            seen.add((topic, schema["title"]))
    assert {("/servo/frame", "tfvs.ServoFrame"), ("/run/summary", "tfvs.Summary"),
            ("/run/config", "tfvs.Config"), ("/scene/points", "tfvs.ScenePoints"),
            ("/dataset/views", "tfvs.DatasetView"), ("/dataset/config", "tfvs.Config")} <= seen
    # every method's diagnostics and the arm's joints were among them
    frames = [m for p in logs.values() for t, _, m in _json_messages(p) if t == "/servo/frame"]
    assert any("joints" in m for m in frames) and any("tensor" in m for m in frames)
    assert {k for m in frames for k in m.get("diag", {})} >= {"e", "H", "cond_L", "rho"}


def test_the_schema_checks_can_fail():
    import jsonschema

    from tfvs_cli.logs import records

    schema = records.json_schema(records.ServoFrame)
    good = {"k": 0, "features": {"uv": [1.0, 2.0], "m": [0.0, 0.0, 1.0], "Z": [1.0]},
            "errors": {"error": 1.0, "translation_error_m": 0.1, "rotation_error_rad": 0.2,
                       "feature_error_px": 3.0},
            "twist": {"v": [0.0] * 3, "w": [0.0] * 3}, "truth": {"w_T_c": [0.0] * 16}}
    jsonschema.validate(good, schema)
    bad = json.loads(json.dumps(good))
    bad["twist"]["spin"] = 1.0
    assert _undeclared(bad, schema) == [".twist.spin"]
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, schema)
    bad = json.loads(json.dumps(good))
    bad["truth"]["w_T_c"] = [[1.0] * 4] * 4  # v1's nested shape is not v2's
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, schema)
    with pytest.raises(TypeError, match="tfvs.ControlDiag has no field zeta.*records.py"):
        records.from_mapping(records.ControlDiag, {"e": np.zeros(2), "zeta": 1.0})
    assert _foxglove_problems({"type": "object", "properties": {
        "uv": {"type": "array", "items": {"type": "array"}}, "x": {"type": ["number", "null"]}}
    }) == [".uv: array items of type 'array'", ".x: type ['number', 'null']"]
    assert _foxglove_problems({"type": "object"}) == [": not an object with properties"]


def test_every_field_has_a_description_and_foxglove_can_parse_every_schema(v2_logs):
    from tfvs_cli.logs import records

    def leaves(schema, path=""):
        for name, f in schema.get("properties", {}).items():
            yield f"{path}.{name}", f
            yield from leaves(f, f"{path}.{name}")
            yield from leaves(f.get("items", {}), f"{path}.{name}[]")

    for cls in (records.ServoFrame, records.Summary, records.ScenePoints, records.DatasetView):
        schema = records.json_schema(cls)
        assert _foxglove_problems(schema) == [], cls
        for path, f in leaves(schema):
            assert f.get("description"), (cls.__name__, path)
    logs, _ = v2_logs
    for path in logs.values():
        for topic, schema, _ in _json_messages(path):
            assert _foxglove_problems(schema) == [], topic
    # units travel in the descriptions
    props = records.json_schema(records.ServoFrame)["properties"]
    assert props["twist"]["properties"]["v"]["description"].endswith("[m/s]")
    assert props["truth"]["properties"]["w_T_c"]["x-shape"] == [4, 4]
    assert "flattened row-major" in props["features"]["properties"]["uv"]["description"]


def test_a_field_added_to_a_record_appears_in_its_schema_and_messages(tmp_path):
    """The partial-visibility work adds per-point fields to the frame's features: declared
    once in the record class, they reach the schema and the log with nothing else to edit."""
    from dataclasses import dataclass

    import jsonschema

    from tfvs_cli.logs import records

    @dataclass(slots=True)
    class FeaturesPlus(records.Features):
        visible: np.ndarray = records.quantity("point in view", shape=("N",), items="boolean",
                                               optional=True)
        weights: np.ndarray = records.quantity("weight of each point", shape=("N",),
                                               optional=True)

    schema = records.json_schema(FeaturesPlus)
    assert schema["properties"]["visible"] == {
        "type": "array", "description": "point in view", "items": {"type": "boolean"},
        "x-shape": ["N"]}
    assert "weights" in schema["properties"] and "visible" not in schema["required"]
    uv = np.arange(6.0).reshape(3, 2)
    rec = FeaturesPlus(uv=uv, m=np.ones((3, 3)), Z=np.ones(3),
                       visible=np.array([True, False, True]))
    with LogWriter(tmp_path / "f.mcap", kind="run") as w:
        w.write_record("/f", rec, 0)
    (topic, logged_schema, msg), = _json_messages(tmp_path / "f.mcap")
    assert logged_schema == json.loads(json.dumps(schema)) and "weights" not in msg
    assert msg["visible"] == [True, False, True] and msg["uv"] == uv.ravel().tolist()
    jsonschema.validate(msg, schema)
    assert records.unflatten(FeaturesPlus, msg)["uv"] == uv.tolist()


def test_tf_has_no_camera_link_and_point_markers_are_readable(v2_logs):
    logs, _ = v2_logs
    log = read_log(logs["demo"])
    (_, tf), = log.messages("/tf")[:1]
    children = {t.child_frame_id for t in tf.transforms}
    assert "camera_link" not in children
    assert {"camera", "desired", "base_link", "wrist_3_link"} <= children
    (_, ann), = log.messages("/camera/points")[:1]
    assert ann.points[0].thickness >= 6.0 and len(ann.points[0].points) == 9
    assert [t.text for t in ann.texts] == [str(i) for i in range(9)]
    assert all(t.font_size >= 12.0 and t.background_color.a > 0 for t in ann.texts)


def _layout_paths(layout) -> tuple[set[str], set[str], list[str]]:
    """Topics, /tf frames and plot message paths that a Foxglove layout refers to."""
    topics, frames, paths = set(), set(), []
    for panel_id, cfg in layout["configById"].items():
        kind = panel_id.split("!")[0]
        if kind == "Image":
            mode = cfg["imageMode"]
            topics |= {mode["imageTopic"], mode["calibrationTopic"], *mode["annotations"]}
        elif kind == "3D":
            topics |= set(cfg["topics"])
            frames |= {k.removeprefix("frame:") for k in cfg["transforms"]}
            frames.add(cfg["followTfFrame"])
        elif kind == "Plot":
            paths += [p["value"] for p in cfg["paths"]]
        else:
            raise AssertionError(f"unexpected panel {panel_id}")
    return topics, frames, paths


def test_the_foxglove_layout_names_topics_and_fields_of_a_demo_log(v2_logs):
    logs, _ = v2_logs
    layout = json.loads(LAYOUT.read_text())
    topics, frames, paths = _layout_paths(layout)
    log = read_log(logs["demo"])
    assert topics <= set(log.topics), topics - set(log.topics)
    tf_frames = {f for _, m in log.messages("/tf") for t in m.transforms
                 for f in (t.parent_frame_id, t.child_frame_id)}
    assert frames <= tf_frames, frames - tf_frames
    messages = {}
    for topic, schema, msg in _json_messages(logs["demo"]):
        messages.setdefault(topic, (schema, msg))
    assert len(paths) >= 10
    for path in paths:
        m = re.fullmatch(r"(/[\w/]+)\.(.+)", path)
        assert m, path
        schema, value = messages[m[1]]
        for name, index in re.findall(r"(\w+)(?:\[(\d+)\])?", m[2]):
            schema, value = schema["properties"][name], value[name]  # a field of both
            if index:
                schema, value = schema["items"], value[int(index)]
        assert schema["type"] == "number" and isinstance(value, float), path
    # the layout names every panel in its mosaic
    ids = set(re.findall(r'"(\w+![\w-]+)"', json.dumps(layout["layout"])))
    assert ids == set(layout["configById"])


@pytest.mark.skipif(shutil.which("node") is None, reason="node is not installed")
def test_a_foreign_reader_reads_every_log(v2_logs):
    """@mcap/core reads each log (CRCs checked), every protobuf channel matches the official
    Foxglove definition and decodes identically with it, every JSON message validates with
    ajv, and every JSON schema follows Foxglove's parser's rules (tests/foreign)."""
    if not (FOREIGN / "node_modules" / "@mcap" / "core").is_dir():
        pytest.skip("tests/foreign has no node_modules: run `npm ci --prefix tests/foreign`")
    logs, _ = v2_logs
    paths = [str(p) for p in logs.values()]
    out = subprocess.run(["node", str(FOREIGN / "check_mcap.mjs"), *paths],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    lines = [json.loads(s) for s in out.stdout.splitlines()]
    assert [x["path"] for x in lines] == paths and all(x["problems"] == 0 for x in lines)
    demo = next(x for x in lines if x["path"] == str(logs["demo"]))
    assert demo["counts"]["/servo/frame"] == demo["counts"]["/camera/image"] == 4
    # ... and it does fail: format version 1's permissive schemas break Foxglove's parser
    out = subprocess.run(["node", str(FOREIGN / "check_mcap.mjs"), str(V1_LOGS[0])],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 1 and 'an object needs "properties"' in out.stderr


@pytest.mark.parametrize("n", [9, 300])
def test_direct_encoders_equal_the_protobuf_builders(n):
    """The per-frame annotation and transform encoders write the messages the protobuf
    builders write: equal after parsing (annotations), and the same frames with the same
    translations and rotations to 1 ulp (transforms: the scalar quaternion's normalisation)."""
    rng = np.random.default_rng(n)
    uv = rng.uniform(-5.0, 640.0, size=(n, 2))
    uv[3] = np.nan  # lost: neither drawn nor labelled
    uv[5] = [-0.5, 0.0]  # zeros after the offset: written although protobuf would omit them
    labels = [f"p{i}" for i in range(n)]
    for lab in (labels, None):
        enc = fx.AnnotationEncoder(lab, color=(0.0, 1.0, 0.0, 1.0))
        got = ImageAnnotations.FromString(enc.encode(uv, T0))
        assert got == fx.image_annotations(uv, T0, labels=lab, color=(0.0, 1.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="labels"):
        fx.AnnotationEncoder(labels).encode(uv[:-1], T0)
    Rs = _test_rotations(rng)[: max(n, 9)]
    tfs = [("world", f"link_{i}", np.block([[R, rng.normal(size=(3, 1))], [0, 0, 0, 1]]))
           for i, R in enumerate(Rs)]
    got = FrameTransforms.FromString(fx.encode_frame_transforms(tfs, T0))
    want = fx.frame_transforms(tfs, T0)
    assert len(got.transforms) == len(want.transforms) == len(tfs)
    for a, b in zip(got.transforms, want.transforms, strict=True):
        assert (a.parent_frame_id, a.child_frame_id, a.timestamp) == \
            (b.parent_frame_id, b.child_frame_id, b.timestamp)
        assert (a.translation.x, a.translation.y, a.translation.z) == \
            (b.translation.x, b.translation.y, b.translation.z)
        qa = [a.rotation.x, a.rotation.y, a.rotation.z, a.rotation.w]
        qb = [b.rotation.x, b.rotation.y, b.rotation.z, b.rotation.w]
        np.testing.assert_allclose(qa, qb, rtol=0, atol=2.3e-16)
        assert qa[3] >= 0.0


class _FullDisk:
    """A file whose writes fail as on a full disk."""

    def write(self, data):
        raise OSError(errno.ENOSPC, "No space left on device")

    def seek(self, offset, whence=0):
        return 0

    def flush(self):
        pass

    def close(self):
        pass


def test_a_failed_write_raises_its_oserror_at_once_and_at_close(tmp_path):
    """The SDK's writer logs a failed write and goes on; the LogWriter raises the write's
    OSError at the message that met it, at every later one, and at close."""
    w = LogWriter(tmp_path / "full.mcap", kind="run", background_flush=False)
    w._file._f = _FullDisk()
    for i in range(3):
        with pytest.raises(OSError) as err:
            w.write_json("/a", "tfvs.A", {"i": i}, i)
        assert err.value.errno == errno.ENOSPC
    with pytest.raises(OSError, match="No space left"):
        w.close()
    assert w.closed


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_a_full_device_is_an_oserror_at_open():
    with pytest.raises(OSError) as err:
        LogWriter("/dev/full", kind="run")
    assert err.value.errno == errno.ENOSPC
