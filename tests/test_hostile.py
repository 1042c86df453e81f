"""Hostile inputs: every bad config, name, YAML, file, option or damaged file is refused
at validation with exit code 2 and one line ``path: key: message``, no traceback, and
nothing written or deleted.

The cases are generated from the shipped configs (``tests/hostile_cases.py``; categories:
single-key scenario mutations, study mutations, names that become paths, YAML-level
problems, files and options, damaged data). They run in-process through
``typer.testing.CliRunner`` in a tmp working directory holding copies of ``configs/`` and of
one small recorded dataset, its reference and a 3-frame run log (built once per module), so
the repository is never the target. Each case has a time limit (SIGALRM), and the study
runner is guarded so that a study the tool wrongly accepts cannot start anything large,
parallel, remote or outside the sandbox.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import stat
from pathlib import Path

import pytest
import yaml
from hostile_cases import (
    DS,
    FIXTURE_SCENARIO,
    REF,
    REPO,
    RUN,
    SCENARIOS,
    STUDIES,
    Sandbox,
    all_cases,
    rewrite_mcap,
    shrink,
)
from typer.testing import CliRunner

CASES = all_cases()

#: Names of pydantic's internal union branches, which must not leak into a dotted key.
PYDANTIC_INTERNALS = re.compile(r"constrained-|function-(after|before|wrap|plain)|"
                                r"lax-or-strict|json-or-python|tagged-union|union\[")

#: The repository paths a case must never touch.
REPO_WATCH = ("reports", "datasets", "runs", "README.md", "configs")


class CaseTimeout(BaseException):
    """Raised by SIGALRM in the main thread when a case runs past its limit (a BaseException
    so that no ``except Exception`` of the tool swallows it)."""


class StudyGuard(Exception):
    """The tool accepted a study that the guard will not let run."""


def _app():
    from tfvs_cli.cli.app import app

    return app


def invoke(argv, timeout: float):
    """Run ``tfvs argv`` in-process; raise CaseTimeout after ``timeout`` seconds."""

    def on_alarm(signum, frame):
        raise CaseTimeout(f"still running after {timeout:g} s")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, timeout)
    try:
        return CliRunner().invoke(_app(), argv)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


# ------------------------------------------------------------------------------------------
# Snapshots
# ------------------------------------------------------------------------------------------


def snapshot_tree(root: Path) -> dict:
    """Every entry under ``root``: (kind, size, mtime_ns) of files and links, ('dir',) of
    folders (a folder's own mtime changes with its entries, which are listed anyway)."""
    out = {}
    if not os.path.lexists(root):
        return out
    st = os.lstat(root)
    if not stat.S_ISDIR(st.st_mode):
        return {".": ("file", st.st_size, st.st_mtime_ns)}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            p = os.path.join(dirpath, name)
            rel = os.path.relpath(p, root)
            st = os.lstat(p)
            if stat.S_ISDIR(st.st_mode):
                out[rel] = ("dir",)
            elif stat.S_ISLNK(st.st_mode):
                out[rel] = ("link", os.readlink(p))
            elif stat.S_ISFIFO(st.st_mode):
                out[rel] = ("fifo",)
            else:
                out[rel] = ("file", st.st_size, st.st_mtime_ns)
    return out


def snapshot_all(sb: Sandbox) -> dict:
    snap = {f"<sandbox>/{k}": v for k, v in snapshot_tree(sb.root).items()}
    for name in REPO_WATCH:
        for k, v in snapshot_tree(REPO / name).items():
            snap[f"<repo>/{name}/{k}"] = v
    return snap


def diff(before: dict, after: dict) -> list[str]:
    out = []
    for k in sorted(set(before) | set(after)):
        b, a = before.get(k), after.get(k)
        if b == a:
            continue
        if b is None:
            what = "created"
            if k.endswith(".part"):
                what = "left a .part file"
            elif a == ("dir",) and not any(x.startswith(k + os.sep) for x in after):
                what = "created an empty folder"
            out.append(f"{what}: {k}")
        elif a is None:
            out.append(f"deleted: {k}")
        else:
            out.append(f"modified: {k} {b} -> {a}")
    return out


# ------------------------------------------------------------------------------------------
# Fixtures
# ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def fixture_dir(tmp_path_factory):
    """One small dataset (general_motion as ``gm``, 3 frames), its reference and a run log,
    recorded through the CLI once per module."""
    d = tmp_path_factory.mktemp("hostile-fixture")
    shutil.copytree(REPO / "configs", d / "configs")
    cfg = yaml.safe_load((REPO / "configs/scenarios/general_motion.yaml").read_text())
    cfg["name"] = "gm"
    cfg["stop"] = {**cfg.get("stop", {}), "max_iterations": 3}
    (d / FIXTURE_SCENARIO).write_text(yaml.safe_dump(cfg, sort_keys=False))
    old = os.getcwd()
    os.chdir(d)
    try:
        runner = CliRunner()
        r = runner.invoke(_app(), ["record", FIXTURE_SCENARIO, "--out", DS])
        assert r.exit_code == 0, r.output
        r = runner.invoke(_app(), ["generate-reference", DS, "--out", REF])
        assert r.exit_code == 0, r.output
        r = runner.invoke(_app(), ["servo", DS, "--reference", REF, "--out", RUN,
                                   "--no-progress"])
        assert r.exit_code in (0, 1) and (d / RUN).is_file(), r.output
    finally:
        os.chdir(old)
    return d


@pytest.fixture
def sandbox(tmp_path, fixture_dir, monkeypatch):
    """A fresh tmp tree per case: ``root`` (snapshotted) holding ``work`` (the cwd) with
    copies of the configs and the fixture files; the study runner guarded."""
    root = tmp_path / "root"
    work = root / "work"
    work.mkdir(parents=True)
    shutil.copytree(REPO / "configs", work / "configs")
    for rel in (DS, REF, RUN, FIXTURE_SCENARIO):
        (work / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(fixture_dir / rel, work / rel)
    monkeypatch.chdir(work)
    sb = Sandbox(root, work)
    _guard_study_runner(monkeypatch, root)
    yield sb
    for dirpath, dirnames, _ in os.walk(root):  # undo chmod 0o500 so tmp can be removed
        for name in dirnames:
            p = os.path.join(dirpath, name)
            if not os.path.islink(p):
                os.chmod(p, 0o700)


def _guard_study_runner(monkeypatch, root: Path) -> None:
    """Put a guard in front of ``run_and_report``: a study that passed validation runs only
    if it is tiny, serial or with few workers, local, and writes inside the sandbox."""
    import tfvs_cli.reports.study as rs

    real = rs.run_and_report

    def guarded(study, **kw):
        out = Path(study.output).resolve()
        if not out.is_relative_to(root.resolve()):
            raise StudyGuard(f"study accepted; its output {study.output} is outside the "
                             "working tree")
        workers = kw.get("workers") or study.executor.workers or 1
        if workers > 4:
            raise StudyGuard(f"study accepted with {workers} workers")
        if kw.get("scheduler") or study.executor.scheduler or \
                (kw.get("executor") or study.executor.type) == "dask":
            raise StudyGuard("study accepted with a Dask scheduler")
        if study.n_runs > 8:
            raise StudyGuard(f"study accepted with {study.n_runs} runs")
        return real(study, **{**kw, "progress": False})

    monkeypatch.setattr(rs, "run_and_report", guarded)
    import tfvs_cli.cli.evaluate as ev

    if hasattr(ev, "run_and_report"):
        monkeypatch.setattr(ev, "run_and_report", guarded)


# ------------------------------------------------------------------------------------------
# The controls: the bases of the cases are valid, the tools of the cases are harmless
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", SCENARIOS)
def test_control_shipped_scenario_valid(name):
    from tfvs_cli.config.scenario import load_config

    load_config(REPO / "configs/scenarios" / f"{name}.yaml")


@pytest.mark.parametrize("name", STUDIES)
def test_control_shrunk_study_valid_and_tiny(name, sandbox):
    """The tiny base of every study case validates: a mutation is refused for itself."""
    from tfvs_cli.config.study import load_study

    rel = f"configs/studies/{name}.yaml"
    sb = sandbox
    sb.write(rel, yaml.safe_dump(shrink(sb.load(rel)), sort_keys=False))
    st = load_study(rel)
    assert st.n_runs <= 4  # crossed perturbations keep one level each: up to 2 x 2


def test_control_rewritten_files_still_work(sandbox):
    """The MCAP rewriter of the damaged-data cases changes nothing by itself."""
    sb = sandbox
    sb.p("bad").mkdir()
    rewrite_mcap(sb.p(DS), sb.p("bad/ds.mcap"))
    rewrite_mcap(sb.p(RUN), sb.p("bad/run.mcap"))
    r = invoke(["generate-reference", "bad/ds.mcap", "--out", "bad/ds.reference.yaml"], 30)
    assert r.exit_code == 0, r.output
    r = invoke(["evaluate", "--replay", "bad/run.mcap"], 30)
    assert r.exit_code == 0, r.output


def test_control_enough_cases():
    from hostile_cases import CATEGORIES

    assert len(CASES) >= 300
    for cat in CATEGORIES:
        assert any(c.category == cat for c in CASES), cat


# ------------------------------------------------------------------------------------------
# The cases
# ------------------------------------------------------------------------------------------


def _one_line(output: str, path: str | None, keys: tuple[str, ...] | None) -> str | None:
    """Why the output does not name ``path`` and one of ``keys`` on one line (None: it does)."""
    lines = output.splitlines()
    if path is not None and not any(path in ln for ln in lines):
        return f"the file {path!r} is not named"
    if keys is None:
        return None
    cand = [ln for ln in lines if path is None or path in ln]
    if not any(k in ln for ln in cand for k in keys):
        return (f"the key {' or '.join(repr(k) for k in keys)} is not named"
                + (f" on the line naming {path!r}" if path else ""))
    return None


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_hostile(case, sandbox):
    sb = sandbox
    call = case.build(sb)
    if call.skip:
        pytest.skip(call.skip)
    before = snapshot_all(sb)
    try:
        result = invoke(call.argv, call.timeout)
    except CaseTimeout as exc:
        pytest.fail(f"[{case.id}] no refusal: {exc} (argv {call.argv!r})")
    after = snapshot_all(sb)
    output = result.output
    print(f"argv: {call.argv!r}\nexit code: {result.exit_code}\noutput:\n{output}")
    exc = result.exception
    problems = []
    if result.exit_code != 2:
        problems.append(f"exit code {result.exit_code}, expected 2")
    if "Traceback" in output:
        problems.append("a traceback in the output")
    if exc is not None and not isinstance(exc, SystemExit):
        problems.append(f"raised {type(exc).__name__}: {str(exc)[:200]}")
    changes = diff(before, after)
    if changes:
        problems.append("touched files: " + "; ".join(changes[:8])
                        + (f" (+{len(changes) - 8} more)" if len(changes) > 8 else ""))
    if result.exit_code == 2:
        why = _one_line(output, call.path, call.key)
        if why:
            problems.append(why)
        m = PYDANTIC_INTERNALS.search(output)
        if m:
            problems.append(f"pydantic internals in the key ({m.group(0)!r})")
    if problems:
        pytest.fail(f"[{case.id}] " + "; ".join(problems)
                    + f"\n  argv: {call.argv!r}\n  output: {output[:300]!r}", pytrace=False)
