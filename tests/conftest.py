from __future__ import annotations

import numpy as np
import pytest

from flowdrone_app.config import FlowdroneConfig, load_config


@pytest.fixture
def cfg() -> FlowdroneConfig:
    return load_config()


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


def fly_closed_loop(cfg, *, pos, quat=None, seconds=5.0, wind=None, controller=None):
    """Synchronous closed loop: PX4 port on the companion side, the sim's onboard loop below it.

    Returns (times, positions N x 3, tilts N, final state).
    """
    from flowdrone_app.config.builders import build_px4
    from flowdrone_app.core.frames import tilt_rad
    from missions.hover_gust import HoverGustMission
    from sim.build import build_quadrotor
    from sim.px4_onboard import OnboardCommand

    ctl = controller or build_px4(cfg)
    sp = HoverGustMission(cfg.mission).setpoint(0.0)
    dt = 1.0 / cfg.sim.control_rate_hz
    norm = cfg.vehicle.thrust_n_to_norm(1.0)
    ts, ps, tilts = [], [], []
    with build_quadrotor(cfg, wind) as sim:
        sim.reset(pos_enu_m=np.asarray(pos, float), quat_enu_flu=quat)
        for k in range(round(seconds / dt)):
            st = sim.state()
            out = ctl.step(st, sp, dt)
            r = out.rate_sp_flu_rad_s
            sim.set_command(OnboardCommand((r[0], -r[1], -r[2]), out.thrust_n * norm))
            sim.step(cfg.sim.physics_steps_per_tick)
            ts.append(k * dt)
            ps.append(st.pos_enu_m)
            tilts.append(tilt_rad(st.quat_enu_flu))
        final = sim.state()
    return np.array(ts), np.array(ps), np.array(tilts), final


def write_hostile_policy(out_dir, controller: str = "wind-aware"):
    """The shipped ``controller`` policy with its roll output biased to saturation: finite weights that
    load, flying away at the residual's full 0.3 rad/s where PX4 is clipped below it (the wind-unaware's
    0.1 rad/s)."""
    import shutil

    from flowdrone_app.models.policy import shipped_policy_dir

    shutil.copytree(shipped_policy_dir(controller), out_dir)
    z = dict(np.load(out_dir / "policy.npz"))
    last = max(int(k[1:]) for k in z if k.startswith("b"))
    z[f"b{last}"] = z[f"b{last}"] + np.array([50.0, 0.0, 0.0, 0.0])
    np.savez(out_dir / "policy.npz", **z)
    return out_dir
