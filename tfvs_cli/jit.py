"""Optional compilation with numba: the one place that decides whether compiled kernels run.

Every compiled kernel has a pure-numpy twin, the reference that tests compare it with. A caller
dispatches on :func:`available`::

    if jit.available():
        return _kernel(a, b)       # compiled on first call, cached on disk
    return numpy_twin(a, b)

numba is imported lazily, on the first call of :func:`available` or of a kernel, so that
``tfvs --help`` does not pay for it. Set ``TFVS_JIT=0`` to run the numpy twins only. When numba
is missing or a kernel fails to compile, the numpy twins run and one warning says why.
"""

from __future__ import annotations

import contextlib
import os
import types
import warnings

_state: dict = {"checked": False, "numba": None, "why": "", "suspended": 0}


def _say_once(why: str) -> None:
    if not _state["why"]:
        _state["why"] = why
        warnings.warn(f"tfvs: compiled kernels off ({why}); the numpy path runs",
                      RuntimeWarning, stacklevel=3)


def _numba():
    if not _state["checked"]:
        _state["checked"] = True
        if os.environ.get("TFVS_JIT", "1").strip() in ("0", "false", "off", "no"):
            _state["why"] = "TFVS_JIT=0"  # asked for: no warning
        else:
            try:
                import numba
            except Exception as exc:  # ImportError, or a numba that does not match numpy
                _say_once(f"numba not importable: {type(exc).__name__}: {exc}")
            else:
                _state["numba"] = numba
    return _state["numba"]


def available() -> bool:
    """Whether compiled kernels run (numba importable, not disabled, nothing failed, not
    :func:`suspended`)."""
    return not _state["suspended"] and _numba() is not None


def describe() -> str:
    """What computes the kernels' maths here: ``"numba <version>"`` or ``"numpy"`` (for run
    logs: a log replays bit for bit only on the same path).

    Does not import numba (a run's log header would wait ~1 s for it): before the first
    kernel call the answer is whether numba is installed and not switched off.
    """
    if _state["suspended"]:
        return "numpy"
    if not _state["checked"]:
        import importlib.metadata
        import importlib.util

        if os.environ.get("TFVS_JIT", "1").strip() in ("0", "false", "off", "no") \
                or importlib.util.find_spec("numba") is None:
            return "numpy"
        return f"numba {importlib.metadata.version('numba')}"
    numba = _state["numba"]
    return f"numba {numba.__version__}" if numba is not None else "numpy"


@contextlib.contextmanager
def suspended():
    """Run the numpy twins inside the block (e.g. to replay bit for bit a log recorded on the
    numpy path); no warning."""
    _state["suspended"] += 1
    try:
        yield
    finally:
        _state["suspended"] -= 1


def disable(why: str) -> None:
    """Switch the compiled kernels off for this process (a kernel failed), saying so once."""
    _state["checked"], _state["numba"] = True, None
    _say_once(why)


class _Kernel:
    """A function compiled with ``numba.njit`` on its first call; see :func:`kernel`."""

    def __init__(self, py_func, options: dict):
        self.py_func = py_func
        self.options = options
        self._compiled = None
        self.__name__ = py_func.__name__
        self.__doc__ = py_func.__doc__

    def __call__(self, *args):
        if self._compiled is None:
            numba = _numba()
            if numba is None:
                raise RuntimeError(f"{self.__name__}: compiled kernels are off; "
                                   "dispatch on tfvs_cli.jit.available()")
            self._compiled = self.compile(numba)
        return self._compiled(*args)

    def compile(self, numba):
        """The numba dispatcher; kernels that this one calls are compiled first and seen
        as dispatchers (numba cannot call the lazy wrapper)."""
        if self._compiled is None:
            f = self.py_func
            calls = {name: obj.compile(numba) for name in f.__code__.co_names
                     if isinstance(obj := f.__globals__.get(name), _Kernel)}
            if calls:
                f = types.FunctionType(f.__code__, {**f.__globals__, **calls}, f.__name__,
                                       f.__defaults__, f.__closure__)
                f.__qualname__ = self.py_func.__qualname__
                f.__module__ = self.py_func.__module__
            self._compiled = numba.njit(cache=True, **self.options)(f)
        return self._compiled


def kernel(py_func=None, **options):
    """Decorator: compile ``py_func`` with ``numba.njit(cache=True, **options)`` on first call.

    The undecorated function stays reachable as ``.py_func`` (for debugging; the reference
    for tests is the numpy twin, not the interpreted kernel).
    """
    if py_func is None:
        return lambda f: _Kernel(f, options)
    return _Kernel(py_func, options)
