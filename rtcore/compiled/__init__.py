"""The maths of each control period as compiled kernels (numba), loaded before the loop runs.

What runs every period - the encoder state filter (``state_filter``), the NN estimator's
forward pass, residual filter, detection statistic and adaptive law (``estimator``, Eqs.
22-25), the computed-torque law with Eq. 27 (``controller``) and the plant's RK4 step with
its dynamics (``dynamics``, Eq. 1) - is written once, here, as ``@njit`` functions: floats,
ints and preallocated float64 arrays in, no Python object inside. The classes of
``rtcore.control`` and ``rtcore.sim_plant`` hold the state in those arrays and call the
kernels; there is no second, interpreted implementation.

Why numba: it installs from wheels (numba + llvmlite, no compiler on the target), compiles
the plain-Python source the tests read, and its entry points take Python floats directly.
Cython or a C extension would need a compiler where the project is installed, and mypyc
leaves every float boxed.

Never compiled in the loop (``load``): every kernel has its signatures fixed here; ``load()``
compiles them, or loads them from numba's on-disk cache, once per process, and then
disables compilation, so a call with other types raises instead of compiling. The cache is
numba's: beside the sources when that is writable, else in the user's cache directory
(``~/.cache/numba``), or ``$NUMBA_CACHE_DIR``; a read-only install works. The per-cycle code
calls a kernel's entry point (``entry``): the compiled function itself, without the
dispatcher's type matching. ``LoadReport`` says what start-up cost (``rtcore run`` and
``bench`` report it); ``compile_events`` counts compilations (the test that none happens once
the loop runs).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from numba import njit

_KERNELS: list = []          # (dispatcher, signatures), in definition order


def kernel(*signatures):
    """``@kernel(sig, ...)``: an ``@njit`` function compiled for exactly these signatures by
    ``load`` (numba's cache on; the numpy error model: a division by zero gives inf or nan,
    as in the interpreted maths, and never raises inside the loop)."""

    def wrap(fn):
        dispatcher = njit(cache=True, nogil=True, error_model="numpy")(fn)
        _KERNELS.append((dispatcher, signatures))
        return dispatcher

    return wrap


def inner(fn):
    """An ``@njit`` helper of kernels: compiled into the kernels that call it (never called
    from Python in the loop, so it needs no signature of its own)."""
    return njit(cache=True, nogil=True, error_model="numpy")(fn)


@dataclass(frozen=True)
class LoadReport:
    """What ``load`` cost: wall time, and how many signatures came from numba's cache and how
    many were compiled (a cold cache: all of them)."""

    seconds: float
    loaded_from_cache: int
    compiled: int

    def as_dict(self) -> dict:
        return {"seconds": self.seconds, "loaded_from_cache": self.loaded_from_cache,
                "compiled": self.compiled, "cache": "warm" if self.compiled == 0 else "cold"}


_report: LoadReport | None = None


def load() -> LoadReport:
    """Compile (or load from the cache) every kernel for its signatures, once per process,
    then disable compilation. Idempotent: later calls return the first call's report."""
    global _report
    if _report is not None:
        return _report
    from rtcore.compiled import controller, dynamics, estimator, state_filter  # noqa: F401  (registers them)

    t0 = time.perf_counter()
    for dispatcher, signatures in _KERNELS:
        for sig in signatures:
            dispatcher.compile(sig)
    hits = sum(sum(d.stats.cache_hits.values()) for d, _ in _KERNELS)
    misses = sum(sum(d.stats.cache_misses.values()) for d, _ in _KERNELS)
    for dispatcher, _ in _KERNELS:
        dispatcher.disable_compile()
    _report = LoadReport(time.perf_counter() - t0, hits, misses)
    return _report


def entry(dispatcher, index: int = 0):
    """The compiled function of ``dispatcher``'s ``index``-th signature (after ``load``): a
    builtin that unboxes its arguments and runs the machine code, with no type dispatch."""
    load()
    return dispatcher.overloads[dispatcher.signatures[index]].entry_point


def kernels() -> list:
    """Every registered kernel's dispatcher (after ``load``)."""
    load()
    return [d for d, _ in _KERNELS]


class compile_events:
    """``with compile_events() as seen: ...``: ``seen.count`` is the number of numba
    compilations that started inside the block (numba's ``numba:compile`` event)."""

    def __enter__(self):
        from numba.core import event

        self.count = 0
        outer = self

        class _Count(event.Listener):
            def on_start(self, ev):
                outer.count += 1

            def on_end(self, ev):
                pass

        self._listener = _Count()
        event.register("numba:compile", self._listener)
        return self

    def __exit__(self, *exc):
        from numba.core import event

        event.unregister("numba:compile", self._listener)
        return False
