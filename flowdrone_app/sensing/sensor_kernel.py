"""The bridge to the C kernel of the sensor networks' control-loop path (``_mast_net.c``).

``flowdrone_app.sensing._mast_net`` is a CPython extension that ``setup.py`` builds where a compiler
exists; it runs :meth:`~flowdrone_app.sensing.sensor_model.SensorModel.world_block_stats` on its own copy
of the model's folded float32 layers, about 5x faster than numpy. It is optional: where it is not built,
or a model is made with ``kernel=False``, numpy runs (the reference; tests/test_sensor_kernel.py holds the
two equal to float32 precision).
"""

from __future__ import annotations

import numpy as np

try:  # optional: depends on the build
    from flowdrone_app.sensing import _mast_net
except ImportError:  # pragma: no cover - depends on the build
    _mast_net = None


def attach(
    w0: np.ndarray, w1: np.ndarray, w2_air: np.ndarray, relu_rows: int, squares: bool
) -> object | None:
    """The kernel's copy of a model's folded layers (a C object, not picklable), or None where the kernel
    is not built: numpy then runs. ``relu_rows``: the rows of layer 0 that go through the ReLU;
    ``squares``: the inputs carry the voltages' squares."""
    if _mast_net is None:
        return None
    return _mast_net.prepare(w0, w1, w2_air, relu_rows, squares)


def isa(net: object | None) -> str:
    """Which implementation runs for ``net`` (:func:`attach`'s result): "numpy", or the kernel and its
    instruction set: "c-avx2", "c-sse2", "c-neon"."""
    return "numpy" if net is None else _mast_net.isa(net)


def block_stats(
    net: object, volts: np.ndarray, affine: tuple[float, float, float, float, float, float], window: int
) -> tuple[int, float, float, float, float, float] | None:
    """The kernel's ``world_block_stats`` on ``net``, as a plain tuple (the fields of
    :class:`~flowdrone_app.sensing.sensor_model.BlockStats`), or None for the full path. Raises
    ValueError where ``volts`` is not float64 (n, 5): the caller's numpy path converts it, or says what
    is wrong."""
    return _mast_net.block_stats(net, volts, *affine, window)
