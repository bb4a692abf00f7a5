"""The in-loop wind estimator: frames, filtering, and every way its input can go wrong."""

import math

import numpy as np
import pytest

from flowdrone_app.backends.daq import DaqBlock
from flowdrone_app.core.frames import quat_from_euler
from flowdrone_app.core.types import VehicleState
from flowdrone_app.sensing.estimator import WindEstimator
from flowdrone_app.sensing.physical import PhysicalInversion
from sim.mast import SyntheticMast


def _state(t=0.025, vel=(0.0, 0.0, 0.0), yaw=0.0, rate=(0.0, 0.0, 0.0)):
    return VehicleState(
        t,
        np.array([0.0, 0.0, 1.0]),
        np.array(vel, float),
        quat_from_euler(0.0, 0.0, yaw),
        np.array(rate, float),
    )


@pytest.fixture(scope="module")
def unit():
    return SyntheticMast.unit(np.random.default_rng(0))


@pytest.fixture
def estimator():
    return WindEstimator("sensor", None, PhysicalInversion(SyntheticMast.unit_params(1)))


def _block(unit, seq, air_body, n=25):
    t = (seq * 25 + np.arange(1, n + 1)) / 1000.0
    return DaqBlock(seq=seq, t_s=t, volts=unit.sample(np.tile(air_body, (n, 1))))


def test_world_wind_from_relative_air_and_vehicle_motion(unit, estimator):
    # vehicle flying North at 2 m/s, nose North (yaw 90 deg), in a 4 m/s wind toward East:
    # relative air in the world = (4, -2); in the body (x North, y West): (-2, -4)
    for seq in range(6):
        est = estimator.update(
            _block(unit, seq, [-2.0, -4.0, 0.0]), _state(0.025 * (seq + 1), (0, 2, 0), math.pi / 2)
        )
    assert est.valid and est.source in ("sensor", "sensor-physical")
    assert est.wind_enu_m_s[:2] == pytest.approx([4.0, 0.0], abs=0.25)
    assert est.air_rel_flu_m_s[:2] == pytest.approx([-2.0, -4.0], abs=0.3)
    assert est.history_enu_m_s.shape == (5, 3)


def test_rotation_at_the_mast_is_removed(unit, estimator):
    # hovering in still air but pitching at 1 rad/s: the MAST 0.15 m up feels -omega x r = (-0.15, 0, 0)
    rate = np.array([0.0, 1.0, 0.0])
    air = -np.cross(rate, [0.0, 0.0, 0.15])
    for seq in range(6):
        est = estimator.update(
            _block(unit, seq, air + np.array([3.0, 0.0, 0.0])), _state(0.025 * (seq + 1), rate=rate)
        )
    assert est.wind_enu_m_s[0] == pytest.approx(3.0, abs=0.2)


@pytest.mark.parametrize(
    ("corrupt", "reason"),
    [
        (
            lambda b: DaqBlock(b.seq, b.t_s, np.where(np.arange(5) == 2, np.nan, b.volts)),
            "non-finite voltage on v3",
        ),
        (
            lambda b: DaqBlock(b.seq, b.t_s, np.where(np.arange(5) == 0, 10.0, b.volts)),
            "saturated channel v1",
        ),
        (lambda b: DaqBlock(b.seq, b.t_s[:0], b.volts[:0]), "dropped block"),
        (lambda b: DaqBlock(b.seq + 3, b.t_s, b.volts), "dropped DAQ block(s): 3 missing"),
        (lambda b: DaqBlock(b.seq, b.t_s, b.volts, overrun=True), "DAQ overrun"),
    ],
)
def test_bad_input_makes_the_estimate_invalid_with_the_reason(unit, estimator, corrupt, reason):
    for seq in range(3):
        assert estimator.update(_block(unit, seq, [3.0, 0.0, 0.0]), _state(0.025 * (seq + 1))).valid
    est = estimator.update(corrupt(_block(unit, 3, [3.0, 0.0, 0.0])), _state(0.1))
    assert not est.valid and reason in est.reason
    assert np.isnan(est.air_rel_flu_m_s).all()  # never a silent zero


def test_frozen_channel_and_staleness(unit, estimator):
    for seq in range(4):
        b = _block(unit, seq, [3.0, 0.0, 0.0])
        v = b.volts.copy()
        v[:, 4] = 2.0  # element 5 stuck
        est = estimator.update(DaqBlock(b.seq, b.t_s, v), _state(0.025 * (seq + 1)))
    assert not est.valid and "frozen channel v5" in est.reason
    fresh = WindEstimator("sensor", None, PhysicalInversion(SyntheticMast.unit_params(1)))
    assert fresh.update(_block(unit, 0, [3.0, 0, 0]), _state(0.025)).valid
    est = fresh.update(None, _state(0.3))
    assert not est.valid and "stale" in est.reason


def test_truth_source_needs_the_simulator():
    est = WindEstimator("truth").update(DaqBlock(0, np.array([0.001]), np.zeros((1, 5))), _state())
    assert not est.valid and "ground truth" in est.reason
    with pytest.raises(ValueError, match="'sensor' or 'truth'"):
        WindEstimator("magic")


def test_history_keeps_its_tick_spacing_through_invalid_ticks(unit, estimator):
    for seq in range(3):
        estimator.update(_block(unit, seq, [3.0, 0.0, 0.0]), _state(0.025 * (seq + 1)))
    n_before = estimator.history.count
    est = estimator.update(None, _state(0.1))
    assert not est.valid and estimator.history.count == n_before + 1


class _FailingDaq:
    name = "broken"

    def start(self):
        pass

    async def read_new(self):
        raise OSError("SPI bus gone")


def test_a_failing_daq_gives_an_invalid_estimate_not_a_crash(estimator):
    import asyncio

    from flowdrone_app.runtime.sensing import SensingPipeline

    pipe = SensingPipeline(_FailingDaq(), estimator)
    est = asyncio.run(pipe.tick(_state()))
    assert not est.valid and "DAQ read failed: OSError: SPI bus gone" in est.reason
    assert pipe.summary()["daq_errors"] == 1 and pipe.summary()["invalid_ticks"] == 1


def test_an_empty_block_is_invalid_once_not_a_gap_afterwards(unit, estimator):
    for seq in range(3):
        assert estimator.update(_block(unit, seq, [3.0, 0.0, 0.0]), _state(0.025 * (seq + 1))).valid
    empty = _block(unit, 3, [3.0, 0.0, 0.0])
    est = estimator.update(DaqBlock(3, empty.t_s[:0], empty.volts[:0]), _state(0.1))
    assert not est.valid and "dropped block" in est.reason
    assert estimator.update(_block(unit, 4, [3.0, 0.0, 0.0]), _state(0.125)).valid  # seq 4 follows 3


def _trailing_runs_brute_force(blocks: list[np.ndarray]) -> list[int]:
    """Each channel's run of identical samples at the end of all the blocks so far, counted one by one."""
    samples = np.concatenate(blocks)
    runs = []
    for c in range(samples.shape[1]):
        col = samples[:, c].tolist()
        k = len(col) - 1
        while k > 0 and col[k - 1] == col[k]:
            k -= 1
        runs.append(len(col) - k)
    return runs


@pytest.mark.parametrize("frozen_samples", [1, 2, 7, 30])
def test_frozen_runs_match_a_brute_force_count(frozen_samples):
    # 12-bit-like quantized volts (long runs of equal samples), blocks of 1 to 30, constant stretches and NaN
    from flowdrone_app.sensing.estimator import EstimatorConfig

    rng = np.random.default_rng(frozen_samples)
    physical = PhysicalInversion(SyntheticMast.unit_params(1))
    est = WindEstimator("sensor", None, physical, EstimatorConfig(frozen_samples=frozen_samples))
    blocks: list[np.ndarray] = []
    for i in range(400):
        n = int(rng.choice([1, 2, 3, 25, 30]))
        v = np.round(2.0 + 0.004 * rng.standard_normal((n, 5)), 2)
        if i % 17 < 3:  # a stretch of blocks where some channels stay at one value
            v[:, i % 5] = 2.0
        if i % 53 == 0:
            v[rng.integers(n), rng.integers(5)] = math.nan
        blocks.append(v)
        reason = est._frozen_reason(v)
        runs = _trailing_runs_brute_force(blocks)
        frozen = [f"v{c + 1}" for c in range(5) if runs[c] >= frozen_samples]
        expected = (
            f"frozen channel {', '.join(frozen)} (no change in {frozen_samples} samples)" if frozen else ""
        )
        assert reason == expected, (i, runs)


def test_samples_out_of_the_models_range_are_named_as_such_not_as_a_non_finite_wind(unit):
    """An uncalibrated unit (every channel 1.5 V off): no sample is in the network's range nor solved by
    its physical inversion; the reason says so (it once said the model 'gave a non-finite wind')."""
    from flowdrone_app.flight_setup import load_sensor_models

    model, physical = load_sensor_models(None)
    est = WindEstimator("sensor", model, physical)
    for seq in range(8):
        block = _block(unit, seq, [3.0, 0.0, 0.0])
        e = est.update(DaqBlock(seq=seq, t_s=block.t_s, volts=block.volts + 1.5), _state(0.025 * (seq + 1)))
        assert not e.valid
        assert "outside the sensor model's range" in e.reason and "uncalibrated" in e.reason, e.reason
