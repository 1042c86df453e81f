"""Run a study: every closed loop once, in a process pool, serially or on Dask; resumable.

Each finished run is appended, as one JSON line, to ``<output>/runs.jsonl`` keyed by its run
id (a hash of the resolved scenario configuration with its seed, the controller and any
injected pose error, :func:`tfvs_cli.studies.study.run_id`). A restarted study skips the ids
it finds there, so an interrupted study resumes where it stopped. Runs are pure functions of
their specification (every random draw comes from the seed), so the executor does not change
a single number; only ``wall_s`` differs between runs of the same specification.

Trajectories kept for figures (``figures.keep``) go to ``<output>/trajectories/<id>.npz``,
decimated to at most :data:`TRAJ_SAMPLES` frames and written by the parent process (Dask
workers may run on other machines). Metrics are computed from the full trajectory.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tfvs_cli.studies.study import Study, expand_runs

RUNS_JSONL = "runs.jsonl"
#: Largest number of frames of a kept trajectory (decimated beyond, for figures only).
TRAJ_SAMPLES = 600
TRAJ_DIR = "trajectories"
#: Statuses that mean "not finished": such records are never stored.
UNFINISHED = ("interrupted",)


class StudyRunError(RuntimeError):
    """A run raised an unexpected error (a bug, not a failed closed loop)."""


@dataclass
class StudyResult:
    """What :func:`run_study` did."""

    output: Path
    total: int
    skipped: int
    ran: int
    wall_s: float
    executor: str
    workers: int
    frames_run: int  # closed-loop frames of the runs done now
    busy_s: float  # sum of the per-run loop wall times of the runs done now
    files: list
    reused: int = 0  # seed-free runs copied from their first seed instead of run


def perturb_pose(pose, delta):
    """^dR_i and the unit ^dt_i with an added error (6.2.3).

    Parameters
    ----------
    pose : tfvs_cli.tensor.RelativePose
    delta : sequence of 6 floats
        theta-u error (deg, per axis) composed on the left of ^dR_i, then the error of each
        axis of ^dt_i as a fraction of its norm (the result is renormalised; no translation
        error in the pure-rotation case, where ^dt_i = 0).
    """
    from dataclasses import replace

    from tfvs_cli.geometry import so3_exp

    d = np.asarray(delta, dtype=float)
    R = so3_exp(np.deg2rad(d[:3])) @ pose.d_R_i
    t = np.asarray(pose.d_t_i, float)
    n = float(np.linalg.norm(t))
    if n > 0:
        t = t + d[3:] * n
        t = t / np.linalg.norm(t) * n
    return replace(pose, d_R_i=R, d_t_i=t)


def execute_run(spec: dict) -> dict:
    """One closed loop of a study: teach, Algorithm 1, servo, metrics.

    Parameters
    ----------
    spec : dict
        One entry of :func:`tfvs_cli.studies.study.expand_runs`.

    Returns
    -------
    dict
        ``record`` (the flat row: identification, ``config_hash`` and metrics) and
        ``trajectory`` (arrays for figures, or None).

    Raises
    ------
    StudyRunError
        On an unexpected exception. A view that cannot be taught (a point out of the image)
        or a failing Algorithm 1 are results: status ``out_of_view`` (the target is not in
        view at F_d or F_i: the start, not the method, fails), ``teach_failed`` (e.g. dots
        too close to tell apart) or ``reference_failed``.
    """
    from tfvs_cli.studies.config import config_hash
    from tfvs_cli.studies.measure import FeatureLoss, OutOfView
    from tfvs_cli.studies.metrics import METRIC_COLUMNS, run_metrics
    from tfvs_cli.studies.record import teach
    from tfvs_cli.studies.reference_file import compute_reference, normalized_views
    from tfvs_cli.studies.scenario import build_scenario, view_of
    from tfvs_cli.studies.servo import run_servo
    from tfvs_cli.tensor import relative_pose_from_views

    cfg = spec["cfg"]
    head = {"run_id": spec["run_id"], "study": spec["study"], "scenario": spec["scenario"],
            "method": spec["method"], "controller": spec["controller"], "seed": spec["seed"],
            **spec["levels"], "config_hash": config_hash(cfg)}
    where = f"run {spec['run_id']} ({spec['scenario']}, {spec['method']}, seed {spec['seed']})"
    status, message = None, ""
    t0 = time.perf_counter()
    try:
        ds, _ = teach(cfg, source=f"study {spec['study']}")
    except OutOfView as exc:  # the start, not the method: reported apart from failures
        status, message = "out_of_view", f"teach: target out of view: {exc}"
    except FeatureLoss as exc:
        status, message = "teach_failed", f"teach: {exc}"
    if status is None:
        try:
            pose = None
            if spec["pose_delta"] is not None:
                m_i, m_d = normalized_views(ds)
                pose = relative_pose_from_views(
                    m_i, m_d,
                    pure_rotation_threshold=cfg["reference"]["pure_rotation_threshold_rad"])
                pose = perturb_pose(pose, spec["pose_delta"])
            ref = compute_reference(ds, pose=pose)
        except (ValueError, np.linalg.LinAlgError) as exc:
            status, message = "reference_failed", f"Algorithm 1: {exc}"
    if status is not None:
        row = {k: float("nan") for k in METRIC_COLUMNS}
        row.update(converged=False, status=status, message=message, iterations=0, time_s=0.0,
                   unneeded_axes="", wall_s=time.perf_counter() - t0)
        return {"record": {**head, **row}, "trajectory": None}
    try:
        res = run_servo(ds, ref, method=spec["controller"], keep_trajectory=True)
        row = run_metrics(res.summary, res.trajectory, ds.scenario, cfg["stop"])
    except Exception as exc:  # a bug: report which run, keep the traceback as the cause
        raise StudyRunError(f"{where}: {type(exc).__name__}: {exc}") from exc
    traj = None
    if spec["keep_trajectory"]:
        tr = res.trajectory
        scn = build_scenario(cfg)
        n = len(scn.points_w)
        poses = np.concatenate([tr["w_T_c"].reshape(-1, 4, 4), tr["w_T_c_final"][None]])
        # Figures need no more than ~TRAJ_SAMPLES samples: keep every k-th frame and the last
        k = max(1, -(-len(poses) // TRAJ_SAMPLES))
        idx = np.unique(np.r_[np.arange(0, len(poses), k), len(poses) - 1])
        fidx = idx[idx < len(tr["twist"])]
        traj = {
            "w_T_c": poses[idx], "frame": idx,
            "twist": tr["twist"].reshape(-1, 6)[fidx].astype(np.float32),
            "uv": tr["uv"].reshape(-1, n, 2)[fidx].astype(np.float32),
            "error": tr["error"].reshape(-1)[fidx], "t": tr["t"].reshape(-1)[fidx],
            "uv_d": tr["uv_d"],
            "uv_i": view_of(scn, scn.w_T_i)[0], "w_T_d": scn.w_T_d, "w_T_i": scn.w_T_i,
            "points_w": scn.points_w,
            "dt": np.array(scn.dt), "image_size": np.array([scn.camera.width,
                                                            scn.camera.height]),
        }
    return {"record": {**head, **row}, "trajectory": traj}


# --- the store ---------------------------------------------------------------------------


def read_records(path: Path) -> dict[str, dict]:
    """Finished runs of ``runs.jsonl`` by run id; a torn last line (a killed study) is
    ignored."""
    out: dict[str, dict] = {}
    if not path.exists():
        return out
    with path.open() as f:
        for line in f:
            line = line.strip()
            if not line:
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(rec, dict) and "run_id" in rec and rec.get("status") not in UNFINISHED:
                out[rec["run_id"]] = rec
    return out


class _Store:
    """Appends finished runs to runs.jsonl (only the parent process writes)."""

    def __init__(self, out: Path):
        self.out = out
        self.path = out / RUNS_JSONL
        self.traj = out / TRAJ_DIR
        # A killed study may leave a line without its newline: start on a fresh line.
        if self.path.exists() and self.path.stat().st_size:
            with self.path.open("rb") as f:
                f.seek(-1, os.SEEK_END)
                torn = f.read(1) != b"\n"
            if torn:
                with self.path.open("a") as f:
                    f.write("\n")
        self.f = self.path.open("a")

    def add(self, spec: dict, result: dict) -> dict:
        rec = dict(result["record"])
        rec["twin_key"] = spec.get("twin_key") or ""
        rec["reused_from"] = ""
        rec["trajectory_file"] = ""
        if result["trajectory"] is not None:
            self.traj.mkdir(exist_ok=True)
            target = self.traj / f"{rec['run_id']}.npz"
            tmp = self.traj / f"{rec['run_id']}.part.npz"
            np.savez_compressed(tmp, **result["trajectory"])
            os.replace(tmp, target)
            rec["trajectory_file"] = f"{TRAJ_DIR}/{target.name}"
        return self._append(rec, spec)

    def add_copy(self, spec: dict, source: dict) -> dict:
        """Store a seed-free run as a copy of the same run under another seed."""
        from tfvs_cli.studies.config import config_hash

        rec = dict(source)
        rec.update(run_id=spec["run_id"], seed=spec["seed"], config_hash=config_hash(spec["cfg"]),
                   reused_from=source["run_id"], wall_s=0.0,
                   trajectory_file=source["trajectory_file"] if spec["keep_trajectory"] else "")
        return self._append(rec, spec)

    def _append(self, rec: dict, spec: dict) -> dict:
        """One line of runs.jsonl: the record with its resolved configuration, flushed."""
        line = dict(rec, config=spec["cfg"], pose_delta=spec["pose_delta"])
        self.f.write(json.dumps(line, sort_keys=True) + "\n")
        self.f.flush()
        return rec

    def close(self):
        self.f.close()


# --- executors ---------------------------------------------------------------------------


def _ignore_sigint():
    # Ctrl-C is the parent's business: it cancels the pool. A worker interrupted mid-run
    # would otherwise return an "interrupted" run.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _serial(todo, on_result):
    for spec in todo:
        res = execute_run(spec)
        if res["record"]["status"] in UNFINISHED:
            raise KeyboardInterrupt
        on_result(spec, res)


def _processes(todo, on_result, workers: int):
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    # spawn: no state inherited from the parent (threads, open files), the same in any host
    ex = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                             initializer=_ignore_sigint)
    try:
        # A bounded window of submitted runs keeps an interrupt cheap and memory flat.
        pending, it = {}, iter(todo)
        for spec in it:
            pending[ex.submit(execute_run, spec)] = spec
            if len(pending) >= 4 * workers:
                break
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                spec = pending.pop(fut)
                on_result(spec, fut.result())
                nxt = next(it, None)
                if nxt is not None:
                    pending[ex.submit(execute_run, nxt)] = nxt
    except BaseException:
        for p in list(getattr(ex, "_processes", {}).values()):
            p.terminate()  # our own workers; waiting for their current run is pointless
        ex.shutdown(wait=False, cancel_futures=True)
        raise
    ex.shutdown(wait=True)


def _dask(todo, on_result, workers: int, scheduler: str | None):
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise StudyRunError("the dask executor needs the optional extra: "
                            "pip install 'tfvs[dask]'") from None
    cluster = None
    if scheduler is None:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address=None)
        client = Client(cluster)
    else:
        client = Client(scheduler)
    try:
        futures = client.map(execute_run, todo, pure=False)
        index = {f.key: spec for f, spec in zip(futures, todo, strict=True)}
        for fut in as_completed(futures):
            on_result(index[fut.key], fut.result())
            fut.release()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def run_study(
    study: Study,
    *,
    executor: str | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: bool = False,
    fresh: bool = False,
    reports: bool = True,
) -> StudyResult:
    """Run every closed loop of a study that is not already in its ``runs.jsonl``, then write
    the tables, figures and the reports index.

    Parameters
    ----------
    study : Study
        Validated (:func:`tfvs_cli.studies.study.load_study`).
    executor : {"processes", "serial", "dask"}, optional
        Default: the study's ``executor.type`` (``dask`` when ``scheduler`` is given).
    workers : int, optional
        Worker processes (default: the study's ``executor.workers``, else the core count).
    scheduler : str, optional
        Dask scheduler address ``tcp://HOST:PORT``; default a local Dask cluster.
    progress : bool
        Show a tqdm progress bar on stderr.
    fresh : bool
        Forget finished runs (delete runs.jsonl and the kept trajectories) first.
    reports : bool
        Write runs.csv, table.csv, table.md, figures and the index afterwards.

    Returns
    -------
    StudyResult

    Raises
    ------
    KeyboardInterrupt
        Interrupted; the finished runs are stored and a rerun resumes.
    StudyRunError
    """
    from tfvs_cli.studies import report

    specs = expand_runs(study)
    scheduler = scheduler or study.executor["scheduler"]
    executor = executor or ("dask" if scheduler else study.executor["type"])
    workers = int(workers or study.executor["workers"] or os.cpu_count() or 1)
    out = study.output
    if fresh:
        (out / RUNS_JSONL).unlink(missing_ok=True)
        shutil.rmtree(out / TRAJ_DIR, ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)
    report.write_study_meta(study, out, len(specs))
    done = read_records(out / RUNS_JSONL)
    wanted = {s["run_id"] for s in specs}
    # A kept trajectory that went missing means the run must be redone for its figures.
    for rid in list(done):
        tf = done[rid].get("trajectory_file")
        if rid in wanted and tf and not (out / tf).exists():
            del done[rid]
    todo = [s for s in specs if s["run_id"] not in done]
    skipped = len(specs) - len(todo)
    # Seed-free runs: run the first of each twin group only, copy it to the others.
    reuse = study.executor["reuse_seed_free"]
    sources = {r["twin_key"]: r for r in done.values()
               if reuse and r.get("twin_key") and not r.get("reused_from")}
    to_run, to_copy, queued = [], [], set()
    for s in todo:
        k = s["twin_key"] if reuse else None
        if k is not None and (k in sources or k in queued):
            to_copy.append(s)
        else:
            to_run.append(s)
            if k is not None:
                queued.add(k)
    store = _Store(out)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(specs), initial=skipped, desc=f"study {study.name}", unit="run",
                   dynamic_ncols=True)
    stats = {"ran": 0, "frames": 0, "busy": 0.0, "failed": 0}

    def on_result(spec, res):
        rec = store.add(spec, res)
        done[rec["run_id"]] = rec
        if rec["twin_key"]:
            sources[rec["twin_key"]] = rec
        stats["ran"] += 1
        stats["frames"] += int(rec.get("iterations") or 0)
        stats["busy"] += float(rec.get("wall_s") or 0.0)
        stats["failed"] += not rec["converged"]
        if bar is not None:
            bar.update(1)
            bar.set_postfix(failed=stats["failed"], refresh=False)

    t0 = time.perf_counter()
    try:
        if to_run:
            if executor == "serial":
                _serial(to_run, on_result)
            elif executor == "processes":
                _processes(to_run, on_result, workers)
            elif executor == "dask":
                _dask(to_run, on_result, workers, scheduler)
            else:
                raise ValueError(f"unknown executor {executor!r}")
        for s in to_copy:
            rec = store.add_copy(s, sources[s["twin_key"]])
            done[rec["run_id"]] = rec
            if bar is not None:
                bar.update(1)
    finally:
        store.close()
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0
    files = []
    if reports:
        records = [done[s["run_id"]] for s in specs]
        files = report.write_reports(study, records, out)
        report.write_index(out.parent)
    return StudyResult(out, len(specs), skipped, stats["ran"], wall, executor,
                       1 if executor == "serial" else workers, stats["frames"], stats["busy"],
                       files, len(to_copy))
