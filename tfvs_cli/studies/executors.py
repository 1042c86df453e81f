"""Executors of a study's runs: serial, a process pool, or Dask. They only differ in where
:func:`~tfvs_cli.studies.runner.execute_run` (one run) or
:func:`~tfvs_cli.studies.runner.execute_batch` (a batch in lockstep) runs; every run is a
pure function of its spec.

Pool workers die with their parent: a ``kill -9`` of ``tfvs evaluate`` leaves no worker (and
so no multiprocessing resource tracker, which exits when the last worker has gone) behind.
:func:`check_scheduler` and :func:`security_from` check a Dask scheduler address and its TLS
files before anything is written.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time

from tfvs_cli.errors import ConfigError
from tfvs_cli.studies.store import UNFINISHED

#: Seconds between a pool worker's checks that the process that started it is alive.
PARENT_POLL_S = 0.5
#: Address schemes of a Dask scheduler that ``--scheduler`` accepts.
SCHEDULER_SCHEMES = ("tcp", "tls")
DASK_EXTRA = "pip install 'tfvs[dask]'"
_PR_SET_PDEATHSIG = 1  # linux/prctl.h


class StudyRunError(RuntimeError):
    """A run raised an unexpected error (a bug, not a failed closed loop)."""


def _worker_init(parent_pid: int | None = None, poll_s: float = PARENT_POLL_S):
    # Ctrl-C is the parent's business: it cancels the pool. A worker interrupted mid-run
    # would otherwise return an "interrupted" run.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if parent_pid is not None:
        exit_with_parent(parent_pid, poll_s)
    __import__("cv2").setNumThreads(1)  # one process per core already: no OpenCV threads


def exit_with_parent(parent_pid: int, poll_s: float = PARENT_POLL_S, *,
                     pdeathsig: bool = True) -> threading.Thread:
    """End this process as soon as ``parent_pid`` is no longer its parent.

    On Linux the kernel sends SIGKILL when the parent dies (``PR_SET_PDEATHSIG``; the pool
    is started by the thread that waits for it, so that thread outlives its workers).
    Everywhere, a daemon thread also compares ``os.getppid()`` with ``parent_pid`` every
    ``poll_s`` seconds and calls ``os._exit(1)`` once they differ: this covers a parent
    that died before the prctl call and the platforms without it (``pdeathsig=False``
    leaves only the poll, for tests).

    Returns
    -------
    threading.Thread
        The watching thread (a daemon, already started).
    """
    if pdeathsig and sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError):
            pass  # the poll below still works

    def watch():
        while os.getppid() == parent_pid:
            time.sleep(poll_s)
        os._exit(1)  # an orphan: nobody will read our result

    t = threading.Thread(target=watch, name="tfvs-parent-watch", daemon=True)
    t.start()
    return t


def serial(todo, on_result, execute_run):
    """Run in this process. ``todo`` holds runs or batches of runs (``execute_run`` then
    returns a list, and ``on_result`` deals with its interrupted runs)."""
    for spec in todo:
        res = execute_run(spec)
        if isinstance(res, dict) and res["record"]["status"] in UNFINISHED:
            raise KeyboardInterrupt
        on_result(spec, res)


def processes(todo, on_result, execute_run, workers: int):
    """A spawn-context process pool with a bounded window of submitted runs."""
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    # spawn: no state inherited from the parent (threads, open files), the same in any host
    ex = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                             initializer=_worker_init, initargs=(os.getpid(),))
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
        # Our own workers, killed: their current runs are dropped anyway. (SIGTERM would be
        # caught by the servo loop, which ends its run and then takes the next queued one.)
        for p in list((getattr(ex, "_processes", None) or {}).values()):
            p.kill()
        ex.shutdown(wait=False, cancel_futures=True)
        raise
    ex.shutdown(wait=True)


def dask(todo, on_result, execute_run, workers: int, scheduler: str | None, *,
         security=None):
    """A local Dask cluster, or the scheduler at ``scheduler`` (checked first with
    :func:`check_scheduler`; ``security`` from :func:`security_from`)."""
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise StudyRunError(f"the dask executor needs the optional extra: {DASK_EXTRA}") \
            from None
    cluster = None
    if scheduler is None:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address=None)
        client = Client(cluster)
    else:
        client = Client(scheduler, security=security)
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


# --- Dask scheduler checks: run before anything is written --------------------------------


def require_distributed(what: str = "the dask executor"):
    """The ``distributed`` module, or a :class:`ConfigError` naming the optional extra."""
    try:
        import distributed
    except ImportError:
        raise ConfigError(f"{what} needs the optional extra: {DASK_EXTRA}") from None
    return distributed


def parse_scheduler(address: str) -> tuple[str, str, int]:
    """``(scheme, host, port)`` of a Dask scheduler address ``tcp://HOST:PORT`` or
    ``tls://HOST:PORT`` (an IPv6 host in brackets: ``tcp://[::1]:8786``).

    Raises
    ------
    ConfigError
        ``--scheduler: ...`` for any other form: another scheme, no host, a port outside
        1-65535, a path, a query or user info.
    """
    from urllib.parse import urlsplit

    def bad(why: str):
        return ConfigError(f"--scheduler: {address!r}: {why}; expected tcp://HOST:PORT or "
                           "tls://HOST:PORT")

    if not isinstance(address, str) or not address:
        raise bad("empty address")
    if address != address.strip() or any(c.isspace() for c in address):
        raise bad("white space in the address")
    if "://" not in address:
        raise bad("no scheme")
    scheme = address.split("://", 1)[0]
    if scheme not in SCHEDULER_SCHEMES:  # lower case only, as Dask itself
        raise bad(f"scheme {scheme + '://'!r} is not supported")
    try:
        u = urlsplit(address)
    except ValueError as exc:
        raise bad(str(exc)) from None
    netloc = u.netloc
    if "@" in netloc:
        raise bad("user info is not supported")
    if u.path or u.query or u.fragment:
        raise bad("a path, query or fragment is not supported")
    if not netloc.startswith("[") and netloc.count(":") > 1:
        raise bad("an IPv6 host goes in brackets, e.g. tcp://[::1]:8786")
    host = u.hostname
    if not host:
        raise bad("no host")
    try:
        port = u.port
    except ValueError:
        raise bad("the port must be a number in 1-65535") from None
    if port is None:
        raise bad("no port")
    if not 1 <= port <= 65535:
        raise bad("the port must be a number in 1-65535")
    return scheme, host, port


def security_from(tls_ca_file=None, tls_cert=None, tls_key=None):
    """A ``distributed.security.Security`` that requires TLS, from the ``--tls-*`` files, or
    None when none is given.

    Parameters
    ----------
    tls_ca_file : path, optional
        CA certificate(s) that signed the scheduler's certificate (required with TLS).
    tls_cert : path, optional
        This client's certificate (PEM; may hold the key too; required with TLS: Dask
        authenticates both ends).
    tls_key : path, optional
        This client's private key, when not in ``tls_cert``.

    Raises
    ------
    ConfigError
        A file is missing, a key without a certificate, a CA file without a certificate or
        the reverse, a file that is not PEM, or ``distributed`` is not installed.
    """
    from pathlib import Path

    given = {"--tls-ca-file": tls_ca_file, "--tls-cert": tls_cert, "--tls-key": tls_key}
    if all(v is None for v in given.values()):
        return None
    for opt, value in given.items():
        if value is not None and not Path(value).is_file():
            raise ConfigError(f"{opt}: {value}: no such file")
    if tls_key is not None and tls_cert is None:
        raise ConfigError("--tls-key: needs --tls-cert (the certificate of the key)")
    if tls_ca_file is None:
        raise ConfigError("--tls-ca-file: needed with --tls-cert, to verify the scheduler's "
                          "certificate")
    if tls_cert is None:
        raise ConfigError("--tls-cert: needed with --tls-ca-file: Dask's TLS authenticates "
                          "both ends")
    require_distributed("TLS to a Dask scheduler")
    from distributed.security import Security

    sec = Security(tls_ca_file=str(tls_ca_file),
                   tls_client_cert=None if tls_cert is None else str(tls_cert),
                   tls_client_key=None if tls_key is None else str(tls_key),
                   require_encryption=True)
    try:
        sec.get_connection_args("client")  # loads the files: a bad PEM fails here
    except Exception as exc:
        raise ConfigError(f"--tls-ca-file/--tls-cert/--tls-key: cannot load: "
                          f"{_short(exc)}") from None
    return sec


def _short(exc: BaseException, limit: int = 200) -> str:
    text = str(exc).strip().splitlines()
    text = text[0] if text else ""
    text = f"{type(exc).__name__}: {text}" if text else type(exc).__name__
    return text if len(text) <= limit else text[:limit - 3] + "..."


class _QuietLoggers:
    """Silence distributed's and tornado's loggers while probing a peer that may not speak
    Dask (their warnings and tracebacks would otherwise reach stderr)."""

    NAMES = ("distributed", "tornado", "asyncio")

    def __enter__(self):
        import logging

        self._old = {}
        for name in self.NAMES:
            lg = logging.getLogger(name)
            self._old[name] = lg.level
            lg.setLevel(logging.CRITICAL + 1)
        return self

    def __exit__(self, *exc):
        import logging

        for name, level in self._old.items():
            logging.getLogger(name).setLevel(level)
        return False


async def _identity(address: str, conn_args: dict, timeout_s: float):
    """The peer's answer to Dask's ``identity`` request (pickled parts left unread)."""
    from distributed.comm import connect

    comm = await connect(address, timeout=timeout_s, deserialize=False, **conn_args)
    try:
        await comm.write({"op": "identity", "reply": True})
        return await comm.read()
    finally:
        comm.abort()


def _new_client(distributed, address: str, security, timeout_s: float):
    """``distributed.Client(address, ...)``; if it fails, the half-made client is closed
    here, so that its ``__del__`` prints no traceback at exit."""
    cls = distributed.Client
    client = cls.__new__(cls)
    try:
        client.__init__(address, timeout=timeout_s, security=security, set_as_default=False)
    except BaseException:
        _discard_client(client, timeout_s)
        raise
    return client


def _discard_client(client, timeout_s: float) -> None:
    try:
        client.close(timeout=timeout_s)
    except Exception:  # best effort: the check has its answer already
        pass
    if getattr(client, "status", "closed") not in ("closed", "newly-created"):
        client.status = "closed"  # its __del__ would try (and fail) to close it again
        runner = getattr(client, "_loop_runner", None)
        if runner is not None:
            try:
                runner.stop()
            except Exception:
                pass


def check_scheduler(address: str, *, security=None, timeout_s: float = 5.0) -> None:
    """Check that ``address`` is a Dask scheduler that this client can use, before a study
    writes anything.

    In order: the address form (:func:`parse_scheduler`), the optional extra, a plain TCP
    connection (a closed port or an unknown host fails here), Dask's ``identity`` request
    on one connection (the answer must come from a ``Scheduler``), then a
    ``distributed.Client``, closed again. Each step is bounded by ``timeout_s``. A peer that
    is not Dask fails at the ``identity`` step, typically with the ``MemoryError`` or
    ``OverflowError`` of the first 8 bytes of its answer read as a frame length; any
    failure of any step becomes a ConfigError.

    Parameters
    ----------
    address : str
        ``tcp://HOST:PORT`` or ``tls://HOST:PORT``.
    security : distributed.security.Security, optional
        From :func:`security_from`; a ``tls://`` address needs it unless Dask's own
        configuration provides the TLS files.
    timeout_s : float
        Bound of each of the three connections.

    Raises
    ------
    ConfigError
        ``--scheduler: ADDRESS: ...``.
    """
    import asyncio
    import socket
    import ssl

    scheme, host, port = parse_scheduler(address)
    if security is not None and getattr(security, "require_encryption", False) \
            and scheme != "tls":
        raise ConfigError(f"--scheduler: {address}: the TLS options need a tls:// address")
    distributed = require_distributed(f"--scheduler {address}")
    try:
        sec = security if security is not None else distributed.Security()
        conn_args = sec.get_connection_args("client")
    except Exception as exc:  # Dask's own TLS configuration is broken
        raise ConfigError(f"--scheduler: {address}: TLS set-up: {_short(exc)}") from None
    ctx = conn_args.get("ssl_context")
    if scheme == "tls" and ctx is None:
        raise ConfigError(f"--scheduler: {address}: tls:// needs --tls-ca-file and --tls-cert "
                          "(and --tls-key unless the certificate file holds the key)")
    try:
        with socket.create_connection((host, port), timeout=timeout_s) as sock:
            if scheme == "tls":  # a whole handshake: the scheduler logs no failed one
                with ctx.wrap_socket(sock, server_hostname=host):
                    pass
    except socket.gaierror as exc:
        raise ConfigError(f"--scheduler: {address}: unknown host {host!r} "
                          f"({exc.strerror})") from None
    except TimeoutError:
        raise ConfigError(f"--scheduler: {address}: no answer within {timeout_s:g} s") \
            from None
    except ssl.SSLError as exc:
        raise ConfigError(f"--scheduler: {address}: TLS handshake failed "
                          f"({exc.reason or _short(exc)})") from None
    except OSError as exc:
        raise ConfigError(f"--scheduler: {address}: cannot connect "
                          f"({exc.strerror or _short(exc)})") from None
    with _QuietLoggers():
        try:
            answer = asyncio.run(asyncio.wait_for(_identity(address, conn_args, timeout_s),
                                                  timeout_s))
        except (Exception, asyncio.CancelledError) as exc:  # MemoryError, OverflowError,...
            why = (f"no Dask answer within {timeout_s:g} s"
                   if isinstance(exc, TimeoutError | asyncio.TimeoutError) else _short(exc))
            raise ConfigError(f"--scheduler: {address}: not a Dask scheduler: "
                              f"{why}") from None
        kind = answer.get("type") if isinstance(answer, dict) else None
        if kind != "Scheduler":
            raise ConfigError(f"--scheduler: {address}: not a Dask scheduler: its identity is "
                              f"{str(kind or type(answer).__name__)[:40]!r}")
        try:
            client = _new_client(distributed, address, security, timeout_s)
        except Exception as exc:  # any failure is a refusal
            raise ConfigError(f"--scheduler: {address}: the scheduler did not accept this "
                              f"client: {_short(exc)}") from None
        _discard_client(client, timeout_s)
