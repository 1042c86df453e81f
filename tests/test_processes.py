"""Processes and the shell: no orphans after ``kill -9``, no traceback on Ctrl-C or SIGTERM,
the exit codes, and the checks of a Dask scheduler address.

The subprocess tests run ``python -m tfvs_cli`` with this checkout first on ``PYTHONPATH``
and the working directory in ``tmp_path`` (the study output goes to ``tmp_path/reports``).
Servers are bound to the loopback address only.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from tfvs_cli.cli import common
from tfvs_cli.errors import ConfigError
from tfvs_cli.studies import executors
from tfvs_cli.studies.executors import check_scheduler, parse_scheduler, security_from

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "configs" / "scenarios" / "general_motion.yaml"
COMMANDS = ("record", "generate-reference", "servo", "evaluate", "demo")


# --- helpers: processes -----------------------------------------------------------------


def _env(**extra) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    env.update(extra)
    return env


def _default_sigint():
    # The child must get Python's Ctrl-C handling even if this test runs in the background
    # of a shell that ignores SIGINT there.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _tfvs(args, cwd, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "tfvs_cli", *args], cwd=cwd, env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_default_sigint, **kw)


def _stat(pid: int):
    """``(state, ppid, starttime)`` of a process, or None once it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            rest = f.read().rsplit(")", 1)[1].split()
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return None
    return rest[0], int(rest[1]), int(rest[19])


def _cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def _descendants(root: int) -> dict[int, int]:
    """``{pid: starttime}`` of every living descendant of ``root`` (scan of /proc)."""
    parent = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            st = _stat(int(d))
            if st is not None and st[0] != "Z":
                parent[int(d)] = st
    out, frontier = {}, [root]
    while frontier:
        p = frontier.pop()
        for pid, (_, ppid, start) in parent.items():
            if ppid == p and pid not in out:
                out[pid] = start
                frontier.append(pid)
    return out


def _alive(pids: dict[int, int]) -> list[int]:
    """The recorded processes still running (same pid and start time, not a zombie)."""
    left = []
    for pid, start in pids.items():
        st = _stat(pid)
        if st is not None and st[0] != "Z" and st[2] == start:
            left.append(pid)
    return left


def _wait_for(cond, timeout_s: float, step_s: float = 0.05):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        v = cond()
        if v:
            return v
        time.sleep(step_s)
    return cond()


def _workers(pid: int) -> list[int]:
    return [p for p in _descendants(pid) if "spawn_main" in _cmdline(p)]


def _study(tmp_path: Path, *, executor: str = "processes", seeds: int = 8) -> Path:
    """2 methods x ``seeds`` seeds of general_motion with 1 px noise, 3000 frames, no early
    stop: long enough to be interrupted mid-run."""
    path = tmp_path / "slow.yaml"
    path.write_text(f"""\
name: slow
scenarios:
  - {SCENARIO}
plant: free
overrides:
  camera.mode: points
  stop.max_iterations: 3000
  stop.error_tol: 0.0
methods: [proposed, ibvs]
perturbation: {{type: pixel_noise, sigma_px: [1.0]}}
seeds: {seeds}
figures: {{enabled: false}}
executor: {{type: {executor}, workers: 2}}
""")
    return path


def _output_args(tmp_path: Path) -> list[str]:
    """``--output DIR`` in tmp_path when ``tfvs evaluate`` has the option."""
    res = subprocess.run([sys.executable, "-m", "tfvs_cli", "evaluate", "--help"], cwd=tmp_path,
                         env=_env(COLUMNS="200", TYPER_USE_RICH="0"), capture_output=True,
                         text=True, timeout=60)
    return ["--output", str(tmp_path / "reports" / "slow")] if "--output" in res.stdout else []


def _kill_left(pids) -> None:
    for pid in pids:  # only processes this test started and recorded
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


# --- 1. no orphans ------------------------------------------------------------------------


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_kill_9_of_evaluate_leaves_no_process_behind(tmp_path):
    study = _study(tmp_path)
    proc = _tfvs(["evaluate", str(study), "--no-progress", *_output_args(tmp_path)], tmp_path)
    family = {}
    try:
        workers = _wait_for(lambda: len(_workers(proc.pid)) >= 2 and _workers(proc.pid), 90)
        assert workers and len(workers) >= 2, f"no pool workers: {proc.poll()}"
        time.sleep(1.0)  # mid-run: the workers are busy in a closed loop
        family = _descendants(proc.pid)
        assert proc.poll() is None, "the study ended before the kill; make it longer"
        assert any("resource_tracker" in _cmdline(p) for p in family), family
        os.kill(proc.pid, signal.SIGKILL)
        t0 = time.monotonic()
        proc.wait(10)
        left = _wait_for(lambda: not _alive(family), 5.0, 0.02)
        gone_s = time.monotonic() - t0
        print(f"\nparent {proc.pid}, family {sorted(family)} "
              f"({len(workers)} workers + tracker): all gone {gone_s:.2f} s after kill -9")
        assert left, f"still alive 5 s after kill -9 of {proc.pid}: {_alive(family)}"
        assert gone_s < 5.0
    finally:
        _kill_left(_alive(family))
        if proc.poll() is None:
            proc.kill()
        proc.communicate()


def test_exit_with_parent_polls_without_pdeathsig(tmp_path):
    # A middle process starts a child that watches it by polling only; kill -9 the middle.
    child_code = ("import sys, time\n"
                  "from tfvs_cli.studies.executors import exit_with_parent\n"
                  "exit_with_parent(int(sys.argv[1]), 0.1, pdeathsig=False)\n"
                  "print('watching', flush=True)\n"
                  "time.sleep(60)\n")
    mid_code = ("import os, subprocess, sys, time\n"
                "c = subprocess.Popen([sys.executable, '-c', sys.argv[1], str(os.getpid())])\n"
                "print(c.pid, flush=True)\n"
                "time.sleep(60)\n")
    mid = subprocess.Popen([sys.executable, "-c", mid_code, child_code], env=_env(),
                           stdout=subprocess.PIPE, text=True)
    child = int(mid.stdout.readline())
    rec = {}
    try:
        assert _wait_for(lambda: _stat(child) is not None, 10)
        rec = {child: _stat(child)[2]}
        time.sleep(1.0)  # the watcher is running
        assert _alive(rec)
        os.kill(mid.pid, signal.SIGKILL)
        t0 = time.monotonic()
        mid.wait(10)
        assert _wait_for(lambda: not _alive(rec), 3.0, 0.02)
        print(f"\npoll-only watcher {child} gone {time.monotonic() - t0:.2f} s after its "
              "parent")
    finally:
        _kill_left(_alive(rec))
        mid.stdout.close()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_ctrl_c_of_evaluate_with_workers_exits_130_and_cleans_up(tmp_path):
    study = _study(tmp_path)
    proc = _tfvs(["evaluate", str(study), "--no-progress", *_output_args(tmp_path)], tmp_path)
    family = {}
    try:
        assert _wait_for(lambda: len(_workers(proc.pid)) >= 2, 90)
        time.sleep(1.0)
        family = _descendants(proc.pid)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=20)
        exit_s = time.monotonic() - t0
        assert _wait_for(lambda: not _alive(family), 5.0, 0.02), _alive(family)
        print(f"\nSIGINT: exit {proc.returncode} after {exit_s:.2f} s, family {sorted(family)} "
              "gone")
        assert proc.returncode == common.EXIT_INTERRUPTED
        assert "Traceback" not in err
        lines = [ln for ln in err.splitlines() if ln.startswith("tfvs: interrupted")]
        assert len(lines) == 1, err
    finally:
        _kill_left(_alive(family))
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


# --- 2. Ctrl-C and SIGTERM at start-up ------------------------------------------------------


def test_importing_the_app_is_cheap():
    # So that main() handles a Ctrl-C that lands while Typer and the commands are imported.
    code = ("import sys, tfvs_cli.cli.app\n"
            "print(sorted(m for m in ('typer', 'numpy', 'tfvs_cli.cli.servo') "
            "if m in sys.modules))")
    res = subprocess.run([sys.executable, "-c", code], env=_env(), capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "[]"


def _main_started(pid: int) -> bool:
    """``tfvs_cli.cli.app.main`` is running: it catches SIGTERM (SigCgt in /proc)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            caught = next(int(ln.split()[1], 16) for ln in f if ln.startswith("SigCgt:"))
    except (OSError, StopIteration):
        return False
    return bool(caught >> (signal.SIGTERM - 1) & 1)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("sig, delay_s", [("SIGINT", 0.0), ("SIGINT", 0.05), ("SIGINT", 0.15),
                                          ("SIGINT", 0.3), ("SIGINT", 0.6), ("SIGTERM", 0.0),
                                          ("SIGTERM", 0.15), ("SIGTERM", 0.6)])
def test_signal_during_start_up_prints_one_line(tmp_path, sig, delay_s):
    # delay_s after main() started: the imports (Typer, numpy, the commands), the parsing,
    # reading the study
    study = _study(tmp_path, executor="serial", seeds=1)
    t0 = time.monotonic()
    proc = _tfvs(["evaluate", str(study), "--no-progress"], tmp_path)
    try:
        assert _wait_for(lambda: _main_started(proc.pid), 30, 0.001)
        t_main = time.monotonic() - t0
        time.sleep(delay_s)
        proc.send_signal(getattr(signal, sig))
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    print(f"\n{sig} {delay_s} s after main() started (at {t_main:.3f} s): exit "
          f"{proc.returncode} at {time.monotonic() - t0:.2f} s, stderr {err!r}")
    assert proc.returncode == common.EXIT_INTERRUPTED
    assert "Traceback" not in err and "Error" not in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(common.INTERRUPTED_MESSAGE), err


def test_signal_during_a_serial_run_prints_one_line(tmp_path):
    study = _study(tmp_path, executor="serial")
    proc = _tfvs(["evaluate", str(study), "--no-progress", *_output_args(tmp_path)], tmp_path)
    try:
        assert _wait_for(lambda: (tmp_path / "reports" / "slow").is_dir(), 90)
        time.sleep(0.5)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == common.EXIT_INTERRUPTED
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("tfvs: interrupted; "), err


def _tiny_app(raise_in_command: type[BaseException]):
    import typer

    app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)

    @app.command()
    def boom(n: int = 0):
        raise raise_in_command

    @app.command()
    def other():
        pass

    return app


def test_main_maps_an_interrupt_inside_a_command_to_130(monkeypatch, capsys):
    from tfvs_cli.cli import app as app_module

    monkeypatch.setattr(app_module, "build_app", lambda: _tiny_app(KeyboardInterrupt))
    monkeypatch.setattr(app_module, "_app", None)
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        for _ in range(2):  # the "reported once" state is per call of main
            with pytest.raises(SystemExit) as exc:
                app_module.main(["boom"])
            assert exc.value.code == 130
            assert capsys.readouterr().err == "tfvs: interrupted\n"
        # an interrupt during the build (imports) of the app
        monkeypatch.setattr(app_module, "_app", None)

        def interrupted_build():
            raise KeyboardInterrupt

        monkeypatch.setattr(app_module, "build_app", interrupted_build)
        with pytest.raises(SystemExit) as exc:
            app_module.main(["boom"])
        assert exc.value.code == 130
        assert capsys.readouterr().err == "tfvs: interrupted\n"
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def test_a_reported_interrupt_is_not_reported_twice(monkeypatch, capsys):
    import typer

    from tfvs_cli.cli import app as app_module

    def build():
        app = typer.Typer(add_completion=False)

        @app.command()
        def run():
            common.interrupted("finished runs are kept")

        @app.command()
        def other():
            pass

        return app

    monkeypatch.setattr(app_module, "build_app", build)
    monkeypatch.setattr(app_module, "_app", None)
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with pytest.raises(SystemExit) as exc:
            app_module.main(["run"])
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    assert exc.value.code == 130
    assert capsys.readouterr().err == "tfvs: interrupted; finished runs are kept\n"


# --- 3. exit codes ------------------------------------------------------------------------


def test_exit_code_constants():
    assert (common.EXIT_OK, common.EXIT_FAILED, common.EXIT_USAGE,
            common.EXIT_INTERRUPTED) == (0, 1, 2, 130)
    assert list(common.EXIT_CODES) == [0, 1, 2, 130]


_HELPS = """\
import contextlib, io, json, sys
from tfvs_cli.cli.app import main
out = {}
for cmd in json.loads(sys.argv[1]):
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        try:
            main([*cmd, "--help"])
        except SystemExit as exc:
            code = exc.code
    out[" ".join(cmd)] = [code, buf.getvalue()]
print(json.dumps(out))
"""


@pytest.mark.parametrize("rich", ["1", "0"])
def test_every_help_lists_the_exit_codes(rich):
    import json

    cmds = [[], *([c] for c in COMMANDS)]
    res = subprocess.run([sys.executable, "-c", _HELPS, json.dumps(cmds)],
                         env=_env(COLUMNS="100", TYPER_USE_RICH=rich), capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    helps = json.loads(res.stdout)
    assert len(helps) == len(COMMANDS) + 1
    for cmd, (code, text) in helps.items():
        assert code == 0, (cmd, text)
        lines = [ln.strip(" │\n") for ln in text.splitlines()]
        assert "Exit codes:" in lines, (cmd, text)
        i = lines.index("Exit codes:")
        codes = [ln.split()[0] for ln in lines[i + 1:] if ln.strip()][:4]
        assert codes == ["0", "1", "2", "130"], (cmd, rich, text)
        for code_, meaning in common.EXIT_CODES.items():
            assert f"{code_:>3}  {meaning}".strip() in lines, (cmd, rich, code_)


def test_usage_error_exits_2(tmp_path):
    proc = _tfvs(["evaluate", str(tmp_path / "absent.yaml")], tmp_path)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == common.EXIT_USAGE and "Traceback" not in err


def test_interrupted_servo_exits_130(tmp_path):
    scn = tmp_path / "long.yaml"
    text = SCENARIO.read_text().replace("max_iterations: 3000", "max_iterations: 1000000")
    scn.write_text(text.replace("error_tol: 1.0e-8", "error_tol: 0.0"))
    rec = _tfvs(["record", str(scn), "--out", str(tmp_path / "ds.mcap")], tmp_path)
    out, err = rec.communicate(timeout=120)
    assert rec.returncode == 0, err
    proc = _tfvs(["servo", str(tmp_path / "ds.mcap"), "--no-progress",
                  "--out", str(tmp_path / "run.mcap")], tmp_path)
    try:
        assert _wait_for(lambda: (tmp_path / "run.mcap").exists(), 60)
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert "Traceback" not in err
    assert "interrupted" in out + err
    assert proc.returncode == common.EXIT_INTERRUPTED


# --- 4. the Dask scheduler address --------------------------------------------------------


def _closed_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


class _Garbage:
    """A loopback TCP server that is not Dask: it answers ``payload`` to every connection,
    then holds the connection open (``hold``) or closes it."""

    def __init__(self, payload: bytes, hold: bool = False):
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(8)
        self.address = f"tcp://127.0.0.1:{self.sock.getsockname()[1]}"
        self.payload, self.hold, self.conns = payload, hold, []
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self):
        while True:
            try:
                c, _ = self.sock.accept()
            except OSError:
                return
            try:
                c.sendall(self.payload)
            except OSError:
                pass
            if self.hold:
                self.conns.append(c)
            else:
                time.sleep(0.1)
                c.close()

    def close(self):
        self.sock.close()
        for c in self.conns:
            c.close()


@pytest.mark.parametrize("address, why", [
    ("tcp://", "no host"),
    ("foo://bar", "scheme"),
    ("bar", "no scheme"),
    ("tcp://127.0.0.1:0", "port"),
    ("tcp://127.0.0.1:65536", "port"),
    ("tcp://127.0.0.1", "no port"),
    ("tcp://127.0.0.1:8786/x", "path"),
    ("tcp://u@127.0.0.1:8786", "user info"),
    ("tcp://::1:8786", "brackets"),
    ("TCP://127.0.0.1:8786", "scheme"),
    (" tcp://127.0.0.1:8786", "white space"),
])
def test_bad_scheduler_addresses(address, why):
    t0 = time.monotonic()
    with pytest.raises(ConfigError) as exc:
        check_scheduler(address)
    assert time.monotonic() - t0 < 1.0
    msg = str(exc.value)
    assert msg.startswith("--scheduler: ") and repr(address) in msg and why in msg


def test_good_scheduler_addresses_parse():
    assert parse_scheduler("tcp://127.0.0.1:8786") == ("tcp", "127.0.0.1", 8786)
    assert parse_scheduler("tls://[::1]:1") == ("tls", "::1", 1)
    assert parse_scheduler("tcp://sched.example:65535") == ("tcp", "sched.example", 65535)


def test_scheduler_without_the_dask_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # import fails
    with pytest.raises(ConfigError, match=r"pip install 'tfvs\[dask\]'") as exc:
        check_scheduler(f"tcp://127.0.0.1:{_closed_port()}")
    assert "127.0.0.1" in str(exc.value)


def test_closed_port(monkeypatch):
    pytest.importorskip("distributed")
    address = f"tcp://127.0.0.1:{_closed_port()}"
    t0 = time.monotonic()
    with pytest.raises(ConfigError, match="cannot connect") as exc:
        check_scheduler(address)
    assert time.monotonic() - t0 < 10.0 and address in str(exc.value)


@pytest.mark.parametrize("payload, hold, expect", [
    (b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n", False, "MemoryError"),  # 3 EiB
    (b"\xff" * 64, False, "not a Dask scheduler"),
    (b"SSH-2.0-OpenSSH_9.6\r\n", True, "not a Dask scheduler"),
    (b"\x00\x00\x00\x40\x00\x00\x00\x00", True, "no Dask answer within 2 s"),  # 1 GiB, silent
    (b"", True, "no Dask answer within 2 s"),  # accepts and says nothing
])
def test_a_server_that_is_not_dask(payload, hold, expect, capfd):
    pytest.importorskip("distributed")
    srv = _Garbage(payload, hold)
    try:
        t0 = time.monotonic()
        with pytest.raises(ConfigError) as exc:
            check_scheduler(srv.address, timeout_s=2.0)
        took = time.monotonic() - t0
    finally:
        srv.close()
    msg = str(exc.value)
    assert "Traceback" not in capfd.readouterr().err
    with capfd.disabled():
        print(f"\n{payload[:12]!r}: {took:.2f} s: {msg}")
    assert took < 10.0 and srv.address in msg and expect in msg


def test_a_dask_scheduler_passes_and_a_worker_does_not():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(processes=False, n_workers=1, threads_per_worker=1,
                                  scheduler_port=0, host="127.0.0.1", protocol="tcp://",
                                  dashboard_address=None) as cluster:
        before = {t for t in threading.enumerate() if not t.daemon}
        t0 = time.monotonic()
        check_scheduler(cluster.scheduler_address)
        took = time.monotonic() - t0
        assert {t for t in threading.enumerate() if not t.daemon} <= before
        worker = next(iter(cluster.scheduler.workers))
        with pytest.raises(ConfigError, match="its identity is 'Worker'"):
            check_scheduler(worker)
        with pytest.raises(ConfigError, match="tls:// needs --tls-ca-file"):
            check_scheduler(cluster.scheduler_address.replace("tcp://", "tls://"))
    print(f"\n{cluster.scheduler_address}: passed in {took:.2f} s")
    assert took < 10.0


def _certs(folder: Path, name: str) -> dict:
    """A CA and a certificate it signed (EC P-256), with openssl."""
    ca_key, ca, key, csr, cert = (folder / f"{name}-{x}" for x in
                                  ("ca.key", "ca.pem", "node.key", "node.csr", "node.pem"))
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    for args in (["req", "-x509", *ec, "-keyout", ca_key, "-out", ca, "-days", "2",
                  "-subj", f"/CN={name}-ca"],
                 ["req", *ec, "-keyout", key, "-out", csr, "-subj", "/CN=127.0.0.1"],
                 ["x509", "-req", "-in", csr, "-CA", ca, "-CAkey", ca_key, "-CAcreateserial",
                  "-out", cert, "-days", "2"]):
        subprocess.run(["openssl", *map(str, args)], check=True, capture_output=True,
                       timeout=60)
    return {"ca": str(ca), "cert": str(cert), "key": str(key)}


def test_security_from_checks_the_files(tmp_path):
    pem = tmp_path / "a.pem"
    pem.write_text("not a certificate\n")
    assert security_from() is None
    cases = [((tmp_path / "absent.pem", pem, pem), "--tls-ca-file: "),
             ((pem, tmp_path / "absent.pem", None), "--tls-cert: "),
             ((pem, pem, tmp_path), "--tls-key: "),  # a directory
             ((pem, None, pem), "--tls-key: needs --tls-cert"),
             ((None, pem, None), "--tls-ca-file: needed"),
             ((pem, None, None), "--tls-cert: needed")]
    for args, expect in cases:
        with pytest.raises(ConfigError) as exc:
            security_from(*args)
        assert str(exc.value).startswith(expect), (args, exc.value)


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl to make certs")
def test_tls_scheduler(tmp_path):
    distributed = pytest.importorskip("distributed")
    from distributed.security import Security

    good, other = _certs(tmp_path, "good"), _certs(tmp_path, "other")
    with pytest.raises(ConfigError, match="cannot load"):
        security_from(good["key"], good["cert"], good["key"])  # a key is no CA file
    srv = Security(tls_ca_file=good["ca"], tls_scheduler_cert=good["cert"],
                   tls_scheduler_key=good["key"], tls_worker_cert=good["cert"],
                   tls_worker_key=good["key"], tls_client_cert=good["cert"],
                   tls_client_key=good["key"], require_encryption=True)
    with distributed.LocalCluster(processes=False, n_workers=1, threads_per_worker=1,
                                  scheduler_port=0, host="127.0.0.1", protocol="tls://",
                                  security=srv, dashboard_address=None) as cluster:
        address = cluster.scheduler_address
        assert address.startswith("tls://127.0.0.1:")
        check_scheduler(address, security=security_from(good["ca"], good["cert"], good["key"]))
        # a client certificate that the scheduler's CA did not sign
        with pytest.raises(ConfigError) as exc:
            check_scheduler(address, timeout_s=2.0,
                            security=security_from(good["ca"], other["cert"], other["key"]))
        assert address in str(exc.value)
        # a scheduler certificate that our CA did not sign
        with pytest.raises(ConfigError, match="TLS handshake failed"):
            check_scheduler(address, timeout_s=2.0,
                            security=security_from(other["ca"], other["cert"], other["key"]))
        with pytest.raises(ConfigError, match="need a tls:// address"):
            check_scheduler(address.replace("tls://", "tcp://"),
                            security=security_from(good["ca"], good["cert"], good["key"]))


def test_dask_executor_takes_security():
    import inspect

    assert "security" in inspect.signature(executors.dask).parameters
