"""The simulated Pixhawk (``sim.px4_onboard`` and its batched twin) against PX4 v1.15: issue 12, items 3-5.

Sources (/work/shared/reference/px4-v1.15/src, read-only):
* ``modules/control_allocator/ActuatorEffectiveness/ActuatorEffectivenessRotors.cpp``,
  ``computeEffectivenessMatrix``: per rotor, thrust = ct * axis, moment = ct * (position x axis) -
  ct * km * axis, axis (0, 0, -1) FRD;
* ``modules/control_allocator/ControlAllocator.cpp``: ``update_effectiveness_matrix_if_needed`` (motors
  in [0, 1], rows with every entry <= 0.05 zeroed), ``Run`` (allocate, then ``clipActuatorSetpoint``),
  ``publish_control_allocator_status`` (unallocated = setpoint - ``getAllocatedControl``; achieved when
  its norm^2 < 1e-6);
* ``ControlAllocation/ControlAllocationPseudoInverse.cpp``: ``updatePseudoInverse``,
  ``updateControlAllocationMatrixScale``, ``normalizeControlAllocationMatrix``;
* ``ControlAllocation/ControlAllocationSequentialDesaturation.cpp``: ``mixAirmodeDisabled``,
  ``mixYaw``, ``desaturateActuators``, ``computeDesaturationGain``;
* ``modules/mc_rate_control/MulticopterRateControl.cpp``, ``Run``: saturation flags from the
  unallocated torque, no clamp of the torque setpoint (only with MC_BAT_SCALE_EN), 0 for non-finite;
* ``lib/rate_control/rate_control.cpp``: ``update``, ``updateIntegral`` (per axis, per direction).

The reference below is written from those files directly and independently of the port: numpy float64,
a real pseudo-inverse of the X500 V2's effectiveness matrix (airframe 4019_x500_v2: rotors at
(+-0.25, +-0.25) m, CA_ROTORn_KM +0.05 for rotors 0 and 1, -0.05 for 2 and 3, CA_ROTORn_CT 6.5), PX4's
normalization and the sequential desaturation as loops over the actuators.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.px4_onboard_batched import allocate_rows, mix_rows, saturation_flags_rows
from sim.quadrotor_batched import build_batched_quadrotor
from sim.build import build_quadrotor
from sim.px4_onboard import (
    MIX_FACTORS,
    MOTOR_POSITIONS_FRD_UNIT,
    MOTOR_SPIN_CCW,
    OnboardCommand,
    Px4Onboard,
    RateController,
    RateGains,
    allocate,
    mix,
    saturation_flags,
)

FLT_EPSILON = float(np.finfo(np.float32).eps)
SQRT_HALF = math.sqrt(0.5)

# Holybro X500 V2 (ROMFS/px4fmu_common/init.d/airframes/4019_x500_v2), rotor i = motor i + 1
X500_PX = (0.25, -0.25, 0.25, -0.25)
X500_PY = (0.25, -0.25, -0.25, 0.25)
X500_KM = (0.05, 0.05, -0.05, -0.05)
CA_ROTOR_CT = 6.5


# --- the reference: PX4's allocation, written out -------------------------------------------------
def px4_effectiveness(px, py, km, ct=CA_ROTOR_CT) -> np.ndarray:
    """ActuatorEffectivenessRotors::computeEffectivenessMatrix, rows (Mx, My, Mz, Fx, Fy, Fz) FRD."""
    eff = np.zeros((6, len(px)))
    axis = np.array([0.0, 0.0, -1.0])
    for i in range(len(px)):
        position = np.array([px[i], py[i], 0.0])
        eff[:3, i] = ct * np.cross(position, axis) - ct * km[i] * axis
        eff[3:, i] = ct * axis
    weak = np.all(np.abs(eff) <= 0.05, axis=1)  # ControlAllocator: rows with marginal authority -> 0
    eff[weak] = 0.0
    return eff


def px4_normalized_mix(eff: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """updatePseudoInverse: geninv, updateControlAllocationMatrixScale, normalizeControlAllocationMatrix.

    Returns (normalized mix (actuators x 6), the scale per axis)."""
    mix_ = np.linalg.pinv(eff)
    n_act = mix_.shape[0]
    scale = np.ones(6)
    n_roll = np.count_nonzero(np.abs(mix_[:, 0]) > 1e-3)
    n_pitch = np.count_nonzero(np.abs(mix_[:, 1]) > 1e-3)
    roll_scale = math.sqrt(np.sum(mix_[:, 0] ** 2) / (n_roll / 2.0)) if n_roll else 1.0
    pitch_scale = math.sqrt(np.sum(mix_[:, 1] ** 2) / (n_pitch / 2.0)) if n_pitch else 1.0
    scale[0] = scale[1] = max(roll_scale, pitch_scale)
    scale[2] = mix_[:, 2].max()
    scale[5] = 1.0
    for axis in (2, 1, 0):
        norms = np.abs(mix_[:, 3 + axis])
        nonzero = np.count_nonzero(norms > FLT_EPSILON)
        scale[3 + axis] = norms.sum() / nonzero if nonzero else scale[5]
    if scale[0] > FLT_EPSILON:
        mix_[:, 0] /= scale[0]
        mix_[:, 1] /= scale[1]
    if scale[2] > FLT_EPSILON:
        mix_[:, 2] /= scale[2]
    if scale[3] > FLT_EPSILON:
        mix_[:, 3:] /= scale[3:]
    mix_[np.abs(mix_) < 1e-3] = 0.0
    assert mix_.shape == (n_act, 6)
    return mix_, scale


def _gain(d, u, u_min, u_max) -> float:
    """computeDesaturationGain."""
    k_min = k_max = 0.0
    for i in range(len(u)):
        if abs(d[i]) < 0.2:
            continue
        if u[i] < u_min[i]:
            k = (u_min[i] - u[i]) / d[i]
            k_min, k_max = min(k_min, k), max(k_max, k)
        if u[i] > u_max[i]:
            k = (u_max[i] - u[i]) / d[i]
            k_min, k_max = min(k_min, k), max(k_max, k)
    return k_min + k_max


def _desaturate(u, d, u_min, u_max, increase_only=False, log=None, name=""):
    """desaturateActuators (``log`` records which passes moved the actuators, for the coverage check)."""
    g = _gain(d, u, u_min, u_max)
    if increase_only and g < 0.0:
        if log is not None and g != 0.0:
            log.add(name + " refused")
        return u
    u = u + g * d
    g2 = 0.5 * _gain(d, u, u_min, u_max)
    u = u + g2 * d
    if log is not None:
        if g != 0.0:
            log.add(name)
        if g2 != 0.0:
            log.add(name + " second pass")
    return u


class Px4Allocator:
    """ControlAllocationSequentialDesaturation with MC_AIRMODE = 0, then ControlAllocator's clip and
    status, for one geometry."""

    def __init__(self, px=X500_PX, py=X500_PY, km=X500_KM) -> None:
        self.eff = px4_effectiveness(px, py, km)
        self.mix, self.scale = px4_normalized_mix(self.eff)
        n = self.mix.shape[0]
        self.u_min, self.u_max = np.zeros(n), np.ones(n)

    def allocate(self, torque, thrust, log=None):
        """-> (actuators, unallocated torque (3,), unallocated thrust z (FRD: + means less thrust))."""
        c = np.array([torque[0], torque[1], torque[2], 0.0, 0.0, -thrust])
        m = self.mix
        u = m[:, 0] * c[0] + m[:, 1] * c[1] + m[:, 3] * c[3] + m[:, 4] * c[4] + m[:, 5] * c[5]  # no yaw
        lo, hi = self.u_min, self.u_max
        u = _desaturate(u, m[:, 5], lo, hi, increase_only=True, log=log, name="thrust")
        u = _desaturate(u, m[:, 0], lo, hi, log=log, name="roll")
        u = _desaturate(u, m[:, 1], lo, hi, log=log, name="pitch")
        # mixYaw
        u = u + m[:, 2] * c[2]
        yaw_max = hi + (hi - lo) * 0.15
        u = _desaturate(u, m[:, 2], lo, yaw_max, log=log, name="yaw")
        u = _desaturate(u, m[:, 5], lo, hi, increase_only=True, log=log, name="yaw thrust")
        clipped = np.clip(u, lo, hi)
        if log is not None and not np.array_equal(clipped, u):
            log.add("clip")
        allocated = (self.eff @ clipped) * self.scale  # getAllocatedControl (trim 0)
        unallocated = c - allocated
        return clipped, unallocated[:3], unallocated[5]


def px4_flags(unallocated):
    """MulticopterRateControl::Run: control_allocator_status -> setSaturationStatus."""
    pos, neg = [False] * 3, [False] * 3
    if float(np.sum(np.square(unallocated))) >= 1e-6:  # not torque_setpoint_achieved
        for i in range(3):
            if unallocated[i] > FLT_EPSILON:
                pos[i] = True
            elif unallocated[i] < -FLT_EPSILON:
                neg[i] = True
    return tuple(pos), tuple(neg)


@pytest.fixture(scope="module")
def ref() -> Px4Allocator:
    return Px4Allocator()


@pytest.fixture
def gains(cfg) -> RateGains:
    return RateGains.from_params(cfg.sim.rate_loop.model_dump())


# --- geometry and motor order -------------------------------------------------------------------
def test_motor_order_and_geometry_are_the_x500s():
    """Motor i+1 is 4019_x500_v2's rotor i: 1 front-right CCW, 2 rear-left CCW, 3 front-left CW,
    4 rear-right CW."""
    assert np.array_equal(np.sign(MOTOR_POSITIONS_FRD_UNIT[:, 0]), np.sign(X500_PX))
    assert np.array_equal(np.sign(MOTOR_POSITIONS_FRD_UNIT[:, 1]), np.sign(X500_PY))
    assert np.array_equal(MOTOR_SPIN_CCW, np.sign(X500_KM))  # CA_ROTOR_KM > 0: CCW
    # a CCW rotor's reaction torque yaws the body right (+z FRD): moment z = ct * km > 0
    eff = px4_effectiveness(X500_PX, X500_PY, X500_KM)
    assert np.array_equal(np.sign(eff[2]), MOTOR_SPIN_CCW)


# --- item 3: normalization -----------------------------------------------------------------------
@pytest.mark.parametrize(
    ("arm", "km", "ct"),
    [(0.25, 0.05, 6.5), (0.175, 0.016, 6.5), (0.25, 0.05, 3.0)],  # 4019, a smaller frame, another ct
)
def test_item3_px4_normalizes_a_symmetric_quad_x_to_0707_and_1(arm, km, ct):
    """ControlAllocationPseudoInverse: roll/pitch columns sqrt(|col|^2 / (4 / 2)) -> +-1/sqrt(2),
    yaw column / its max -> +-1, thrust by the mean magnitude -> 1, whatever the arm, km and ct."""
    s = np.sign
    px, py = tuple(arm * s(v) for v in X500_PX), tuple(arm * s(v) for v in X500_PY)
    mix_, _ = px4_normalized_mix(px4_effectiveness(px, py, tuple(km * s(v) for v in X500_KM), ct))
    assert np.allclose(np.abs(mix_[:, :2]), SQRT_HALF, atol=1e-12)
    assert np.allclose(np.abs(mix_[:, 2]), 1.0, atol=1e-12)
    assert np.allclose(mix_[:, 5], -1.0, atol=1e-12) and np.all(mix_[:, 3:5] == 0.0)
    assert np.allclose(mix_[:, :3], np.array(MIX_FACTORS), atol=1e-12)  # the port's factors, signs included


def test_item3_golden_unsaturated_mix():
    """ControlAllocationPseudoInverse::allocate: u = mix * c; with the normalized mix of the test above,
    0.2 of roll at half thrust moves each motor by 0.2 / sqrt(2) = 0.1414 (the port moved it by 0.1)."""
    d = 0.2 * SQRT_HALF
    u, un, t = allocate((0.2, 0.0, 0.0), 0.5)  # roll right: left motors (2, 3) up
    assert u == pytest.approx([0.5 - d, 0.5 + d, 0.5 + d, 0.5 - d], abs=1e-15)
    u, _, _ = allocate((0.0, 0.2, 0.0), 0.5)  # pitch up: front motors (1, 3) up
    assert u == pytest.approx([0.5 + d, 0.5 - d, 0.5 + d, 0.5 - d], abs=1e-15)
    u, _, _ = allocate((0.0, 0.0, 0.2), 0.5)  # yaw right: CCW motors (1, 2) up by the full 0.2
    assert u == pytest.approx([0.7, 0.7, 0.3, 0.3], abs=1e-15)
    assert un == (0.0, 0.0, 0.0) and t == 0.0


def test_item3_rate_loop_gain_per_motor(gains):
    """rate_control.cpp update: torque = P * error on the first step (no integral, no D yet); each
    motor then moves by P * error / sqrt(2) on roll and P * error on yaw."""
    onboard = Px4Onboard(gains)
    u = onboard.step(OnboardCommand((0.4, 0.0, 0.0), 0.5), (0.0, 0.0, 0.0), 1 / 240)
    assert u[1] - u[0] == pytest.approx(2 * gains.p[0] * 0.4 * SQRT_HALF, abs=1e-15)
    onboard.reset()
    u = onboard.step(OnboardCommand((0.0, 0.0, 0.4), 0.5), (0.0, 0.0, 0.0), 1 / 240)
    assert u[0] - u[2] == pytest.approx(2 * gains.p[2] * 0.4, abs=1e-15)


# --- item 4: sequential desaturation, MC_AIRMODE = 0 ---------------------------------------------
def test_item4_low_thrust_reduces_roll_and_never_raises_thrust(ref):
    """mixAirmodeDisabled at thrust 0.1 with roll 0.5: u = 0.1 -+ 0.3536 -> motors 1, 4 at -0.2536;
    the thrust pass wants k = -0.2536 < 0 (a raise) and is refused (increase_only); the roll pass's
    k = (0 - (-0.2536)) / (-1/sqrt(2)) = -0.3586 brings them to 0 and the others to 0.2: roll reduced to
    0.1 * sqrt(2) = 0.1414, thrust kept (the port raised the collective to 0.354 instead)."""
    u, un, t = allocate((0.5, 0.0, 0.0), 0.1)
    assert u == pytest.approx([0.0, 0.2, 0.2, 0.0], abs=1e-15)
    assert un == pytest.approx((0.5 - 0.1 * math.sqrt(2.0), 0.0, 0.0), abs=1e-15)
    assert t == pytest.approx(0.0, abs=1e-15)  # thrust achieved: mean command 0.1
    assert np.allclose(ref.allocate((0.5, 0.0, 0.0), 0.1)[0], u, atol=1e-12)


def test_item4_high_thrust_lowers_thrust_for_pitch(ref):
    """Thrust 0.95, pitch 0.5: u = 0.95 +- 0.3536 -> 1.3036 / 0.5964; the thrust pass's k = 0.3036 >= 0
    lowers every motor by it: pitch achieved in full, thrust short by 0.3036."""
    u, un, t = allocate((0.0, 0.5, 0.0), 0.95)
    shift = 0.95 + 0.5 * SQRT_HALF - 1.0
    assert u == pytest.approx([1.0, 1.0 - 2 * 0.5 * SQRT_HALF, 1.0, 1.0 - 2 * 0.5 * SQRT_HALF], abs=1e-15)
    assert un == pytest.approx((0.0, 0.0, 0.0), abs=1e-15) and t == pytest.approx(shift, abs=1e-15)
    assert saturation_flags(un) == ((False,) * 3, (False,) * 3)
    assert np.allclose(ref.allocate((0.0, 0.5, 0.0), 0.95)[0], u, atol=1e-12)


def test_item4_yaw_gets_15_percent_headroom_above_full_thrust(ref):
    """mixYaw at thrust 0.9 with yaw 0.3: u = (1.2, 1.2, 0.6, 0.6); max raised to 1.15, so the yaw pass's
    k = (1.15 - 1.2) / 1 = -0.05 -> (1.15, 1.15, 0.65, 0.65); then thrust lowered by 0.15 ->
    (1, 1, 0.5, 0.5): yaw 0.25 of 0.3 achieved. (The port: yaw cut to the symmetric room, 0.1.)"""
    u, un, t = allocate((0.0, 0.0, 0.3), 0.9)
    assert u == pytest.approx([1.0, 1.0, 0.5, 0.5], abs=1e-15)
    assert un == pytest.approx((0.0, 0.0, 0.05), abs=1e-15) and t == pytest.approx(0.15, abs=1e-15)
    assert np.allclose(ref.allocate((0.0, 0.0, 0.3), 0.9)[0], u, atol=1e-12)


def test_item4_roll_beyond_the_range_is_centred_on_both_limits(ref):
    """Roll 1.5 at thrust 0.5: u = 0.5 -+ 1.0607; thrust pass k_min + k_max = -0.5607 + 0.5607 = 0; roll
    pass: both limits give k = -0.7929 -> (0, 1, 1, 0), roll 1/sqrt(2) achieved of 1.5."""
    u, un, t = allocate((1.5, 0.0, 0.0), 0.5)
    assert u == pytest.approx([0.0, 1.0, 1.0, 0.0], abs=1e-15)
    assert un == pytest.approx((1.5 - SQRT_HALF, 0.0, 0.0), abs=1e-15) and t == pytest.approx(0.0, abs=1e-15)
    assert np.allclose(ref.allocate((1.5, 0.0, 0.0), 0.5)[0], u, atol=1e-12)


def _random_demands(rng, n):
    torque = rng.uniform(-1.0, 1.0, (n, 3)) * rng.choice([0.05, 0.3, 1.0, 2.0], (n, 1))
    thrust = rng.uniform(0.0, 1.0, n)
    thrust[: n // 8] = rng.choice([0.0, 0.02, 0.98, 1.0], n // 8)
    return torque, thrust


def test_item4_agrees_with_the_reference_on_random_demands(ref):
    """400 random demands, every branch of the sequential desaturation taken, to 1e-12 (asked: 1e-5)."""
    rng = np.random.default_rng(12)
    torque, thrust = _random_demands(rng, 400)
    seen: dict[str, int] = {}
    flags_checked = 0
    for tq, th in zip(torque, thrust, strict=True):
        log: set[str] = set()
        u_ref, un_ref, t_ref = ref.allocate(tq, th, log)
        for name in log:
            seen[name] = seen.get(name, 0) + 1
        u, un, t = allocate(tuple(tq), float(th))
        assert np.abs(np.array(u) - u_ref).max() < 1e-12
        assert np.abs(np.array(un) - un_ref).max() < 1e-12
        assert abs(t + t_ref) < 1e-12  # the port reports setpoint - achieved thrust: -(FRD z)
        near = np.abs(np.abs(un_ref) - FLT_EPSILON).min() < 1e-9 or abs(np.sum(un_ref**2) - 1e-6) < 1e-9
        if not near:
            assert saturation_flags(un) == px4_flags(un_ref)
            flags_checked += 1
    for branch in (
        "thrust",  # lowered for roll/pitch
        "thrust refused",  # a raise asked and refused (increase_only)
        "roll",
        "roll second pass",
        "pitch",
        "yaw",  # reduced, 15 % headroom
        "yaw thrust",  # thrust lowered to pay for the yaw headroom
        "clip",
    ):
        assert seen.get(branch, 0) >= 5, (branch, seen)
    assert flags_checked > 380


def test_item4_batched_twin_matches_the_scalar_allocation(ref):
    rng = np.random.default_rng(13)
    torque, thrust = _random_demands(rng, 2000)
    u, un, t = allocate_rows(torque.T, thrust)
    pos, neg = saturation_flags_rows(un)
    for i in range(len(thrust)):
        us, uns, ts = allocate(tuple(torque[i]), float(thrust[i]))
        assert list(u[:, i]) == us  # bit for bit
        assert tuple(un[:, i]) == uns and t[i] == ts  # bit for bit too
        assert (tuple(pos[:, i]), tuple(neg[:, i])) == saturation_flags(uns)
    sat = mix_rows(torque.T, thrust)[1]
    assert np.array_equal(sat, [mix(tuple(torque[i]), float(thrust[i]))[1] for i in range(len(thrust))])
    assert 0.3 < (pos | neg).any(axis=0).mean() < 0.95


# --- item 5: unclamped torque, per-axis per-direction integrator freeze --------------------------
def test_item5_the_torque_setpoint_is_not_clamped(gains):
    """rate_control.cpp update: torque = P e + I - D a, no clamp (MulticopterRateControl clamps only
    under MC_BAT_SCALE_EN): a 10 rad/s roll error gives 0.15 * 10 = 1.5 (the port gave 1.0)."""
    rc = RateController(gains)
    torque = rc.step((10.0, -10.0, 8.0), (0.0, 0.0, 0.0), 1 / 240)
    assert torque == pytest.approx((gains.p[0] * 10.0, -gains.p[1] * 10.0, gains.p[2] * 8.0), abs=1e-15)
    assert abs(torque[0]) > 1.0 and abs(torque[2]) > 1.0


def test_item5_an_unclamped_torque_reaches_the_allocator(ref, gains):
    """Roll 1.5 goes to the allocator as it is: PX4 reports 1.5 - 1/sqrt(2) = 0.7929 unallocated (0.2929
    after the port's clamp to 1). For this geometry with MC_AIRMODE = 0 the motor commands and the flags
    are the same either way (an axis beyond +-1 is saturated anyway): checked over random demands."""
    onboard = Px4Onboard(gains)
    onboard.step(OnboardCommand((10.0, 0.0, 0.0), 0.5), (0.0, 0.0, 0.0), 1 / 240)  # torque 1.5
    assert onboard.unallocated_torque == pytest.approx((1.5 - SQRT_HALF, 0.0, 0.0), abs=1e-12)
    assert np.allclose(ref.allocate((1.5, 0.0, 0.0), 0.5)[1], onboard.unallocated_torque, atol=1e-12)
    rng = np.random.default_rng(5)
    for _ in range(300):
        tq, th = rng.uniform(-3.0, 3.0, 3), rng.uniform(0.0, 1.0)
        u, un, _ = allocate(tuple(tq), th)
        u_clamped, un_clamped, _ = allocate(tuple(np.clip(tq, -1.0, 1.0)), th)
        assert np.abs(np.array(u) - u_clamped).max() < 1e-12
        assert saturation_flags(un) == saturation_flags(un_clamped)


def test_item5_flags_per_axis_and_direction():
    """MulticopterRateControl::Run: positive flag where the unallocated torque > FLT_EPSILON, negative
    where < -FLT_EPSILON, none at all while |unallocated|^2 < 1e-6 (torque_setpoint_achieved)."""
    none = (False, False, False)
    assert saturation_flags(allocate((0.5, 0.0, 0.0), 0.1)[1]) == ((True, False, False), none)
    assert saturation_flags(allocate((-0.5, 0.0, 0.0), 0.1)[1]) == (none, (True, False, False))
    assert saturation_flags(allocate((0.0, -0.5, 0.0), 0.1)[1]) == (none, (False, True, False))
    assert saturation_flags(allocate((0.05, 0.0, 0.3), 0.9)[1]) == ((False, False, True), none)
    # roll 0.0005 beyond what thrust 0.1 allows: unallocated 5e-4, norm^2 2.5e-7 < 1e-6 -> no flags
    _, un, _ = allocate((0.1 * math.sqrt(2.0) + 5e-4, 0.0, 0.0), 0.1)
    assert un[0] == pytest.approx(5e-4, abs=1e-12) and saturation_flags(un) == (none, none)


def test_item5_integrator_freeze_is_per_axis_and_direction(gains):
    """rate_control.cpp updateIntegral: a positive flag clamps that axis's error to <= 0, a negative flag
    to >= 0; the other axes integrate as usual."""
    dt = 1 / 240
    rc = RateController(gains)
    rc.set_saturation_status((True, False, False), (False, True, False))
    rc.step((0.5, 0.5, 0.5), (0.0, 0.0, 0.0), dt)  # roll +: frozen; pitch + and yaw +: integrate
    i_factor = 1.0 - (0.5 / math.radians(400.0)) ** 2
    assert rc.integral[0] == 0.0
    assert rc.integral[1] == pytest.approx(i_factor * gains.i[1] * 0.5 * dt, rel=1e-12)
    assert rc.integral[2] == pytest.approx(i_factor * gains.i[2] * 0.5 * dt, rel=1e-12)
    rc.reset()
    rc.set_saturation_status((True, False, False), (False, True, False))
    rc.step((-0.5, -0.5, -0.5), (0.0, 0.0, 0.0), dt)  # roll -: integrates; pitch -: frozen; yaw -: integrates
    assert rc.integral[0] == pytest.approx(-i_factor * gains.i[0] * 0.5 * dt, rel=1e-12)
    assert rc.integral[1] == 0.0
    assert rc.integral[2] == pytest.approx(-i_factor * gains.i[2] * 0.5 * dt, rel=1e-12)


def test_item5_a_saturating_yaw_demand_freezes_only_positive_yaw(gains):
    """End to end: at thrust 0.9 a 3 rad/s yaw-rate demand saturates positive yaw only (the 0.2 rad/s
    roll demand is allocated in full): after the first step (which has no allocator status yet, as in
    PX4) the yaw integrator stops while the roll integrator keeps integrating; a yaw error of the other
    sign then unwinds yaw at once (the port froze all three axes on one flag)."""
    dt = 1 / 240
    onboard = Px4Onboard(gains)
    rc = onboard.rate_controller
    cmd = OnboardCommand((0.2, 0.0, 3.0), 0.9)
    onboard.step(cmd, (0.0, 0.0, 0.0), dt)
    assert (rc.saturation_positive, rc.saturation_negative) == ((False, False, True), (False,) * 3)
    roll_1, yaw_1 = rc.integral[0], rc.integral[2]
    for _ in range(10):
        onboard.step(cmd, (0.0, 0.0, 0.0), dt)
    assert rc.integral[2] == yaw_1 and rc.integral[0] > roll_1 * 10
    onboard.step(OnboardCommand((0.2, 0.0, 3.0), 0.9), (0.0, 0.0, 3.5), dt)  # yaw error -0.5
    assert rc.integral[2] < yaw_1


def test_item5_batched_rate_loop_matches_the_scalar_one_under_saturation(cfg):
    """A saturating command (low thrust, large roll and yaw rates) through QuadrotorSim (pybullet +
    Px4Onboard) and BatchedQuadSim: the same flags, integrators and rotor speeds."""
    bs = build_batched_quadrotor(cfg, 1)
    with build_quadrotor(cfg) as sim:
        sim.reset(pos_enu_m=np.array([0.0, 0.0, 50.0]))
        bs.reset(pos_enu_m=np.array([0.0, 0.0, 50.0]))
        cmd = OnboardCommand((4.0, -1.0, 3.0), 0.15)
        sim.set_command(cmd)
        bs.set_command(np.array([cmd.rate_frd_rad_s]), np.array([cmd.thrust_norm]))
        frozen = 0
        for _ in range(60):
            sim.step(1)
            bs.step(1)
            rc = sim.onboard.rate_controller
            assert np.abs(np.array(rc.integral) - bs.onboard.integral[:, 0]).max() < 1e-12
            assert tuple(bs.onboard.saturation_positive[:, 0]) == rc.saturation_positive
            assert tuple(bs.onboard.saturation_negative[:, 0]) == rc.saturation_negative
            assert np.abs(sim.omega_rad_s - bs.omega_rotor_rad_s[0]).max() < 1e-7
            frozen += any(rc.saturation_positive) or any(rc.saturation_negative)
        assert frozen > 30
