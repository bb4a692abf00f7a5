"""The classical sensor model: fit the MAST's physical model to tunnel data, then invert it per sample.

:func:`fit_mast_params` fits each element's constants of :mod:`flowdrone_app.sensing.mast_model`
(azimuth, King's A, B, n, yaw sensitivity k, lee factor) to tunnel data by Levenberg-Marquardt, one
element at a time (an element's voltage depends on its own constants only). The pitch sensitivity h is
not identifiable from a horizontal tunnel sweep and is kept from ``initial``.

:class:`PhysicalInversion` turns five voltages into the horizontal speed and angle that explain them
best: per sample, least squares over (speed, angle) of ``|volts - element_volts(params, speed, angle)|``,
by a one-dimensional search over a table of angles (King's law inverted per element; for each angle the
best speed in closed form; two thin products for the whole batch and a parabola through the best three),
then Gauss-Newton in volts with analytic derivatives (one step by default), vectorized over the batch. It
is the reference the network is judged against and the fallback when the network's inputs leave its
training range. It assumes no vertical flow (a vertical flow raises the residual).
"""

from __future__ import annotations

import math

import numpy as np

from flowdrone_app.sensing.calibration import CalibrationData, CalibrationError
from flowdrone_app.sensing.mast_model import (
    LEE_SHARPNESS,
    N_ELEMENTS,
    MastParams,
    effective_speed,
)

# The fitted constants of one element, in this order; pitch_h is held (see the module docstring).
FIT_FIELDS = ("azimuth_rad", "king_a_v2", "king_b", "king_n", "yaw_k", "lee_factor")
FIT_BOUNDS = {  # physical limits each fitted constant is held within
    "azimuth_rad": (-math.inf, math.inf),
    "king_a_v2": (1e-6, math.inf),
    "king_b": (1e-6, math.inf),
    "king_n": (0.05, 1.5),
    "yaw_k": (0.0, 2.0),
    "lee_factor": (0.01, 1.0),
}


class PhysicalFitError(CalibrationError):
    """Tunnel data the physical model cannot be fitted to (too few points, no angle coverage)."""


def _element_volts_1(p: np.ndarray, speed: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Static voltage of one element with constants ``p`` (FIT_FIELDS order), vertical flow 0."""
    phi, a, b, n, k, lee = p
    c = np.cos(angle + math.pi - phi)
    w = lee + (1.0 - lee) * 0.5 * (1.0 + np.tanh(c / LEE_SHARPNESS))
    q = speed * speed * (w * c * c + k * k * (1.0 - c * c))
    return np.sqrt(np.maximum(a + b * np.power(np.maximum(q, 0.0), 0.5 * n), 1e-12))


def _initial_azimuths(data: CalibrationData) -> np.ndarray:
    """Each element's azimuth from where it responds most: the lee asymmetry makes the first circular
    harmonic of its voltage point at the flow toward ``phi + pi`` (straight at its window)."""
    theta = data.angle_rad
    v = data.volts - data.volts.mean(axis=0)
    z = (v * np.exp(1j * theta)[:, None]).sum(axis=0)
    return np.mod(np.angle(z) + math.pi, 2 * math.pi)


def _clip(p: np.ndarray) -> np.ndarray:
    return np.array([np.clip(x, *FIT_BOUNDS[f]) for f, x in zip(FIT_FIELDS, p, strict=True)])


def _linear_king(p: np.ndarray, speed: np.ndarray, angle: np.ndarray, volts: np.ndarray) -> np.ndarray:
    """Given the other constants, King's A and B by linear least squares on E^2 = A + B * U_eff^n."""
    unit = p.copy()
    unit[1], unit[2] = 0.0, 1.0
    ueff_n = _element_volts_1(unit, speed, angle) ** 2  # = U_eff^n (A = 0, B = 1)
    m = np.stack([np.ones_like(ueff_n), ueff_n], axis=1)
    (a, b), *_ = np.linalg.lstsq(m, volts**2, rcond=None)
    out = p.copy()
    out[1], out[2] = a, b
    return _clip(out)


def _lm_fit_element(
    p0: np.ndarray, speed: np.ndarray, angle: np.ndarray, volts: np.ndarray, max_iter: int
) -> np.ndarray:
    """Levenberg-Marquardt (Marquardt's diagonal scaling) with a forward-difference Jacobian."""
    p = p0.copy()
    r = volts - _element_volts_1(p, speed, angle)
    cost = float(r @ r)
    lam = 1e-3
    for _ in range(max_iter):
        jac = np.empty((len(speed), len(p)))
        for j in range(len(p)):
            h = 1e-6 * max(1.0, abs(p[j]))
            dp = p.copy()
            dp[j] += h
            jac[:, j] = (_element_volts_1(dp, speed, angle) - (volts - r)) / h
        jtj = jac.T @ jac
        g = jac.T @ r
        improved = False
        for _ in range(12):
            a = jtj + lam * np.diag(np.maximum(np.diag(jtj), 1e-12))
            try:
                step = np.linalg.solve(a, g)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            p_new = _clip(p + step)
            r_new = volts - _element_volts_1(p_new, speed, angle)
            cost_new = float(r_new @ r_new)
            if cost_new < cost:
                done = cost - cost_new < 1e-12 * cost
                p, r, cost, improved = p_new, r_new, cost_new, True
                lam = max(lam / 3.0, 1e-9)
                break
            lam *= 4.0
        if not improved or done:
            break
    return p


def fit_mast_params(
    data: CalibrationData, initial: MastParams | None = None, *, max_iter: int = 100
) -> MastParams:
    """Least-squares fit of the per-element constants of ``mast_model`` to tunnel data.

    ``initial`` (default: the nominal MAST with each azimuth found from the data) seeds the fit and gives
    the pitch sensitivity, which a horizontal sweep cannot identify.
    """
    n_points = len({(round(s, 6), round(a, 6)) for s, a in zip(data.speed_m_s, data.angle_deg, strict=True)})
    if n_points < 3 * len(FIT_FIELDS):
        raise PhysicalFitError(f"{data.source}: {n_points} distinct (speed, angle) points; need at least 18")
    if np.ptp(data.angle_deg) < 180.0:
        span = np.ptp(data.angle_deg)
        raise PhysicalFitError(f"{data.source}: the angles span {span:.0f} deg; need the full circle")
    init = initial or MastParams.nominal()
    azimuths = init.azimuth_rad if initial is not None else _initial_azimuths(data)
    speed, angle = data.speed_m_s, data.angle_rad
    fitted = {f: np.empty(N_ELEMENTS) for f in FIT_FIELDS}
    for i in range(N_ELEMENTS):
        p0 = np.array([azimuths[i], *(getattr(init, f)[i] for f in FIT_FIELDS[1:])])
        if initial is None:
            p0 = _linear_king(p0, speed, angle, data.volts[:, i])
        p = _lm_fit_element(p0, speed, angle, data.volts[:, i], max_iter)
        for f, x in zip(FIT_FIELDS, p, strict=True):
            fitted[f][i] = x
    fitted["azimuth_rad"] = np.mod(fitted["azimuth_rad"], 2 * math.pi)
    return MastParams(pitch_h=init.pitch_h.copy(), **fitted)


class PhysicalInversion:
    """Speed and angle from five voltages by inverting the calibrated physical model (see module doc).

    ``predict(volts (n, 5)) -> (speed_m_s (n,), angle_rad (n,) in [0, 2 pi), residual_v (n,))``, the
    residual the rms over the five elements of measured minus modelled volts at the solution: large when
    the voltages fit no horizontal flow (a broken element, vertical flow, drift). Rows with non-finite
    voltages give NaN, never an exception. The residual after the last step is the Gauss-Newton
    (linearized) prediction, exact to second order. Batch 25 takes about 0.3 ms.
    """

    def __init__(
        self,
        params: MastParams,
        *,
        speed_range_m_s: tuple[float, float] = (1e-6, 15.0),  # down to still air (see _initial_guess)
        n_angles: int = 360,
        gauss_newton_steps: int = 1,
    ) -> None:
        if not 0 < speed_range_m_s[0] < speed_range_m_s[1]:
            raise ValueError(f"PhysicalInversion: speed_range_m_s must be 0 < low < high: {speed_range_m_s}")
        if n_angles < 8 or gauss_newton_steps < 0:
            raise ValueError(
                f"PhysicalInversion: need n_angles >= 8 and gauss_newton_steps >= 0, "
                f"got {n_angles} and {gauss_newton_steps}"
            )
        self.params = params
        self.gauss_newton_steps = gauss_newton_steps
        self._min_speed_m_s, self._max_speed_m_s = speed_range_m_s
        p = params
        self._phi = p.azimuth_rad - math.pi  # alpha = theta + pi - phi = theta - (phi - pi)
        self._a, self._b, self._n = p.king_a_v2, p.king_b, p.king_n
        self._half_n = 0.5 * p.king_n
        self._two_over_n = 2.0 / p.king_n
        self._k2 = p.yaw_k**2
        half = 0.5 * (1.0 - p.lee_factor)
        self._w0 = p.lee_factor + half  # w = w0 + w1 * tanh(c / sharpness)
        self._w1 = half
        self._dw = half / LEE_SHARPNESS  # dw/dc = dw * (1 - tanh^2)
        self._ones = np.ones(N_ELEMENTS)
        # The angle table of the initial guess: g_i(theta) = U_eff_i^2 / U^2 on a grid of angles.
        self._angle_step_rad = 2 * math.pi / n_angles
        self._grid_angle = np.arange(n_angles) * self._angle_step_rad
        g = effective_speed(p, np.ones(n_angles), self._grid_angle) ** 2  # (m, 5)
        self._g_t = np.ascontiguousarray(g.T, dtype=np.float32)  # (5, m)
        self._g2_t = np.ascontiguousarray((g * g).T, dtype=np.float32)
        self._weight_c = (0.25 * p.king_n * p.king_b) ** 2

    def _initial_guess(self, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A first (speed, angle) per row, from a one-dimensional search over the angle.

        King's law inverted per element gives y_i = U_eff_i^2 = U^2 g_i(theta). For a given angle the best
        U^2 (weighted least squares in y, each element weighted by (dE/dy)^2 so that it counts by its
        voltage error) is N / D with N = sum w y g, D = sum w g^2, and the fit improves with N^2 / D:
        two thin float32 products over the angle table, an argmax and a parabola through the neighbours.
        """
        pn = np.maximum((v * v - self._a) / self._b, 1e-3)  # U_eff^n
        y = np.maximum(np.exp(self._two_over_n * np.log(pn)), 1e-30)  # U_eff^2
        q = pn / (np.maximum(v, 0.5) * y)  # (the floors keep the weights finite for absurd voltages)
        w = self._weight_c * (q * q)
        num = (w * y).astype(np.float32) @ self._g_t  # (n, m)
        den = w.astype(np.float32) @ self._g2_t
        score = num * np.abs(num) / den
        m = score.shape[1]
        best = np.argmax(score, axis=1)
        rows = np.arange(len(v))
        s0 = score[rows, best]
        sm = score[rows, best - 1]  # index -1 wraps to the last angle: the table is circular
        sp = score[rows, (best + 1) % m]
        # vertex of the parabola through the three (the curvature is <= 0 at a maximum)
        frac = np.clip(0.5 * (sm - sp) / np.minimum(sm - 2.0 * s0 + sp, -1e-30), -0.5, 0.5)
        angle = (best + frac.astype(float)) * self._angle_step_rad
        u2 = num[rows, best] / den[rows, best]
        speed = np.sqrt(np.clip(u2.astype(float), self._min_speed_m_s**2, self._max_speed_m_s**2))
        return speed, angle

    def _model(self, speed: np.ndarray, angle: np.ndarray, with_jacobian: bool):
        """Volts (n, 5) at (speed, angle), and their derivatives in speed and in angle (None if not asked)."""
        alpha = angle[:, None] - self._phi
        c = np.cos(alpha)
        c2 = c * c
        t = np.tanh(c * (1.0 / LEE_SHARPNESS))
        w_k2 = self._w1 * t + (self._w0 - self._k2)
        g = w_k2 * c2 + self._k2  # w c^2 + k^2 (1 - c^2)
        bp = self._b * np.exp(self._half_n * np.log(g * (speed * speed)[:, None]))  # B * U_eff^n
        e = np.sqrt(bp + self._a)
        if not with_jacobian:
            return e, None, None
        nbp_2e = self._n * bp / (2.0 * e)
        de_du = nbp_2e / speed[:, None]
        dg = (self._dw * (1.0 - t * t) * c + 2.0 * w_k2) * c  # dg/dc
        de_dtheta = (-0.5 * nbp_2e / g) * dg * np.sin(alpha)  # dc/dtheta = -sin(alpha)
        return e, de_du, de_dtheta

    def predict(self, volts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        v = np.asarray(volts, dtype=float)
        if v.ndim != 2 or v.shape[1] != N_ELEMENTS:
            raise ValueError(f"PhysicalInversion.predict: volts shape must be (n, 5), got {v.shape}")
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            speed, angle = self._initial_guess(v)
            ones = self._ones  # row sums as products with ones: faster than .sum(1) or einsum here
            e, ju, jt = self._model(speed, angle, with_jacobian=True)
            r = v - e
            rr = (r * r) @ ones
            for _ in range(self.gauss_newton_steps):
                a11, a12, a22 = (ju * ju) @ ones, (ju * jt) @ ones, (jt * jt) @ ones
                b1, b2 = (ju * r) @ ones, (jt * r) @ ones
                det = a11 * a22 * (1.0 + 1e-9) - a12 * a12
                du = np.clip((a22 * b1 - a12 * b2) / det, -0.5 * speed, speed)
                dt = np.clip((a11 * b2 - a12 * b1) / det, -0.2, 0.2)
                speed = np.clip(speed + du, self._min_speed_m_s, self._max_speed_m_s)
                angle = angle + dt
                # the residual the linearized model predicts after the step (exact to second order)
                rr = np.maximum(rr - (du * b1 + dt * b2), 0.0)
                if _ < self.gauss_newton_steps - 1:
                    e, ju, jt = self._model(speed, angle, with_jacobian=True)
                    r = v - e
                    rr = (r * r) @ ones
            residual = np.sqrt(rr / N_ELEMENTS)
            angle = np.mod(angle, 2 * math.pi)
        bad = ~np.isfinite(v).all(axis=1)
        if bad.any():
            speed[bad] = np.nan
            angle[bad] = np.nan
            residual[bad] = np.nan
        return speed, angle, residual
