"""The per-tick kinematics (``core.kinematics``): derived once per state, the same values every reader had."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from flowdrone_app.core.frames import quat_from_euler, quat_to_euler, quat_to_rotmat
from flowdrone_app.core.kinematics import Kinematics
from flowdrone_app.core.observation import body_to_world_batch
from flowdrone_app.core.types import VehicleState


def _state(quat, rate=(0.1, -0.2, 0.3)) -> VehicleState:
    return VehicleState(0.0, np.zeros(3), np.zeros(3), np.asarray(quat, float), np.asarray(rate, float))


@pytest.mark.parametrize(("roll", "pitch", "yaw"), [(0.3, -0.2, 1.0), (-1.0, 0.5, -2.5), (0.0, 0.0, 3.0)])
def test_angles_rotation_and_world_rate(roll, pitch, yaw):
    q = quat_from_euler(roll, pitch, yaw)
    kin = _state(q).kinematics
    assert kin.euler_rad == pytest.approx((roll, pitch, yaw), abs=1e-12)
    assert math.cos(kin.tilt_rad) == pytest.approx(math.cos(roll) * math.cos(pitch), abs=1e-12)
    # bit for bit what the functions it replaced gave
    assert kin.rotmat.tolist() == quat_to_rotmat(q).tolist()
    assert kin.euler_rad == quat_to_euler(q)
    rate = np.array([0.1, -0.2, 0.3])
    assert kin.rate_enu_rad_s.tolist() == body_to_world_batch(q, rate).tolist()
    assert kin.rate_enu_rad_s == pytest.approx(quat_to_rotmat(q) @ rate, abs=1e-15)


def test_computed_once_per_state_and_anew_for_a_new_one():
    st = _state(quat_from_euler(0.1, 0.2, 0.3))
    assert st.kinematics is st.kinematics
    kin = st.kinematics  # the array forms are made on first use, then kept
    assert kin.rotmat is kin.rotmat and kin.rate_enu_rad_s is kin.rate_enu_rad_s
    assert kin.rotmat.tolist() == [list(r) for r in kin.rot_rows]
    moved = dataclasses.replace(st, quat_enu_flu=quat_from_euler(0.0, 0.0, 1.0))
    assert moved.kinematics.euler_rad == pytest.approx((0.0, 0.0, 1.0), abs=1e-12)
    assert st == dataclasses.replace(st)  # the cache takes no part in equality


def test_a_non_unit_quaternion_is_normalized_and_its_norm_kept():
    q = quat_from_euler(0.4, -0.3, 0.2)
    kin = Kinematics.of(1.05 * q, np.zeros(3))
    assert kin.quat_norm == pytest.approx(1.05)
    assert kin.euler_rad == pytest.approx((0.4, -0.3, 0.2), abs=1e-12)
    assert kin.rotmat == pytest.approx(quat_to_rotmat(q), abs=1e-15)


@pytest.mark.parametrize("quat", [(np.nan, 0.0, 0.0, 0.0), (1.0, np.inf, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0)])
def test_a_broken_attitude_gives_nan_not_a_made_up_one(quat):
    kin = _state(quat).kinematics
    assert all(math.isnan(a) for a in kin.euler_rad)
    assert math.isnan(kin.tilt_rad)
    assert np.isnan(kin.rotmat).all() and np.isnan(kin.rate_enu_rad_s).all()


def test_the_world_rate_is_body_to_world_batch_bit_for_bit_on_random_states():
    rng = np.random.default_rng(7)
    for _ in range(2000):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        rate = rng.normal(scale=3.0, size=3)
        assert Kinematics.of(q, rate).rate_enu_rad_s.tolist() == body_to_world_batch(q, rate).tolist()
