"""The MAST's neural sensor model (paper Sec. III-C): five voltages -> wind speed and direction.

Two networks, as in the paper: the angle network is fully connected with two hidden ReLU layers and
predicts (cos, sin) of the flow angle, whose ``atan2`` wraps correctly across 0/360 deg; the speed
network has one hidden Tanh layer. Both take the same input features (the five voltages, and their
squares with ``features = "volts_and_squares"``: King's law is linear in E^2), normalized with the
training data's mean and standard deviation. Trained by :mod:`flowdrone_app.sensor_training` (torch);
inference here is plain numpy, with the normalization folded into the first layer, so the flight code
never imports torch; the control loop's per-tick path (:meth:`SensorModel.world_block_stats`) also runs
in C where the install built ``_mast_net.c`` (:mod:`flowdrone_app.sensing.sensor_kernel`), numpy being
its reference.

The model directory (``model.npz`` and ``card.json``), the card's schema and its checks are
:mod:`flowdrone_app.sensing.sensor_card`; the accuracy metrics :mod:`flowdrone_app.sensing.sensor_eval`.

Angles follow ``mast_model``: the flow moves TOWARD ``angle_rad`` in the MAST frame (= body FLU), from
+x, counter-clockwise, in [0, 2 pi).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from flowdrone_app.sensing import sensor_kernel
from flowdrone_app.sensing.mast_model import N_ELEMENTS, MastParams
from flowdrone_app.sensing.sensor_card import (
    DEFAULT_MODEL_DIR,
    SensorModelError,
    check_card,
    check_weights,
    read_model_dir,
    weight_shapes,
    write_model_dir,
)


class _Scratch(NamedTuple):
    """One block size's buffers: the networks' inputs, hidden layers and outputs, and their row views."""

    x: np.ndarray  # features, then the row of ones
    volts: np.ndarray
    squares: np.ndarray
    h0: np.ndarray  # layer 0: [angle ReLU block | speed tanh block]
    h0_relu: np.ndarray
    h0_tanh: np.ndarray
    zeros0: np.ndarray
    z: np.ndarray  # [angle hidden 2 | unit | excess | tanh(speed hidden)]
    z_relu: np.ndarray
    z_tanh: np.ndarray
    zeros1: np.ndarray
    out: np.ndarray  # rows: cos, sin, speed, speed deviation, excess (predict's; predict_air_xy's differ)
    cos: np.ndarray
    sin: np.ndarray
    speed: np.ndarray
    speed_dev: np.ndarray
    excess: np.ndarray
    half_span: np.ndarray


EXCESS_SCALE = 1e6  # see SensorModel._prepare

_max = np.maximum.reduce  # the ufunc's own reduction: no Python wrapper


class BlockStats(NamedTuple):
    """One DAQ block's world wind as the rolling maximum keeps it (:meth:`SensorModel.world_block_stats`):
    over the newest ``window`` samples of the block."""

    samples: int  # how many samples (at most the window)
    top_m_s: float  # their maximum horizontal speed
    sum_x_m_s: float  # the sums of their x and y
    sum_y_m_s: float
    newest_x_m_s: float  # the block's newest sample
    newest_y_m_s: float


class SensorModel:
    """The two networks and their card. ``predict`` is pure but reuses scratch buffers: one per thread."""

    def __init__(
        self,
        weights: Mapping[str, np.ndarray],
        card: Mapping[str, Any],
        where: str = "SensorModel",
        *,
        kernel: bool = True,
    ) -> None:
        """``kernel=False``: :meth:`world_block_stats` runs numpy even where the C kernel is built."""
        check_card(card, where)
        self.card: dict[str, Any] = json.loads(json.dumps(card))  # a plain, private copy
        self.weights = check_weights(weights, weight_shapes(self.card), where)
        with np.errstate(over="ignore", invalid="ignore"):  # overflow is refused just below
            self._prepare()
        for name in ("_w0", "_w1", "_w2", "_w2_air"):  # float32 products of the weights and the card
            if not np.isfinite(getattr(self, name)).all():
                raise SensorModelError(
                    f"{where}: the weights folded with the card's normalization overflow float32 "
                    "(weights or input_normalization / output_normalization values far too large)"
                )
        self._attach_kernel(kernel)

    def _attach_kernel(self, kernel: bool) -> None:
        """The C kernel's copy of the folded layers (None: numpy runs)."""
        self._net = None
        if kernel:
            self._net = sensor_kernel.attach(self._w0, self._w1, self._w2_air, self._rows[0], self._squares)

    def __getstate__(self) -> dict[str, Any]:  # the kernel's network is a C object: rebuilt on load
        state = self.__dict__.copy()
        state["_net"] = self._net is not None
        state["_scratch"] = {}  # buffers, rebuilt on first use
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        kernel = state.pop("_net")
        self.__dict__.update(state)
        self._scratch = {}  # an older pickle's buffers are of another form
        self._attach_kernel(kernel)

    # -- inference -------------------------------------------------------------------------------
    def _prepare(self) -> None:
        """Precompute the inference weights (float32, the precision the networks were trained in).

        Activations are laid out one column per sample, so each layer is one product ``W @ h`` with
        transposed weights whose blocks of rows are contiguous. The input and output normalization and
        the biases are folded into the weights: the input carries a row of ones, and the hidden layers a
        unit (weights 0, bias 1: ReLU keeps it at 1) that carries the next layer's biases.

        * layer 0, one product for both networks, rows [angle hidden 1 | unit | range | speed hidden];
          the range rows are ``u_i - 1`` and ``-u_i - 1`` with ``u_i = (v_i - centre_i) / half_width_i``
          of channel i's training range, so that after the ReLU their sum, the "excess", is 0 exactly
          when every channel is in range, > 0 when one is out, NaN when one is NaN;
        * layer 1, rows [angle hidden 2 | unit | excess * 1e6], written above the speed network's tanh
          outputs;
        * output, one product: (-cos, -sin, speed, speed - mid, excess * 1e6), mid the middle of the
          training speed range; ``atan2 + pi`` lies in [0, 2 pi), and a row is in range when
          ``|speed - mid| + excess * 1e6 <= half`` (half the speed range with its margin): every
          channel within its training range (to about 1e-6 of the range) and the speed within its own.
        """
        c, w = self.card, self.weights
        f8, f4 = np.float64, np.float32
        mean = np.asarray(c["input_normalization"]["mean"], f8)
        std = np.asarray(c["input_normalization"]["std"], f8)
        n_feat = len(mean)
        n_a1, n_a2 = w["angle_w1"].shape
        n_s = w["speed_w0"].shape[1]
        n_r = 2 * N_ELEMENTS

        def first(prefix: str) -> np.ndarray:  # (hidden, n_feat + 1): normalization folded, bias last
            w0 = w[f"{prefix}_w0"].astype(f8) / std[:, None]
            b0 = w[f"{prefix}_b0"].astype(f8) - mean @ w0
            return np.concatenate([w0.T, b0[:, None]], axis=1)

        rng = c["training_input_range_v"]
        margin = np.asarray(rng["margin_v"], f8)
        self._lo = np.asarray(rng["min"], f8) - margin
        self._hi = np.asarray(rng["max"], f8) + margin
        half = np.maximum(0.5 * (self._hi - self._lo), 1e-9)
        u_rows = np.zeros((N_ELEMENTS, n_feat + 1))
        u_rows[np.arange(N_ELEMENTS), np.arange(N_ELEMENTS)] = 1.0 / half
        u_rows[:, -1] = -0.5 * (self._hi + self._lo) / half
        unit0 = np.zeros((1, n_feat + 1))
        unit0[0, -1] = 1.0
        w0 = np.concatenate([first("angle"), unit0, u_rows - unit0, -u_rows - unit0, first("speed")], axis=0)

        a = n_a1 + 1 + n_r  # rows of layer 0 that go through the ReLU
        w1 = np.zeros((n_a2 + 2, a))
        w1[:n_a2, :n_a1] = w["angle_w1"].T
        w1[:n_a2, n_a1] = w["angle_b1"]
        w1[n_a2, n_a1] = 1.0  # unit
        w1[n_a2 + 1, n_a1 + 1 :] = EXCESS_SCALE  # excess

        out = c["output_normalization"]
        s_mean, s_std = float(out["speed_mean_m_s"]), float(out["speed_std_m_s"])
        b = n_a2 + 2
        srng = c["training_speed_range_m_s"]
        self._speed_lo = float(srng["min"]) - float(srng["margin_m_s"])
        self._speed_hi = float(srng["max"]) + float(srng["margin_m_s"])
        w2 = np.zeros((5, b + n_s))
        w2[:2, :n_a2] = -w["angle_w2"].T
        w2[:2, n_a2] = -w["angle_b2"]
        w2[2, n_a2] = float(w["speed_b1"][0]) * s_std + s_mean
        w2[2, b:] = w["speed_w1"][:, 0].astype(f8) * s_std
        w2[3] = w2[2]
        w2[3, n_a2] -= 0.5 * (self._speed_lo + self._speed_hi)
        w2[4, n_a2 + 1] = 1.0

        self._w0 = np.ascontiguousarray(w0, f4)
        self._w1 = np.ascontiguousarray(w1, f4)
        self._w2 = np.ascontiguousarray(w2, f4)
        # predict_air_xy's output rows: cos, sin (as they are; predict takes -cos, -sin for atan2),
        # speed, then speed - high + excess and low - speed + excess: a row is in range exactly when
        # both are <= 0, so one reduction over the block decides the common case
        w2_air = np.zeros_like(w2)
        w2_air[:3] = w2[:3]
        w2_air[:2] *= -1.0
        w2_air[3] = w2[2]
        w2_air[3, n_a2] -= self._speed_hi
        w2_air[4] = -w2[2]
        w2_air[4, n_a2] += self._speed_lo
        w2_air[3:, n_a2 + 1] += 1.0
        self._w2_air = np.ascontiguousarray(w2_air, f4)
        self._rows = (a, b)  # the ReLU blocks of layer 0 and of layer 1
        self._squares = c["architecture"]["features"] == "volts_and_squares"
        self._pi = np.float64(math.pi)
        self._scratch: dict[int, _Scratch] = {}

    def _buffers(self, n: int) -> _Scratch:
        buf = self._scratch.get(n)
        if buf is None:
            if len(self._scratch) >= 8:
                self._scratch.clear()
            f4 = np.float32
            a, b = self._rows
            x = np.ones((self._w0.shape[1], n), f4)  # features, then the row of ones
            h0 = np.empty((self._w0.shape[0], n), f4)
            z = np.empty((self._w2.shape[1], n), f4)  # [angle hidden 2 | unit | excess | tanh(speed hidden)]
            out = np.empty((5, n), f4)
            buf = _Scratch(
                x=x,
                volts=x[:N_ELEMENTS],
                squares=x[N_ELEMENTS : 2 * N_ELEMENTS],
                h0=h0,
                h0_relu=h0[:a],
                h0_tanh=h0[a:],
                zeros0=np.zeros((a, n), f4),
                z=z,
                z_relu=z[:b],
                z_tanh=z[b:],
                zeros1=np.zeros((b, n), f4),
                out=out,
                cos=out[0],
                sin=out[1],
                speed=out[2],
                speed_dev=out[3],
                excess=out[4],
                half_span=np.full(n, 0.5 * (self._speed_hi - self._speed_lo), f4),
            )
            self._scratch[n] = buf
        return buf

    def predict(self, volts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Speed (n,) m/s, angle (n,) rad in [0, 2 pi) and in_range (n,) bool from volts (n, 5), float64.

        ``in_range`` is False where a voltage is not finite, lies outside its channel's training range
        (min/max with the card's margin), or the predicted speed lies outside the training speed range
        (with its margin; the speed network saturates beyond it): the network is not to be trusted
        there (fall back to the physical inversion). Such rows still get a (possibly NaN) prediction,
        never an exception.
        The networks run in float32 (as trained); the outputs are new float64 arrays.
        """
        v = np.asarray(volts, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != N_ELEMENTS:
            raise ValueError(f"SensorModel.predict: volts must have shape (n, {N_ELEMENTS}), got {v.shape}")
        with np.errstate(invalid="ignore", over="ignore"):
            buf = self._forward(v, self._w2)
            mcos, msin, spd, dspd, excess, half = (
                buf.cos,
                buf.sin,
                buf.speed,
                buf.speed_dev,
                buf.excess,
                buf.half_span,
            )
            angle = np.add(np.arctan2(msin, mcos), self._pi, dtype=np.float64)
            speed = spd.astype(np.float64)
            np.abs(dspd, out=dspd)
            np.add(dspd, excess, out=dspd)
            in_range = np.less_equal(dspd, half)  # excess: 0 in range, > 0 out, NaN for NaN inputs
        return speed, angle, in_range

    def _forward(self, volts: np.ndarray, w2: np.ndarray) -> _Scratch:
        """Both networks on volts (n, 5) into the scratch buffers, with the output layer ``w2``
        (:meth:`predict`'s or :meth:`predict_air_xy`'s rows); the buffers, output rows filled."""
        b = self._buffers(len(volts))
        b.volts[...] = volts.T
        if self._squares:
            np.multiply(b.volts, b.volts, out=b.squares)
        np.matmul(self._w0, b.x, out=b.h0)
        np.maximum(b.h0_relu, b.zeros0, out=b.h0_relu)
        np.matmul(self._w1, b.h0_relu, out=b.z_relu)
        np.maximum(b.z_relu, b.zeros1, out=b.z_relu)
        np.tanh(b.h0_tanh, out=b.z_tanh)
        np.matmul(w2, b.z, out=b.out)
        return b

    def predict_air_xy(
        self, volts: np.ndarray, out: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """The control loop's form of :meth:`predict`, for finite volts (n, 5) (the estimator checks):
        the air velocity in the MAST frame, ``speed * (cos, sin)(angle)``, written into rows 0 and 1 of
        ``out`` (float, (>= 2, n); a new (2, n) float32 array when None) and returned, with
        ``in_range``: None when every row is in range (the common case, decided with one reduction),
        else the (n,) mask of :meth:`predict`. The angle network's (cos, sin) outputs are used
        directly, without the atan2 / cos / sin round trip; the result equals :meth:`predict`'s to
        float32 precision. Twelve numpy calls: it runs at 1 kHz worth of samples every 40 Hz tick.
        """
        buf = self._forward(volts, self._w2_air)
        res, cos, sin, spd = buf.out, buf.cos, buf.sin, buf.speed
        scale = np.hypot(cos, sin)
        np.divide(spd, scale, out=scale)  # a (0, 0) direction gives inf: the estimator rejects it
        air = np.multiply(res[:2], scale, out=None if out is None else out[:2])
        bounds = res[3:]
        if _max(bounds, axis=None) <= 0.0:  # NaN (bad volts) fails this too
            return (air if out is None else out), None
        return (air if out is None else out), _max(bounds, axis=0) <= 0.0

    @property
    def kernel(self) -> str:
        """Which implementation :meth:`world_block_stats` runs: "numpy", or the compiled accelerator and
        its instruction set: "c-avx2", "c-sse2", "c-neon" (:mod:`flowdrone_app.sensing.sensor_kernel`)."""
        return sensor_kernel.isa(self._net)

    def world_block_stats(
        self,
        volts: np.ndarray,
        affine: tuple[float, float, float, float, float, float],
        window: int,
    ) -> BlockStats | None:
        """The control loop's whole per-tick use of the networks, in one call.

        The air velocity of each sample (:meth:`predict_air_xy`), mapped by ``affine`` =
        ``(r00, r01, c0, r10, r11, c1)``: ``(x, y) -> (r00 x + r01 y + c0, r10 x + r11 y + c1)`` (the
        estimator's MAST -> world map), summarized over the newest ``window`` samples of the block as
        :class:`BlockStats`: what the rolling maximum keeps per block. None when any sample of
        ``volts`` (n, 5), float64, is not finite, lies outside the network's range or gives a
        non-finite air velocity: the caller then takes the full path (reasons, physical inversion).
        Runs the compiled kernel where it is built (:attr:`kernel`; about 5x faster), else numpy; the
        two agree to float32 precision.
        """
        if self._net is not None:
            try:
                stats = sensor_kernel.block_stats(self._net, volts, affine, window)
            except ValueError:  # not float64 (n, 5): numpy converts, or says what is wrong
                pass
            else:
                return None if stats is None else BlockStats._make(stats)
        n = len(volts)
        if n == 0 or not np.isfinite(volts).all():
            return None
        with np.errstate(divide="ignore", invalid="ignore"):  # a (0, 0) direction: None below
            air, ok = self.predict_air_xy(volts)
        if ok is not None:
            return None
        if not np.isfinite(air).all():
            return None
        r00, r01, c0, r10, r11, c1 = affine
        first = max(0, n - window)
        ax, ay = air[0, first:].astype(np.float64), air[1, first:].astype(np.float64)
        wx, wy = (r00 * ax + r01 * ay + c0).tolist(), (r10 * ax + r11 * ay + c1).tolist()
        return BlockStats(
            n - first, max(map(math.hypot, wx, wy)), math.fsum(wx), math.fsum(wy), wx[-1], wy[-1]
        )

    # -- card views --------------------------------------------------------------------------------
    @property
    def physical_params(self) -> MastParams:
        """The physical model fitted to the same training data (for the physical-inversion fallback)."""
        return MastParams.from_dict(self.card["physical_params"])

    @property
    def input_range_v(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-channel (low, high) voltages outside which ``in_range`` is False (margin included)."""
        return self._lo.copy(), self._hi.copy()

    @property
    def speed_range_m_s(self) -> tuple[float, float]:
        """(low, high) predicted speeds outside which ``in_range`` is False (margin included)."""
        return self._speed_lo, self._speed_hi

    # -- files -------------------------------------------------------------------------------------
    def save(self, model_dir: str | Path) -> Path:
        """Write ``model.npz`` and ``card.json`` into ``model_dir`` (created if needed)."""
        return write_model_dir(model_dir, self.weights, self.card)

    @classmethod
    def load(cls, model_dir: str | Path = DEFAULT_MODEL_DIR, *, kernel: bool = True) -> SensorModel:
        """Load a model directory; any problem raises :class:`SensorModelError` naming the file.
        ``kernel``: as in the constructor."""
        files = read_model_dir(model_dir)
        return cls(files.weights, files.card, where=files.weights_file, kernel=kernel)
