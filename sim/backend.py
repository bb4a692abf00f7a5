"""``SimVehicle``: the pybullet quadrotor behind the vehicle backend Protocol, in lockstep with a clock.

The physics is a function of the clock: each call catches the simulation up to ``clock.now()`` under
the command latched last (as PX4 holds the last offboard setpoint), then reads or latches. With a
``VirtualClock`` a 30 s mission runs as fast as the CPU allows; with a ``WallClock`` in real time.
The command arrives as MAVSDK would send it to PX4: FRD body rates and normalized thrust.

``link:*`` faults (``flowdrone_app.core.faults``) act on the commands as a lossy radio link would: off
drops them, intermittent drops every other one, delayed latches each 0.3 s after it was sent. As PX4,
the vehicle flies the last command it received; with none for ``COM_OF_LOSS_T`` (1 s, PX4's default)
PX4 leaves offboard for its failsafe, which this lockstep backend does not fly: the flight ends there,
as it does over MAVSDK when the autopilot leaves offboard.

With an estimate model (``sim.estimate_errors``, ``core.estimate_errors``) the controllers read what
PX4's EKF2 would report, not the truth: ``read_state`` gives the estimate, the true state of every tick
is recorded (``truth_record``, kept beside the flight log by ``keep_truth``) and the flight is judged on
it, as the PX4 SITL backend's flights are.
"""

from __future__ import annotations

from collections import deque
from pathlib import Path
from types import TracebackType
from typing import Self

import numpy as np

from flowdrone_app.config.models import FlowdroneConfig
from flowdrone_app.backends.vehicle import VehicleError
from flowdrone_app.core.px4_units import px4_rate_thrust
from flowdrone_app.core.faults import LINK_DELAY_S, Fault
from flowdrone_app.core.types import RateThrustCommand, VehicleState, WindEstimate
from flowdrone_app.core.clock import Clock
from flowdrone_app.core.estimate_errors import EstimateErrors, EstimateErrorSpec
from sim.build import lease_quadrotor, release_quadrotor
from sim.px4_onboard import OnboardCommand
from sim.quadrotor import GRAVITY_M_S2, QuadrotorSim
from sim.wind import WindProfile


COM_OF_LOSS_T_S = 1.0  # PX4's default offboard-loss timeout


TRUTH_COLUMNS = (
    "t_s",
    *("x_enu_m", "y_enu_m", "z_enu_m"),
    *("vx_enu_m_s", "vy_enu_m_s", "vz_enu_m_s"),
    *("qw", "qx", "qy", "qz"),
    *("p_flu_rad_s", "q_flu_rad_s", "r_flu_rad_s"),
)  # the true state kept beside a log; the PX4 simulator bridge's rows begin with these


class SimVehicle:
    name = "sim"
    truth_source = "the lockstep simulator's true state (the controllers read an EKF2-like estimate)"

    def __init__(
        self,
        cfg: FlowdroneConfig,
        clock: Clock,
        wind: WindProfile,
        start_pos_enu_m: np.ndarray,
        faults: tuple[Fault, ...] = (),
        estimate: EstimateErrorSpec | None = None,
        estimate_rng: np.random.Generator | None = None,
    ) -> None:
        self.cfg = cfg
        self.clock = clock
        self.wind = wind
        self.start_pos_enu_m = np.asarray(start_pos_enu_m, dtype=float)
        self._sim: QuadrotorSim | None = None
        self._t0_s = 0.0
        self._last_state: VehicleState | None = None
        self.events: list[dict[str, object]] = []
        # N -> PX4 normalized thrust, through the hover-thrust calibration (linear)
        self._thrust_norm_per_n = cfg.vehicle.thrust_n_to_norm(1.0)
        if any(f.target != "link" for f in faults):
            raise ValueError(f"SimVehicle injects link faults only, got {[f.text for f in faults]}")
        self.link_faults = tuple(faults)
        # per fault (its text): [first mission time it acted, setpoints it dropped or delayed]
        self.link_fault_effects: dict[str, list[float | int | None]] = {f.text: [None, 0] for f in faults}
        self.setpoints_dropped = 0
        self.setpoints_delayed = 0
        self._sent = 0
        self._delayed: deque[tuple[float, OnboardCommand]] = deque()
        self._last_setpoint_s = 0.0
        self._estimate_spec = estimate if estimate is not None and not estimate.is_none else None
        if self._estimate_spec is not None and estimate_rng is None:
            raise ValueError("SimVehicle: an estimate model needs its random generator")
        self._estimate_rng = estimate_rng
        self._errors: EstimateErrors | None = None
        self._estimated: VehicleState | None = None
        self._truth_rows: list[list[float]] = []
        # read_state gives the simulator's true state unless an estimate model is on: the metrics are
        # then the recorded truth's
        self.state_is_truth = self._estimate_spec is None

    async def __aenter__(self) -> Self:
        self._sim = lease_quadrotor(self.cfg, self.wind)
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if self._sim is not None:
            release_quadrotor(self._sim)
            self._sim = None

    @property
    def sim(self) -> QuadrotorSim:
        if self._sim is None:
            raise RuntimeError("SimVehicle used outside 'async with'")
        return self._sim

    def _catch_up(self) -> None:
        sim = self.sim
        target = self.clock.now() - self._t0_s
        n = round((target - sim.t_s) / sim.dt_s)
        if n > 0:
            sim.step(n)

    async def start_mission(self) -> None:
        """Place the vehicle hovering near the setpoint (the paper switches controllers in hover)."""
        self.sim.reset(pos_enu_m=self.start_pos_enu_m, t_s=0.0, rotors_at_hover=True)
        self._last_state = None
        self._t0_s = self.clock.now()
        self._delayed.clear()
        self._last_setpoint_s = 0.0
        self._truth_rows.clear()
        self._estimated = None
        if self._estimate_spec is not None:
            assert self._estimate_rng is not None
            dt_s = 1.0 / self.cfg.sim.control_rate_hz
            self._errors = EstimateErrors(self._estimate_spec, dt_s, self._estimate_rng)

    async def read_state(self) -> VehicleState:
        st = self.sync()
        if self._errors is not None:
            st = self._estimate(st)
        if self.link_faults:
            self._release_delayed()
            lost_s = self.sim.t_s - self._last_setpoint_s
            if lost_s > COM_OF_LOSS_T_S:
                text = (
                    f"the autopilot left offboard (now AUTO_LOITER): no setpoint for {lost_s:.2f} s "
                    f"(COM_OF_LOSS_T {COM_OF_LOSS_T_S:g} s); PX4's failsafe is in charge, which the "
                    "lockstep simulator does not fly"
                )
                self.events.append({"t_s": round(self.sim.t_s, 3), "kind": "left-offboard", "text": text})
                raise VehicleError(text)
        return st

    def _estimate(self, truth: VehicleState) -> VehicleState:
        """The tick's estimate (one per tick: the errors advance with the ticks), its truth recorded."""
        assert self._errors is not None
        est = self._estimated
        if est is None or est.t_s != truth.t_s:
            self._truth_rows.append(
                [
                    truth.t_s,
                    *truth.pos_enu_m.tolist(),
                    *truth.vel_enu_m_s.tolist(),
                    *truth.quat_enu_flu.tolist(),
                    *truth.rate_flu_rad_s.tolist(),
                ]
            )
            est = self._estimated = self._errors.estimate(truth)
        return est

    def truth_record(self) -> tuple[np.ndarray, np.ndarray, float] | None:
        """With an estimate model, after the flight: (mission time s, true position ENU m at every tick,
        the mission's time 0 on that clock: 0), else None (the log is the truth)."""
        if self._errors is None or len(self._truth_rows) < 2:
            return None
        rows = np.array(self._truth_rows)
        return rows[:, 0], rows[:, 1:4], 0.0

    def keep_truth(self, path: Path) -> Path | None:
        """The recorded truth into ``path`` (``.npz``: rows, columns, wind_key_s as the PX4 simulator
        bridge writes it), where an estimate model was on."""
        if self._errors is None or not self._truth_rows:
            return None
        np.savez_compressed(
            path,
            rows=np.array(self._truth_rows),
            columns=np.array(TRUTH_COLUMNS),
            wind_key_s=np.array(0.0),
        )
        return path

    def sync(self) -> VehicleState:
        """Catch the physics up to the clock; the true state now (also used by ``sim.daq.SimDaq``)."""
        self._catch_up()
        st = self._last_state
        if st is None or st.t_s != self.sim.t_s:
            st = self._last_state = self.sim.state()
        return st

    async def send(self, command: RateThrustCommand) -> None:
        self._catch_up()
        onboard = OnboardCommand(
            *px4_rate_thrust(command.rate_flu_rad_s, command.thrust_n, self._thrust_norm_per_n)
        )
        if not self.link_faults:
            self.sim.set_command(onboard)
            return
        self._sent += 1
        t = self.sim.t_s
        acting = [f for f in self.link_faults if f.active(t)]
        active = {f.kind for f in acting}
        dropped = "off" in active or ("intermittent" in active and self._sent % 2 == 0)
        for f in acting:
            if f.kind == "delayed" or (f.kind == "off" or self._sent % 2 == 0):
                effect = self.link_fault_effects[f.text]
                effect[0] = t if effect[0] is None else effect[0]
                effect[1] = int(effect[1] or 0) + 1
        if dropped:
            self.setpoints_dropped += 1
            return
        if "delayed" in active:
            self.setpoints_delayed += 1
            self._delayed.append((t + LINK_DELAY_S, onboard))
            self._release_delayed()
            return
        self._delayed.clear()  # a fresh setpoint supersedes the ones still on their way
        self._latch(onboard)

    def _latch(self, onboard: OnboardCommand) -> None:
        self.sim.set_command(onboard)
        self._last_setpoint_s = self.sim.t_s

    def _release_delayed(self) -> None:
        while self._delayed and self._delayed[0][0] <= self.sim.t_s + 1e-9:
            self._latch(self._delayed.popleft()[1])

    async def finish_mission(self) -> None:
        return None

    def true_wind(self) -> WindEstimate | None:
        """The simulator's wind at the last state read (the same instant the controller sees)."""
        sim = self.sim
        st = self._last_state if self._last_state is not None else sim.state()
        w = sim.wind_xyz(st.t_s)
        v = st.vel_enu_m_s.tolist()
        air_rel_flu = st.kinematics.to_body((w[0] - v[0], w[1] - v[1], w[2] - v[2]))
        return WindEstimate(
            t_s=st.t_s, wind_enu_m_s=np.array(w), air_rel_flu_m_s=air_rel_flu, valid=True, source="truth"
        )

    def hover_thrust_n(self) -> float:
        return self.cfg.vehicle.mass_kg * GRAVITY_M_S2

    def emergency_stop(self, reason: str) -> None:
        """Nothing flies away in a lockstep simulation: the physics stops with the loop."""
        self.events.append({"t_s": round(self.sim.t_s, 3), "kind": "emergency-stop", "text": reason})
