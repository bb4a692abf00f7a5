"""The C accelerator of the sensor networks' control-loop path against its numpy reference.

``SensorModel.world_block_stats`` runs ``flowdrone_app.sensing._mast_net`` where it is built and numpy
otherwise; both must give the same block statistics (to float32 precision) and the same verdict
(None: the full path) on every block: in range, out of range, NaN, degenerate, longer than the window,
any memory layout, both instruction-set passes, both input feature sets.
"""

import math
import pickle
import shutil
import sysconfig

import numpy as np
import pytest

from flowdrone_app.backends.daq import DaqBlock
from flowdrone_app.core.frames import quat_from_euler
from flowdrone_app.core.types import VehicleState
from flowdrone_app.sensing import sensor_kernel
from flowdrone_app.sensing.estimator import WindEstimator
from flowdrone_app.sensing.mast_model import element_volts
from flowdrone_app.sensing.physical import PhysicalInversion
from flowdrone_app.sensing.sensor_card import DEFAULT_MODEL_DIR
from flowdrone_app.sensing.sensor_model import BlockStats, SensorModel
from flowdrone_app.sensor_training import TrainingRecipe, train_sensor_model
from sim.mast import SyntheticMast
from sim.tunnel import TunnelGrid, grid_sweep, random_sweep

kernel = sensor_kernel._mast_net
needs_kernel = pytest.mark.skipif(kernel is None, reason="the C kernel is not built here (no C compiler)")
AFFINE = (0.93, -0.21, 0.4, 0.2, 0.95, -0.3)  # a tilted, yawed MAST on a moving vehicle


def test_the_kernel_is_built_where_a_compiler_is():
    """setup.py builds it as part of the install; where a compiler exists, a missing kernel is a broken
    build (numpy would still fly, 5x slower per tick), not a choice."""
    if not (shutil.which(sysconfig.get_config_var("CC").split()[0]) or shutil.which("cc")):
        pytest.skip("no C compiler on this machine: the numpy path is the one that runs")
    assert kernel is not None, "flowdrone_app.sensing._mast_net is not built: reinstall (pip install -e .)"
    assert SensorModel.load().kernel.startswith("c")
    assert SensorModel.load(kernel=False).kernel == "numpy"


@pytest.fixture(scope="module")
def shipped():
    return SensorModel.load(DEFAULT_MODEL_DIR), SensorModel.load(DEFAULT_MODEL_DIR, kernel=False)


@pytest.fixture(scope="module")
def sweep():
    return random_sweep(np.random.default_rng(21), n_points=200, samples_per_point=5)


@pytest.fixture(scope="module")
def volts_only():
    """A model on the plain voltages (no squares): the kernel's other feature layout."""
    grid = TunnelGrid(speeds_m_s=(1.3, 3.0, 5.0), angles_deg=tuple(range(0, 360, 20)), samples_per_point=4)
    data = grid_sweep(np.random.default_rng(0), grid=grid)
    model, _ = train_sensor_model(data, seed=0, recipe=TrainingRecipe(epochs=30, features="volts"))
    return model, SensorModel(model.weights, model.card, kernel=False), data


def _passes(model):
    """(name, stats function) of every implementation of model's world_block_stats."""
    impls = [("numpy", SensorModel(model.weights, model.card, kernel=False).world_block_stats)]
    if kernel is not None:
        for portable in (False, True):
            net = kernel.prepare(
                model._w0, model._w1, model._w2_air, model._rows[0], model._squares, portable
            )
            impls.append((kernel.isa(net), lambda v, aff, w, net=net: kernel.block_stats(net, v, *aff, w)))
    return impls


def _assert_same(a, b):
    assert (a is None) == (b is None), (a, b)
    if a is not None:
        assert a[0] == b[0]  # samples
        assert np.allclose(a[1:], b[1:], rtol=2e-5, atol=2e-5 * a[0]), (a, b)


@pytest.mark.parametrize("n", [1, 7, 25, 32, 33, 64, 150])
def test_every_pass_equals_numpy_on_in_range_blocks(shipped, sweep, n):
    model, _ = shipped
    rng = np.random.default_rng(n)
    impls = _passes(model)
    for _ in range(5):
        volts = sweep.volts[rng.choice(len(sweep.volts), n)]
        ref = impls[0][1](volts, AFFINE, 100)
        assert ref is not None and ref[0] == min(n, 100)
        for _name, f in impls[1:]:
            _assert_same(f(volts, AFFINE, 100), ref)


def test_the_statistics_are_those_of_the_mapped_air(shipped, sweep):
    """Against predict (speed, angle -> air -> affine map), independently of both implementations."""
    model, _ = shipped
    volts = sweep.volts[:150]
    speed, angle, in_range = model.predict(volts)
    assert in_range.all()
    ax, ay = speed * np.cos(angle), speed * np.sin(angle)
    r00, r01, c0, r10, r11, c1 = AFFINE
    wx, wy = (r00 * ax + r01 * ay + c0)[-100:], (r10 * ax + r11 * ay + c1)[-100:]
    for m in shipped:  # the kernel (where built) and numpy
        stats = m.world_block_stats(volts, AFFINE, 100)
        assert type(stats) is BlockStats
        assert stats.samples == 100
        assert stats.top_m_s == pytest.approx(np.hypot(wx, wy).max(), abs=5e-4)
        assert (stats.sum_x_m_s, stats.sum_y_m_s) == pytest.approx((wx.sum(), wy.sum()), abs=2e-2)
        assert (stats.newest_x_m_s, stats.newest_y_m_s) == pytest.approx((wx[-1], wy[-1]), abs=5e-4)


def test_the_plain_voltage_features_pass_too(volts_only):
    model, _, data = volts_only
    impls = _passes(model)
    volts = data.volts[::3][:40]
    ref = impls[0][1](volts, AFFINE, 100)
    assert ref is not None
    for _name, f in impls[1:]:
        _assert_same(f(volts, AFFINE, 100), ref)


def test_blocks_for_the_full_path_are_none_in_every_pass(shipped, sweep):
    """Out of range, NaN, inf, empty: None (the caller then gives the reasons, the physical fallback)."""
    model, _ = shipped
    good = sweep.volts[:25].copy()
    storm = element_volts(SyntheticMast.unit_params(1), np.array([9.0]), np.radians([40.0]))
    cases = {"9 m/s (above the training range)": np.vstack([good[:24], storm]), "empty": good[:0]}
    for what, value in (("NaN", math.nan), ("inf", math.inf), ("saturated", 10.0)):
        bad = good.copy()
        bad[17, 3] = value
        cases[what] = bad
    for name, f in _passes(model):
        assert f(good, AFFINE, 100) is not None, name
        for what, volts in cases.items():
            assert f(volts, AFFINE, 100) is None, (name, what)


def test_a_degenerate_direction_is_none_in_every_pass(shipped, sweep):
    """An angle network that answers (0, 0) has no direction: not a silent zero or an inf."""
    model, _ = shipped
    w = dict(model.weights)
    w["angle_w2"] = np.zeros_like(w["angle_w2"])
    w["angle_b2"] = np.zeros_like(w["angle_b2"])
    dead = SensorModel(w, model.card)
    for name, f in _passes(dead):
        assert f(sweep.volts[:25], AFFINE, 100) is None, name


def test_any_memory_layout_and_dtype(shipped, sweep):
    model, numpy_model = shipped
    rows = np.hstack([np.zeros((60, 2)), sweep.volts[:60]])  # a recording's rows: volts are columns 2-6
    ref = numpy_model.world_block_stats(np.ascontiguousarray(rows[:, 2:]), AFFINE, 100)
    _assert_same(model.world_block_stats(rows[:, 2:], AFFINE, 100), ref)  # strided view
    _assert_same(model.world_block_stats(np.asfortranarray(rows[:, 2:]), AFFINE, 100), ref)
    _assert_same(model.world_block_stats(rows[:, 2:].astype(np.float32), AFFINE, 100), ref)  # numpy path
    with pytest.raises(ValueError):
        model.world_block_stats(sweep.volts[:25, :4], AFFINE, 100)


def test_a_model_travels_to_another_process_with_its_kernel(shipped, sweep):
    """Campaign workers and thread pools may get models by pickling: the C network is rebuilt there."""
    model, numpy_model = shipped
    for m in (model, numpy_model):
        copy = pickle.loads(pickle.dumps(m))
        assert copy.kernel == m.kernel
        _assert_same(
            copy.world_block_stats(sweep.volts[:25], AFFINE, 100),
            m.world_block_stats(sweep.volts[:25], AFFINE, 100),
        )


@needs_kernel
def test_kernel_arguments_are_checked(shipped, sweep):
    model, _ = shipped
    net = model._net
    with pytest.raises(TypeError, match="9 arguments"):
        kernel.block_stats(net, sweep.volts[:25])
    with pytest.raises(ValueError, match="window"):
        kernel.block_stats(net, sweep.volts[:25], *AFFINE, 0)
    with pytest.raises(ValueError, match="volts"):
        kernel.block_stats(net, sweep.volts[:25].astype(np.float32), *AFFINE, 100)
    with pytest.raises(TypeError):
        kernel.block_stats(net, sweep.volts[:25], *AFFINE[:5], "a", 100)
    with pytest.raises(ValueError, match="inconsistent layer shapes"):
        kernel.prepare(
            model._w0, np.ascontiguousarray(model._w1[:, :-1]), model._w2_air, model._rows[0], True
        )
    with pytest.raises(ValueError, match="float32"):
        kernel.prepare(model._w0.astype(np.float64), model._w1, model._w2_air, model._rows[0], True)


def test_the_estimator_gives_the_same_estimates_with_either_implementation(shipped):
    """A manoeuvring vehicle in a turning gust, a storm spell (the physical fallback) included."""
    model, numpy_model = shipped
    physical = PhysicalInversion(model.physical_params)
    mast = SyntheticMast.unit(np.random.default_rng(4))
    estimators = [WindEstimator("sensor", m, physical) for m in (model, numpy_model)]
    results = [[], []]
    for seq in range(120):
        t = (seq + 1) * 0.025
        speed = 9.0 if 40 <= seq < 50 else 3.0 + math.sin(t)  # beyond the network for a quarter second
        air = np.array([speed * math.cos(0.7 * t), speed * math.sin(0.7 * t), 0.0])
        state = VehicleState(
            t,
            np.zeros(3),
            np.array([0.3 * math.sin(t), 0.2, 0.0]),
            quat_from_euler(0.05 * math.sin(3 * t), -0.04, 0.2 * t),
            np.array([0.1, -0.2, 0.05]),
        )
        volts = mast.sample(np.tile(air, (25, 1)))
        block = DaqBlock(seq, t - 0.025 + np.arange(1, 26) / 1000.0, volts)
        for est, out in zip(estimators, results, strict=True):
            out.append(est.update(block, state))
    for a, b in zip(*results, strict=True):
        assert (a.valid, a.source) == (b.valid, b.source)
        if a.valid:
            assert np.allclose(a.wind_enu_m_s, b.wind_enu_m_s, atol=1e-4)
            assert np.allclose(a.air_rel_flu_m_s, b.air_rel_flu_m_s, atol=1e-4)
            assert np.allclose(a.raw_wind_enu_m_s, b.raw_wind_enu_m_s, atol=1e-4)
            assert np.allclose(a.history_enu_m_s, b.history_enu_m_s, atol=1e-4)
    sources = {e.source for e in results[0]}
    assert "sensor" in sources and "sensor-physical" in sources  # both paths were taken
