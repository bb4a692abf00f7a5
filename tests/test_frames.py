import math

import numpy as np
import pytest

from flowdrone_app.core import frames as fr


@pytest.mark.parametrize("euler", [(0.0, 0.0, 0.0), (0.1, -0.2, 0.3), (-0.5, 0.4, 3.0), (0.3, 1.2, -2.0)])
def test_euler_roundtrip(euler):
    q = fr.quat_from_euler(*euler)
    assert np.allclose(fr.quat_to_euler(q), euler)
    assert math.isclose(np.linalg.norm(q), 1.0)


def test_rotmat_roundtrip_and_yaw_convention():
    q = fr.quat_from_euler(0.0, 0.0, math.pi / 2)  # nose to North (ENU yaw from East, CCW)
    r = fr.quat_to_rotmat(q)
    assert np.allclose(r @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    assert np.allclose(fr.rotmat_to_quat(r), fr.quat_canonical(q))


def test_world_to_body_is_transpose(rng):
    """The one world -> body transform (``Kinematics.to_body``, every reader's: estimator, sim truth)."""
    from flowdrone_app.core.kinematics import Kinematics

    for _ in range(20):
        q = fr.quat_normalize(rng.standard_normal(4))
        v = rng.standard_normal(3)
        assert np.allclose(Kinematics.of(q, np.zeros(3)).to_body(tuple(v)), fr.quat_to_rotmat(q).T @ v)


def test_enu_ned_flu_frd():
    assert np.allclose(fr.enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    assert np.allclose(fr.ned_to_enu(fr.enu_to_ned([1.0, 2.0, 3.0])), [1.0, 2.0, 3.0])
    assert np.allclose(fr.flu_to_frd([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])


def test_attitude_conversion_rotates_the_same_physical_vector(rng):
    for _ in range(20):
        q_enu_flu = fr.quat_normalize(rng.standard_normal(4))
        q_ned_frd = fr.quat_enu_flu_to_ned_frd(q_enu_flu)
        v_flu = rng.standard_normal(3)
        v_enu = fr.quat_to_rotmat(q_enu_flu) @ v_flu
        v_ned = fr.quat_to_rotmat(q_ned_frd) @ fr.flu_to_frd(v_flu)
        assert np.allclose(v_ned, fr.enu_to_ned(v_enu))
        assert np.allclose(
            fr.quat_canonical(fr.quat_ned_frd_to_enu_flu(q_ned_frd)), fr.quat_canonical(q_enu_flu)
        )


def test_level_east_facing_is_ned_yaw_90():
    # ENU yaw 0 (nose East) is NED yaw +90 deg.
    q_ned = fr.quat_enu_flu_to_ned_frd(fr.quat_from_euler(0.0, 0.0, 0.0))
    roll, pitch, yaw = fr.quat_to_euler(q_ned)
    assert math.isclose(yaw, math.pi / 2, abs_tol=1e-9) and abs(roll) < 1e-9 and abs(pitch) < 1e-9


def test_two_vectors_and_tilt():
    q = fr.quat_from_two_vectors(np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]))
    assert np.allclose(fr.quat_to_rotmat(q) @ [0, 0, 1], [1, 0, 0])
    q = fr.quat_from_two_vectors(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -1.0]))
    assert np.allclose(fr.quat_to_rotmat(q) @ [0, 0, 1], [0, 0, -1])
    assert math.isclose(fr.tilt_rad(fr.quat_from_euler(0.3, 0.0, 1.0)), 0.3)
    assert math.isclose(fr.wrap_pi(3 * math.pi), -math.pi)
