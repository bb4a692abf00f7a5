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


def write_hostile_policy(out_dir, controller: str = "wind-aware", roll: float = 0.8):
    """The shipped ``controller`` policy with its roll output held at ``roll`` of its limit: finite
    weights that load, flying away (0.8 x 0.3 rad/s where PX4 is clipped to 0.1) under every rule of the
    policy monitor (one output held is not a rule: docs/RELIABILITY.md): the flight envelope must catch
    it."""
    import shutil

    from flowdrone_app.models.policy import shipped_policy_dir

    shutil.copytree(shipped_policy_dir(controller), out_dir)
    z = dict(np.load(out_dir / "policy.npz"))
    last = max(int(k[1:]) for k in z if k.startswith("b"))
    z[f"w{last}"][0, :] = 0.0
    z[f"b{last}"][0] = np.arctanh(roll)
    np.savez(out_dir / "policy.npz", **z)
    return out_dir


HOSTILE_KINDS = ("bias", "bang-bang", "chatter")


def write_crafted_policy(out_dir, kind: str, controller: str = "wind-unaware"):
    """A finite, loadable hostile policy (one hidden layer of 4), as an attacker would write one:

    * ``bias``: all four outputs held at 0.94 of their limits (under the 0.95 every-output test);
    * ``bang-bang``: all four at +-1, switched by the sign of the world rates and the vertical
      velocity (relay feedback);
    * ``chatter``: the rate outputs at +-0.93 (+-0.28 rad/s) against the sign of the world rates: the
      rate loop follows within a tick, so they flip every tick (20 Hz), the thrust output 0.
    """
    import json
    from pathlib import Path

    from flowdrone_app.core.observation import LAYOUTS
    from flowdrone_app.models.policy import shipped_policy_dir

    layout = {"wind-unaware": "wind-unaware", "wind-aware": "wind-aware"}[controller]
    size = LAYOUTS[layout].size
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True)
    w0, b0 = np.zeros((4, size)), np.zeros(4)
    w1, b1 = np.zeros((4, 4)), np.zeros(4)
    if kind == "bias":
        b1[:] = np.arctanh(0.94)
    else:
        for i in range(3):  # hidden i: the sign of world rate i (inputs 9-11, scaled by 2 rad/s)
            w0[i, 9 + i] = 1e4
        w0[3, 8] = 1e4  # hidden 3: the sign of the vertical velocity
        gain = 50.0 if kind == "bang-bang" else np.arctanh(0.93)
        for i in range(3):
            w1[i, i] = -gain
        if kind == "bang-bang":
            w1[3, 3] = -gain
    np.savez(
        out_dir / "policy.npz", w0=w0, b0=b0, w1=w1, b1=b1, obs_mean=np.zeros(size), obs_std=np.ones(size)
    )
    card = json.loads((shipped_policy_dir(controller) / "card.json").read_text())
    card["hidden_sizes"] = [4]
    card["crafted"] = f"hostile: {kind}"
    (out_dir / "card.json").write_text(json.dumps(card))
    return out_dir
