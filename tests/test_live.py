"""``--live``: the log's channels over the Foxglove WebSocket protocol, checked with a real
WebSocket client (the ``websockets`` package) on 127.0.0.1 only, against the MCAP log of the
same run; the options' checks; and the cost when off (no foxglove-sdk import).

Frame layout (Foxglove WebSocket protocol v1; subprotocol ``foxglove.websocket.v1``, or
``foxglove.sdk.v1`` for foxglove-sdk >= 0.30, which keeps the same frames): text
frames are JSON with an ``op`` (``serverInfo``, ``advertise``, ...); a binary Message Data
frame is ``0x01``, uint32 subscription id, uint64 timestamp (ns), payload, little-endian.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from typer.testing import CliRunner

from tfvs_cli.cli.app import app
from tfvs_cli.config.scenario import load_config, with_overrides
from tfvs_cli.errors import ConfigError
from tfvs_cli.logs import Frame, Topic, read_log
from tfvs_cli.logs.foxglove import transforms_to_dict
from tfvs_cli.logs.live import LiveServer, check_host, is_loopback

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "configs" / "scenarios"
LOCALHOST = "127.0.0.1"  # the only address these tests ever bind or connect to
#: What the Foxglove app offers: foxglove-sdk 0.30 accepts only ``foxglove.sdk.v1`` (same frame
#: layout as ``foxglove.websocket.v1``), older servers only ``foxglove.websocket.v1``.
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
MESSAGE_DATA = struct.Struct("<BIQ")  # opcode, subscription id, timestamp (ns)
runner = CliRunner()


def _tfvs() -> list[str]:
    tfvs = shutil.which("tfvs", path=os.path.dirname(sys.executable))
    return [tfvs] if tfvs else [sys.executable, "-m", "tfvs_cli"]


def _record(tmp_path: Path, overrides: dict, name: str) -> Path:
    """A dataset of Table 1's pure translation case (30 Hz)."""
    cfg = with_overrides(load_config(SCENARIOS / "pure_translation.yaml"), overrides)
    cfg_path = tmp_path / f"{name}.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg.dump()))
    ds = tmp_path / f"{name}.mcap"
    r = runner.invoke(app, ["record", str(cfg_path), "--out", str(ds)])
    assert r.exit_code == 0, r.output
    return ds


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return _record(tmp_path_factory.mktemp("live"), {}, "pt")


def _start_live(args: list[str]) -> tuple[subprocess.Popen, str]:
    """Start ``tfvs <args> --live --live-port 0``; the ws:// URL it prints on stderr."""
    proc = subprocess.Popen(_tfvs() + args + ["--live", "--live-host", LOCALHOST,
                                              "--live-port", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    for line in proc.stderr:
        text = line.decode()
        if "live on ws://" in text:
            url = text.split("live on ", 1)[1].split()[0]
            assert url.startswith(f"ws://{LOCALHOST}:") and not url.endswith(":0")
            return proc, url
    proc.wait(timeout=60)
    raise AssertionError(f"no ws:// URL on stderr (exit {proc.returncode})")


def _watch(url: str, topics: set[str], *, stop_after: int | None = None, on_stop=None):
    """A Foxglove WebSocket client: subscribe to ``topics`` as they are advertised and
    collect Message Data frames until the server closes the connection.

    Returns
    -------
    info : dict
        The serverInfo message.
    channels : dict
        Advertised channels by topic.
    got : dict of topic to list of (timestamp_ns, payload bytes)
    """
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    channels, subs, got = {}, {}, defaultdict(list)
    by_id = {}  # channel id -> topic

    def subscribe(ws, ids):
        new = []
        for cid in ids:
            subs[len(subs) + 1] = by_id[cid]
            new.append({"id": len(subs), "channelId": cid})
        ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))

    with connect(url, subprotocols=SUBPROTOCOLS, open_timeout=60, max_size=None) as ws:
        assert ws.subprotocol in SUBPROTOCOLS
        info = json.loads(ws.recv(timeout=60))
        try:
            while True:
                frame = ws.recv(timeout=60)
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    if msg["op"] == "advertise":
                        ids = []
                        for ch in msg["channels"]:
                            channels[ch["topic"]] = ch
                            by_id[ch["id"]] = ch["topic"]
                            if ch["topic"] in topics and ch["topic"] not in subs.values():
                                ids.append(ch["id"])
                        if ids:
                            subscribe(ws, ids)
                    elif msg["op"] == "status" and "Unknown channel ID: " in msg["message"]:
                        # foxglove-sdk 0.30 can advertise a new channel a moment before it
                        # accepts subscriptions to it (seen once in ~15 runs): subscribe again
                        subscribe(ws, [int(msg["message"].rsplit(" ", 1)[1])])
                    continue
                opcode, sub_id, ts = MESSAGE_DATA.unpack_from(frame)
                assert opcode == 0x01
                got[subs[sub_id]].append((ts, bytes(frame[MESSAGE_DATA.size:])))
                if stop_after is not None and sum(map(len, got.values())) == stop_after:
                    on_stop()
        except ConnectionClosed:
            pass
    return info, channels, got


def _raw_log(path: Path):
    """The MCAP file's channels (topic -> (channel, schema)) and raw messages
    (topic -> [(log_time, bytes)])."""
    raw = defaultdict(list)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        chans = {c.topic: (c, summary.schemas[c.schema_id]) for c in summary.channels.values()}
        for _, ch, msg in reader.iter_messages(log_time_order=True):
            raw[ch.topic].append((msg.log_time, msg.data))
    return chans, raw


def _assert_mirrors(channels: dict, log_channels: dict) -> None:
    """Every log channel was advertised with its encoding, schema name and schema bytes."""
    assert set(channels) == set(log_channels)
    for topic, (ch, schema) in log_channels.items():
        adv = channels[topic]
        assert adv["encoding"] == ch.message_encoding, topic
        assert adv["schemaName"] == schema.name, topic
        assert adv.get("schemaEncoding", schema.encoding) == schema.encoding, topic
        sent = (base64.b64decode(adv["schema"]) if schema.encoding == "protobuf"
                else adv["schema"].encode())
        assert sent == schema.data, topic


def _assert_contiguous(received: list, logged: list, topic: str) -> None:
    """The received messages are a run of consecutive logged messages, bytes and times
    equal (the WebSocket timestamp is the log time).

    One message may come twice: the SDK can make a subscription live before it calls the
    listener that sends the latched copy, so the messages logged in between arrive first and
    the copy (the latest of them, sent under the server's lock) follows them. That copy is
    the one message whose time does not increase; it must equal the message before it.
    """
    assert received, f"no {topic} message received"
    times_in = [t for t, _ in received]
    back = [j for j in range(1, len(received)) if times_in[j] <= times_in[j - 1]]
    assert len(back) <= 1, (topic, back[:5])
    if back:
        j = back[0]
        assert received[j] == received[j - 1], (topic, j)
        received = received[:j] + received[j + 1:]
    times = [t for t, _ in logged]
    i = times.index(received[0][0])
    got, want = received, logged[i:i + len(received)]
    if got != want:  # say where, instead of printing two lists of bytes
        n = min(len(got), len(want))
        k = next((k for k in range(n) if got[k] != want[k]), n)
        raise AssertionError(
            f"{topic}: {len(got)} received from log index {i}, {len(want)} logged from "
            f"there; first difference at {k}: received times {[t for t, _ in got[k:k + 3]]}, "
            f"logged {[t for t, _ in want[k:k + 3]]}")


def test_live_servo_streams_the_numbers_of_its_log(dataset, tmp_path):
    log = tmp_path / "run.mcap"
    # 956 frames (32 s at 30 Hz) at 6x real time: ~5 s, to connect and subscribe mid-run.
    # Faster, this Python client lags on a loaded machine, and the SDK drops the oldest
    # messages of a viewer more than its backlog (1024 messages) behind
    proc, url = _start_live(["servo", str(dataset), "--out", str(log), "--no-progress",
                             "--json", "--live-speed", "6"])
    try:
        info, channels, got = _watch(url, {Topic.FRAME, Topic.TF, Topic.CALIBRATION,
                                           Topic.SCENE_POINTS, Topic.SUMMARY})
    except BaseException:
        proc.kill()  # a client that fails must not leave the run going
        raise
    finally:
        out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err.decode()
    summary = json.loads(out.decode().splitlines()[0])
    assert summary["converged"]
    assert info["op"] == "serverInfo" and info["name"] == "tfvs"

    log_channels, raw = _raw_log(log)
    _assert_mirrors(channels, log_channels)
    contents = read_log(log)
    assert not contents.truncated
    twists = dict(contents.messages(Topic.TWIST))  # a view of /servo/frame's twist field
    assert len(twists) == summary["iterations"]
    poses = dict(contents.messages(Topic.TRUE_POSE))
    _assert_contiguous(got[Topic.FRAME], raw[Topic.FRAME], Topic.FRAME)
    _assert_contiguous(got[Topic.TF], raw[Topic.TF], Topic.TF)
    # written once, at the start (most likely before the client subscribed): latched
    for topic in (Topic.CALIBRATION, Topic.SCENE_POINTS):
        _assert_contiguous(got[topic], raw[topic], topic)
        assert len(raw[topic]) == 1
    # the end of the run reaches the viewer before the server stops
    assert got[Topic.SUMMARY] == raw[Topic.SUMMARY]
    assert got[Topic.FRAME][-1] == raw[Topic.FRAME][-1]
    # decoded: the per-frame servo state and the camera pose equal the log's numbers
    for t, payload in got[Topic.FRAME]:
        frame = json.loads(payload)
        assert frame["twist"] == twists[t]
    from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms

    for t, payload in got[Topic.TF]:
        tf = transforms_to_dict(FrameTransforms.FromString(payload))
        w_T_c = np.array(poses[t]["w_T_c"])
        np.testing.assert_array_equal(tf[(Frame.WORLD, Frame.CAMERA)][:3, 3], w_T_c[:3, 3])
        # the rotation goes through a quaternion: equal to rounding
        np.testing.assert_allclose(tf[(Frame.WORLD, Frame.CAMERA)][:3, :3], w_T_c[:3, :3],
                                   rtol=0, atol=1e-12)


def test_live_servo_interrupted_leaves_a_readable_log_and_stops(tmp_path):
    ds = _record(tmp_path, {"stop.max_iterations": 100000, "stop.error_tol": 0.0}, "long")
    log = tmp_path / "killed.mcap"
    proc, url = _start_live(["servo", str(ds), "--out", str(log), "--no-progress"])
    try:
        # SIGTERM once 20 error messages came: the server must then close the connection
        _, _, got = _watch(url, {Topic.FRAME}, stop_after=20,
                           on_stop=lambda: proc.send_signal(signal.SIGTERM))
    except BaseException:
        proc.kill()
        raise
    finally:
        _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err.decode()
    contents = read_log(log)
    assert not contents.truncated
    (_, summary), = contents.messages(Topic.SUMMARY)
    assert summary["status"] == "interrupted"
    _, raw = _raw_log(log)
    _assert_contiguous(got[Topic.FRAME], raw[Topic.FRAME], Topic.FRAME)
    assert len(got[Topic.FRAME]) >= 20


def test_live_record_streams_the_dataset(tmp_path):
    ds = tmp_path / "pt.mcap"
    proc, url = _start_live(["record", str(SCENARIOS / "pure_translation.yaml"),
                             "--out", str(ds), "--live-speed", "0.2"])
    try:
        # the second view comes 5 s after the first (1 s of log time at 0.2x); the first
        # view, written before the client subscribed, comes latched
        _, channels, got = _watch(url, {Topic.TF, Topic.CALIBRATION})
    except BaseException:
        proc.kill()
        raise
    finally:
        _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err.decode()
    log_channels, raw = _raw_log(ds)
    _assert_mirrors(channels, log_channels)
    assert [t for t, _ in raw[Topic.TF]] == [0, 1_000_000_000]
    for topic in (Topic.TF, Topic.CALIBRATION):
        _assert_contiguous(got[topic], raw[topic], topic)
    assert got[Topic.TF][-2:] == raw[Topic.TF]


@pytest.fixture
def busy_port():
    """A port that something else listens on (127.0.0.1)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((LOCALHOST, 0))
        s.listen()
        yield s.getsockname()[1]


def test_port_in_use_exits_2_and_writes_nothing(dataset, tmp_path, busy_port):
    out = tmp_path / "runs" / "run.mcap"
    r = runner.invoke(app, ["servo", str(dataset), "--out", str(out), "--no-progress",
                            "--live", "--live-port", str(busy_port)])
    assert r.exit_code == 2, r.output
    assert f"--live-port: cannot serve on {LOCALHOST}:{busy_port}" in r.output
    assert "in use" in r.output
    assert not out.exists() and not out.parent.exists()
    ds = tmp_path / "ds.mcap"
    r = runner.invoke(app, ["record", str(SCENARIOS / "pure_translation.yaml"), "--out",
                            str(ds), "--live", "--live-port", str(busy_port)])
    assert r.exit_code == 2, r.output
    assert "in use" in r.output
    assert list(tmp_path.glob("ds.mcap*")) == []


@pytest.mark.parametrize("host, loopback", [
    ("127.0.0.1", True), ("127.3.2.1", True), ("::1", True), ("localhost", True),
    ("0.0.0.0", False), ("192.168.1.10", False), ("::", False), ("example.org", False),
    ("", False),
])
def test_only_loopback_hosts_unless_allowed(host, loopback):
    assert is_loopback(host) is loopback
    if loopback:
        assert check_host(host) == host
    else:
        with pytest.raises(ConfigError, match="--live-host"):
            check_host(host)
        if host:
            assert check_host(host, allow_remote=True) == host


def test_cli_refuses_a_remote_host_before_any_work(dataset, tmp_path):
    out = tmp_path / "run.mcap"
    r = runner.invoke(app, ["servo", str(dataset), "--out", str(out), "--no-progress",
                            "--live", "--live-host", "0.0.0.0"])
    assert r.exit_code == 2, r.output
    assert "--live-host: 0.0.0.0 is not a loopback address" in r.output
    assert "--live-allow-remote" in r.output
    assert not out.exists()


@pytest.mark.parametrize("kwargs, key", [
    ({"port": 70000}, "--live-port"), ({"port": -1}, "--live-port"),
    ({"port": True}, "--live-port"), ({"speed": -1.0}, "--live-speed"),
    ({"speed": float("nan")}, "--live-speed"),
])
def test_live_server_refuses_bad_options(kwargs, key):
    with pytest.raises(ConfigError, match=key):
        LiveServer(LOCALHOST, **{"port": 0, **kwargs})


def test_live_server_stops_on_every_exit_path():
    """Leaving the context, by an exception too, frees the port; close is idempotent."""
    with pytest.raises(RuntimeError, match="boom"), LiveServer(LOCALHOST, 0) as live:
        port = live.port
        assert live.url == f"ws://{LOCALHOST}:{port}"
        raise RuntimeError("boom")
    assert live.closed
    live.close()
    live.log(1, b"{}", 0)  # after close: ignored, no error
    # the SDK closes its listener on its own thread just after stop() returns: wait for it
    # (bounded; a server that is not stopped keeps the port and fails the test)
    deadline = time.monotonic() + 30.0
    while True:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind((LOCALHOST, port))
                break
            except OSError:
                assert time.monotonic() < deadline, f"port {port} still bound after close()"
        time.sleep(0.01)


def test_pace_follows_the_simulation_clock(monkeypatch):
    """pace() sleeps until t / speed after the first call's wall time, never before."""
    import tfvs_cli.logs.live as live_mod

    clock = [100.0]
    sleeps = []
    monkeypatch.setattr(live_mod.time, "monotonic", lambda: clock[0])
    monkeypatch.setattr(live_mod.time, "sleep", lambda s: (sleeps.append(s),
                                                           clock.__setitem__(0, clock[0] + s)))
    with LiveServer(LOCALHOST, 0, speed=2.0) as live:
        live.pace(0)  # origin
        clock[0] += 0.1
        live.pace(1_000_000_000)  # due at 100 + 0.5
        assert sleeps == [pytest.approx(0.4, abs=1e-12)]
        clock[0] += 1.0  # a slow frame: behind the pace, no sleep
        live.pace(1_500_000_000)
        assert len(sleeps) == 1
    with LiveServer(LOCALHOST, 0, speed=0.0) as live:
        live.pace(0)
        live.pace(10**12)
        assert len(sleeps) == 1


# The probe prints whether foxglove-sdk (module ``foxglove``; the schemas are the separate
# ``foxglove_schemas_protobuf``) was imported, at interpreter exit, after ``main``.
_PROBE = """
import atexit, sys
atexit.register(lambda: print("FOXGLOVE_IMPORTED=" + str("foxglove" in sys.modules),
                              file=sys.stderr))
from tfvs_cli.cli.app import main
sys.argv = ["tfvs"] + sys.argv[1:]
main()
"""


@pytest.mark.parametrize("args, imported", [
    (["--help"], False), (["servo", "--help"], False), (["list"], False),
    # a run writes its log with the SDK's MCAP writer, imported by the first LogWriter
    (["servo", "DATASET", "--no-progress"], True)])
def test_only_a_log_imports_foxglove_sdk(dataset, tmp_path, args, imported):
    args = [str(dataset) if a == "DATASET" else a for a in args]  # a run writes runs/ here
    proc = subprocess.run([sys.executable, "-c", _PROBE, *args], capture_output=True,
                          timeout=300, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr.decode()
    assert f"FOXGLOVE_IMPORTED={imported}" in proc.stderr.decode()
