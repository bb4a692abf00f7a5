"""The simulator's C kernels (``sim/_sim_kernel.c``) against their Python / numpy originals.

The physics step's arithmetic must be the Python loop's bit for bit (same operations, same order, no
fused multiply-add), through saturation, turbulence, drag changes and resets. The synthetic MAST uses
libm's transcendental functions where numpy uses its own: the voltages may differ by one ADC count where
a value lies on a count boundary, the static response by rounding; both are bounded here. And a whole
flight flies the same either way.
"""

import asyncio
import shutil
import sysconfig
from pathlib import Path

import numpy as np
import pytest

from flowdrone_app.app import FlightRequest, fly
from flowdrone_app.config import load_config
from flowdrone_app.core.types import VehicleState
from flowdrone_app.runtime.flight_log import read_log
from sim import sim_kernel
from sim.build import build_quadrotor
from sim.mast import ADC_BITS, ADC_RANGE_V, MastNoise, SyntheticMast
from sim.px4_onboard import OnboardCommand
from sim.wind import ConstantWind, NoWind, StepGust, Turbulence

needs_kernel = pytest.mark.skipif(not sim_kernel.available(), reason="the C kernel is not built here")
LSB_V = 2 * ADC_RANGE_V / 2**ADC_BITS


def test_the_kernel_is_built_where_a_compiler_is():
    if not (shutil.which(sysconfig.get_config_var("CC").split()[0]) or shutil.which("cc")):
        pytest.skip("no C compiler on this machine: the Python paths are the ones that run")
    assert sim_kernel.available(), "sim._sim_kernel is not built: reinstall (pip install -e .)"


@pytest.fixture(scope="module")
def cfg():
    return load_config()


def _gust(seed: int = 3) -> StepGust:
    rng = np.random.default_rng(seed)
    return StepGust(
        start_s=0.5,
        base_m_s=0.0,
        top_m_s=9.0,
        slope_m_s2=8.0,
        direction_deg=37.0,
        turbulence=Turbulence.sample(rng, 1.0, 0.5, 20.0),
    )


def _fly_physics(cfg, kernel: bool, wind, n_ticks: int = 300, drag_scales=(1.0,)):
    """Random setpoints, some violent enough to saturate the mixer; every value of the state after each
    tick (the onboard objects' too)."""
    with build_quadrotor(cfg, wind) as sim:
        if not kernel:
            sim._kernel_module = None
        nominal = sim.drag
        rng = np.random.default_rng(7)
        out = []
        for k in range(n_ticks):
            if nominal is not None:  # the Gymnasium env rescales the drag between episodes
                sim.drag = nominal.scaled(drag_scales[k * len(drag_scales) // n_ticks])
            violent = k % 50 < 10
            rate = tuple(rng.normal(0.0, 3.0 if violent else 0.3, 3).tolist())
            thrust = float(rng.uniform(0.0, 1.0)) if k % 40 < 5 else 0.45
            sim.set_command(OnboardCommand(rate, thrust))
            sim.step(6)
            st = sim.state()
            rc = sim.onboard.rate_controller
            out.append(
                (
                    st.pos_enu_m.tolist(),
                    st.vel_enu_m_s.tolist(),
                    st.quat_enu_flu.tolist(),
                    st.rate_flu_rad_s.tolist(),
                    sim.omega_rad_s.tolist(),
                    list(rc.integral),
                    rc._rate_prev,
                    list(rc._rate_dot),
                    rc.saturation_positive,
                    rc.saturation_negative,
                    sim.onboard.unallocated_torque,
                    sim.t_s,
                )
            )
        return out, sim.kernel


@needs_kernel
@pytest.mark.parametrize("wind", ["gust", "calm", "constant"])
def test_physics_step_is_the_python_step_bit_for_bit(cfg, wind):
    """A StepGust is evaluated in the kernel; any other wind through its ``velocity_xyz``."""
    profile = {"gust": _gust(), "calm": NoWind(), "constant": ConstantWind((3.0, -1.5, 0.2))}[wind]
    c, kind_c = _fly_physics(cfg, True, profile, drag_scales=(1.0, 0.6, 1.4))
    py, kind_py = _fly_physics(cfg, False, profile, drag_scales=(1.0, 0.6, 1.4))
    assert (kind_c, kind_py) == ("c", "python")
    saturated = sum(1 for row in py if any(row[8]) or any(row[9]))
    assert saturated > 20, "the scenario must drive the allocator into saturation"
    for k, (a, b) in enumerate(zip(c, py, strict=True)):
        assert a == b, f"tick {k}: the kernel's state differs from the Python step's"


@needs_kernel
def test_physics_step_without_drag(cfg):
    with build_quadrotor(cfg, _gust()) as a, build_quadrotor(cfg, _gust()) as b:
        b._kernel_module = None
        a.drag = b.drag = None
        for sim in (a, b):
            sim.set_command(OnboardCommand((0.5, -0.2, 0.1), 0.6))
            sim.step(240)
        assert a.state().pos_enu_m.tolist() == b.state().pos_enu_m.tolist()
        assert a.omega_rad_s.tolist() == b.omega_rad_s.tolist()


@needs_kernel
def test_physics_kernel_state_survives_reset_and_python_steps(cfg):
    """The Python objects stay the state's owners: a reset, or a Python step between kernel steps, sees
    what the kernel left, and the kernel sees what they hold."""
    with build_quadrotor(cfg, _gust()) as mixed, build_quadrotor(cfg, _gust()) as ref:
        ref._kernel_module = None
        kernel_module = mixed._kernel_module
        for k in range(60):
            mixed._kernel_module = kernel_module if k % 2 else None
            for sim in (mixed, ref):
                if k == 30:
                    sim.reset(pos_enu_m=np.array([1.0, 2.0, 3.0]), t_s=sim.t_s)
                sim.set_command(OnboardCommand((2.0 * (-1) ** k, 0.3, -0.4), 0.8 if k % 7 else 0.05))
                sim.step(6)
            assert mixed.state().pos_enu_m.tolist() == ref.state().pos_enu_m.tolist()
            assert mixed.onboard.rate_controller.integral == ref.onboard.rate_controller.integral


class _BrokenWind(NoWind):
    def velocity_xyz(self, t_s: float) -> tuple[float, float, float]:
        raise RuntimeError("anemometer on fire")


@needs_kernel
def test_physics_kernel_errors_reach_the_caller(cfg):
    with build_quadrotor(cfg, _BrokenWind()) as sim:
        with pytest.raises(RuntimeError, match="anemometer on fire"):
            sim.step(6)
    sim = build_quadrotor(cfg, NoWind())
    sim.close()  # pybullet's client is gone: pybullet's own error, not a crash
    sim._closed = False
    with pytest.raises(Exception, match=r"physics server|Not connected"):
        sim.step(1)
    sim._closed = True


@needs_kernel
def test_disabled_builds_the_python_paths(cfg):
    with sim_kernel.disabled():
        sim = build_quadrotor(cfg, NoWind())
        mast = SyntheticMast.unit(np.random.default_rng(0))
    with sim:
        assert sim.kernel == "python"
    assert mast.kernel == "numpy"
    with build_quadrotor(cfg, NoWind()) as sim:
        assert sim.kernel == "c"
    assert SyntheticMast.unit(np.random.default_rng(0)).kernel == "c"


def _air(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    air = rng.normal(0.0, 4.0, (n, 3))
    air[::7, 2] *= 0.1
    air[::11] = 0.0  # still air
    air[::13, :2] *= 1e5  # far beyond any wind: the bridge's voltage is pinned at the ADC's rail
    return air


@needs_kernel
@pytest.mark.parametrize(
    "noise",
    [MastNoise(), MastNoise(noise_v=0.0, drift_v=0.0), MastNoise(drift_v=0.0), MastNoise(noise_v=0.0)],
)
def test_mast_voltages_match_numpy(noise):
    air = _air(10_000)
    c = SyntheticMast.unit(np.random.default_rng(5), noise=noise)
    ref = SyntheticMast.unit(np.random.default_rng(5), noise=noise, kernel=False)
    blocks = [25, 24, 26, 1, 25, 0, 25]  # the DAQ's block lengths, an empty one too
    i, vc, vr = 0, [], []
    while i < len(air):
        n = blocks[len(vc) % len(blocks)]
        vc.append(c.sample(air[i : i + n]))
        vr.append(ref.sample(air[i : i + n]))
        i += n
    a, b = np.concatenate(vc), np.concatenate(vr)
    assert a.shape == b.shape == (len(air), 5)
    diff = np.abs(a - b)
    assert diff.max() <= LSB_V * 1.0001, "at most one ADC count apart"
    assert np.count_nonzero(diff) <= 0.001 * diff.size, "a count apart only on a count's boundary"
    # the filter's history holds the static response: equal to rounding
    np.testing.assert_allclose(c.history, ref.history, rtol=1e-13, atol=0.0)
    assert (a.max(), a.min()) == (b.max(), b.min())
    assert a.max() == pytest.approx(ADC_RANGE_V - LSB_V), "the scenario reaches the upper rail"
    # the generator is drawn alike: the next draw of both is the same; the drift is the same, bit for bit
    assert c._rng.random() == ref._rng.random()
    assert list(c._drift) == list(ref._drift)


@needs_kernel
def test_mast_edge_inputs_match_numpy():
    c = SyntheticMast.unit(np.random.default_rng(1))
    ref = SyntheticMast.unit(np.random.default_rng(1), kernel=False)
    for air in (
        np.array([1.0, 2.0, 0.5]),  # one sample as a 3-vector
        np.zeros((0, 3)),
        np.array([[np.nan, 1.0, 0.0], [1.0, np.inf, 0.0], [3.0, 0.0, 0.0]]),
        np.asfortranarray(_air(25, seed=4)),  # any memory layout
        _air(50, seed=5)[::2],
    ):
        a, b = c.sample(air), ref.sample(air)
        assert a.shape == b.shape
        np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
        assert np.nanmax(np.abs(a - b), initial=0.0) <= LSB_V * 1.0001


@needs_kernel
def test_gust_in_the_physics_kernel_is_velocity_xyz_bit_for_bit():
    rng = np.random.default_rng(9)
    k = sim_kernel.module().Onboard(
        (1, 1, 1), (0, 0, 0), (0, 0, 0), (1, 1, 1), 30.0, 7.0, 1e-5, 1e-7, 1000.0, 100.0, 0.1,
        (0.1, -0.1, 0.1, -0.1), (0.1, -0.1, -0.1, 0.1), (1, 1, -1, -1), (0.04, 1e-4),
    )  # fmt: skip
    times = np.concatenate([rng.uniform(-1.0, 40.0, 20_000), np.arange(0, 3100) * 0.01, [0.0, -0.0]])
    for turbulence in (None, Turbulence.sample(rng, 0.9, 0.5, 30.0)):
        for top, base in ((6.0, 1.5), (0.0, 0.0), (3.0, 4.0)):  # a gust, none, a lull
            gust = StepGust(
                start_s=5.0, base_m_s=base, top_m_s=top, slope_m_s2=5.0, direction_deg=-71.0,
                dip_start_after_high_s=3.0, dip_depth_m_s=2.5, dip_duration_s=0.8, end_s=25.0,
                turbulence=turbulence,
            )  # fmt: skip
            k.set_gust(gust.kernel_spec())
            for t in times.tolist():
                assert k.wind(t) == gust.velocity_xyz(t), t
    k.set_gust(None)
    with pytest.raises(RuntimeError):
        k.wind(1.0)


@needs_kernel
def test_mast_rejects_wrong_arrays():
    k = sim_kernel.module()
    mast = k.Mast(np.ones((7, 5)), [0.5, 0.3, 0.2], LSB_V, ADC_RANGE_V)
    assert mast.history is None
    out, air, z = np.empty((3, 5)), np.zeros((3, 3)), np.zeros(20)
    assert mast.volts(out, air, [0.0] * 5, 0.5, 0.001, 0.003, z) == (0.0,) * 5
    assert mast.volts(out, air, [1.0] * 5, 0.5, None, 0.003, z[:15]) == (1.0,) * 5  # no drift: held
    assert len(mast.history) == 2
    for args, name in (
        ((out, np.zeros((3, 2)), [0.0] * 5, 0.5, 0.001, 0.003, z), "air"),
        ((out, air, [0.0] * 5, 0.5, 0.001, 0.003, z[:15]), "z"),  # the drift's five draws missing
        ((out, air, [0.0] * 5, 0.5, None, 0.003, z), "z"),  # five too many
        ((out, air.astype(np.float32), [0.0] * 5, 0.5, 0.001, 0.003, z), "air"),
        ((out, air, [0.0] * 4, 0.5, 0.001, 0.003, z), "drift"),
    ):
        with pytest.raises((ValueError, TypeError), match=name):
            mast.volts(*args)
    with pytest.raises(TypeError):
        mast.volts(out, air, [0.0] * 5, 0.5, 0.001, 0.003)  # an argument short
    with pytest.raises(ValueError, match="consts"):
        k.Mast(np.ones((6, 5)), [0.5, 0.3, 0.2], LSB_V, ADC_RANGE_V)


@needs_kernel
@pytest.mark.parametrize("turbulence_m_s", [0.0, 0.8])
def test_gust_wind_at_many_times_is_numpy_bit_for_bit(turbulence_m_s):
    """The DAQ's 25 instants a tick: the kernel's steady-phase wind is numpy's (np.interp's arithmetic)."""
    rng = np.random.default_rng(4)
    gust = StepGust(
        start_s=5.0,
        base_m_s=1.5,
        top_m_s=6.0,
        slope_m_s2=5.0,
        direction_deg=123.0,
        dip_start_after_high_s=3.0,
        dip_depth_m_s=1.0,
        dip_duration_s=0.8,
        end_s=25.0,
        turbulence=Turbulence.sample(rng, turbulence_m_s, 0.5, 30.0),
    )
    blocks = [np.arange(1, 26) / 1000.0 + 0.025 * k for k in range(0, 1300, 7)]  # the DAQ's grid
    blocks += [rng.uniform(-1.0, 35.0, 25) for _ in range(200)]  # anywhere, unsorted, past both ends
    blocks += [
        np.arange(1000, 1025) * 0.01,  # on the turbulence's grid points (High)
        np.array([25.0, 29.99, 30.0, 30.005, 30.01, 30.02, 34.0]),  # Low again, up to and past the grid
        np.array([-0.5, -0.01, 0.0, 0.005]),  # Low, before the grid
        np.array([30.0]),
        np.array([12.0, np.nan]),
    ]
    steady = sum(gust._steady_speed(t) is not None for t in blocks)
    assert steady > 150, "most blocks take the kernel's steady path"
    for t in blocks:
        a = gust.velocities_enu_m_s(t)
        with sim_kernel.disabled():
            b = gust.velocities_enu_m_s(t)
        np.testing.assert_array_equal(a, b, err_msg=str(t[:3]))


def _state(t_s: float, rng: np.random.Generator) -> VehicleState:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return VehicleState(
        t_s=t_s,
        pos_enu_m=rng.normal(size=3),
        vel_enu_m_s=rng.normal(0.0, 2.0, 3),
        quat_enu_flu=q,
        rate_flu_rad_s=rng.normal(0.0, 1.0, 3),
    )


@needs_kernel
def test_relative_air_matches_numpy(cfg):
    from sim.backend import SimVehicle
    from sim.daq import SimDaq
    from flowdrone_app.runtime.clock import VirtualClock

    vehicle = SimVehicle(cfg, VirtualClock(), _gust(), np.zeros(3))
    c = SimDaq(vehicle, np.random.default_rng(0))
    ref = SimDaq(vehicle, np.random.default_rng(0), kernel=False)
    rng = np.random.default_rng(2)
    for k in range(50):
        prev, now = _state(0.025 * k, rng), _state(0.025 * (k + 1), rng)
        t = np.arange(1, 26) / 1000.0 + prev.t_s
        wind = vehicle.wind.velocities_enu_m_s(t)
        np.testing.assert_allclose(
            c._relative_air(prev, now, t, wind), ref._relative_air(prev, now, t, wind), rtol=0, atol=1e-12
        )
    same = _state(1.0, rng)  # no time between the states: the end state throughout
    t = np.array([1.0])
    np.testing.assert_allclose(
        c._relative_air(same, same, t, np.zeros((1, 3))), ref._relative_air(same, same, t, np.zeros((1, 3)))
    )


def _flight(cfg, tmp_path, wind_source: str, kernel: bool) -> dict:
    req = FlightRequest(controller="wind-aware", seed=1, log_dir=tmp_path, wind_source=wind_source)
    if kernel:
        res = asyncio.run(fly(req, cfg))
    else:
        with sim_kernel.disabled():
            res = asyncio.run(fly(req, cfg))
    return read_log(Path(res.log_path))


@needs_kernel
def test_a_flight_flies_the_same_with_and_without_the_kernel(cfg, tmp_path):
    """With the simulator's true wind the MAST does not steer, and the physics is bit-identical; with
    the sensor's wind a count's difference could at most nudge the estimate (on this project's machines
    the voltages came out identical too, see docs/BENCHMARKS.md)."""
    a = _flight(cfg, tmp_path / "c", "truth", True)
    b = _flight(cfg, tmp_path / "py", "truth", False)
    for col in ("pos_enu_x_m", "pos_enu_y_m", "pos_enu_z_m", "rate_flu_x_rad_s", "cmd_thrust_n"):
        np.testing.assert_array_equal(a[col], b[col], err_msg=col)
    a = _flight(cfg, tmp_path / "c2", "sensor", True)
    b = _flight(cfg, tmp_path / "py2", "sensor", False)
    for col in ("pos_enu_x_m", "pos_enu_y_m", "pos_enu_z_m"):
        np.testing.assert_allclose(a[col], b[col], rtol=0, atol=1e-3, err_msg=col)
    np.testing.assert_allclose(a["wind_est_enu_x_m_s"], b["wind_est_enu_x_m_s"], rtol=0, atol=0.05)
