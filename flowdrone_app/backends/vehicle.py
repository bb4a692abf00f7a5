"""The vehicle backend Protocol: what the control loop needs of a vehicle, real or simulated.

Backends are async context managers: they connect in ``__aenter__`` and leave the vehicle safe in
``__aexit__`` (stop offboard, land), never in ``__init__`` or ``__del__``.
"""

from __future__ import annotations

from types import TracebackType
from typing import Protocol, Self


from flowdrone_app.core.types import RateThrustCommand, VehicleState, WindEstimate


class VehicleError(RuntimeError):
    """The vehicle refused or failed a command; the message carries the autopilot's reason."""


class VehicleBackend(Protocol):
    name: str

    async def __aenter__(self) -> Self: ...

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None: ...

    async def start_mission(self) -> None:
        """Be in the air at the mission's hover point, under offboard control, ready for commands."""

    async def read_state(self) -> VehicleState:
        """The latest state estimate (ENU/FLU)."""

    async def send(self, command: RateThrustCommand) -> None:
        """Command body rates (FLU) and collective thrust (N)."""

    async def finish_mission(self) -> None:
        """Leave offboard and land (real) / stop (sim)."""

    def true_wind(self) -> WindEstimate | None:
        """Ground-truth wind where the backend knows it (the simulator); None otherwise."""

    def hover_thrust_n(self) -> float: ...

    def emergency_stop(self, reason: str) -> None:
        """Stop commanding and make the vehicle safe (real: Hold, then land). Synchronous and
        thread-safe: the loop watchdog calls it from its own thread while the event loop is stuck."""
