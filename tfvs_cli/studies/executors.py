"""Executors of a study's runs: serial, a process pool, or Dask. They only differ in where
:func:`~tfvs_cli.studies.runner.execute_run` runs; every run is a pure function of its spec.
"""

from __future__ import annotations

import signal

from tfvs_cli.studies.store import UNFINISHED


class StudyRunError(RuntimeError):
    """A run raised an unexpected error (a bug, not a failed closed loop)."""


def _worker_init():
    # Ctrl-C is the parent's business: it cancels the pool. A worker interrupted mid-run
    # would otherwise return an "interrupted" run.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def serial(todo, on_result, execute_run):
    """Run in this process."""
    for spec in todo:
        res = execute_run(spec)
        if res["record"]["status"] in UNFINISHED:
            raise KeyboardInterrupt
        on_result(spec, res)


def processes(todo, on_result, execute_run, workers: int):
    """A spawn-context process pool with a bounded window of submitted runs."""
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    # spawn: no state inherited from the parent (threads, open files), the same in any host
    ex = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                             initializer=_worker_init)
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


def dask(todo, on_result, execute_run, workers: int, scheduler: str | None):
    """A local Dask cluster, or the scheduler at ``scheduler``."""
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
