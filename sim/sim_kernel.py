"""The bridge to the simulator's C kernels (``sim/_sim_kernel.c``), optional.

``sim._sim_kernel`` is a CPython extension that ``setup.py`` builds where a compiler exists. It runs two
hot paths of a simulated flight, each beside its Python original, which stays the reference and runs
wherever the kernel is not built:

* the physics loop (``QuadrotorSim.step``: PX4's rate loop and allocation, motors, rotor forces, drag,
  a ``StepGust``'s wind, and the loop's pybullet calls made from C), bit for bit the Python's;
* the synthetic MAST's block (``SimDaq.read_new``: the gust at the sample instants, bit for bit; the
  relative air; ``SyntheticMast.sample``, to rounding: libm's transcendental functions against numpy's
  vectorized ones). tests/test_sim_kernel.py holds each to its original.

``available()`` says whether it is built; ``disabled()`` turns it off for a block of code (the tests
and ``benchmarks/flight_fingerprint.py --no-sim-kernel`` compare the two).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from types import ModuleType

try:  # optional: depends on the build
    from sim import _sim_kernel as _kernel

    import_error = ""
except ImportError as exc:  # pragma: no cover - depends on the build
    _kernel = None
    import_error = str(exc)  # not built, or a broken file: what flowdrone check says

_enabled = True


def module() -> ModuleType | None:
    """The kernel module where it is built and enabled, else None (the Python paths run)."""
    return _kernel if _enabled else None


def available() -> bool:
    return _kernel is not None


@contextmanager
def disabled() -> Iterator[None]:
    """Objects built inside this block run the Python / numpy paths."""
    global _enabled
    saved = _enabled
    _enabled = False
    try:
        yield
    finally:
        _enabled = saved
