"""PX4's side of MAVLink, as far as the simulated vehicle speaks it: flight modes and their encoding.

PX4 puts its mode in HEARTBEAT.custom_mode as ``main_mode << 16 | sub_mode << 24`` (px4_custom_mode.h)
and takes it in MAV_CMD_DO_SET_MODE as (base_mode with MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub).
MAVSDK 4.1 sends Offboard as DO_SET_MODE(1, 6, 0) and Hold as DO_SET_MODE(129, 4, 3) (129: custom
mode enabled + armed), and Takeoff / Land as MAV_CMD_NAV_TAKEOFF / NAV_LAND with every parameter NaN
(PX4 then takes MIS_TAKEOFF_ALT). Pure: no I/O.
"""

from __future__ import annotations

from enum import Enum, IntEnum


class Px4MainMode(IntEnum):
    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7
    RATTITUDE = 8


class Px4AutoSubMode(IntEnum):
    READY = 1
    TAKEOFF = 2
    LOITER = 3  # "Hold"
    MISSION = 4
    RTL = 5
    LAND = 6


class FlightMode(Enum):
    """The modes this vehicle flies; the value is PX4's (main mode, sub mode)."""

    HOLD = (Px4MainMode.AUTO, Px4AutoSubMode.LOITER)
    TAKEOFF = (Px4MainMode.AUTO, Px4AutoSubMode.TAKEOFF)
    LAND = (Px4MainMode.AUTO, Px4AutoSubMode.LAND)
    RETURN = (Px4MainMode.AUTO, Px4AutoSubMode.RTL)
    OFFBOARD = (Px4MainMode.OFFBOARD, 0)
    # Position mode as a pilot on the RC would fly it with the sticks centred: hold where it was entered
    # (a stand-in for an RC takeover; there are no sticks here)
    POSITION = (Px4MainMode.POSCTL, 0)

    @property
    def custom_mode(self) -> int:
        """HEARTBEAT.custom_mode of this mode."""
        main, sub = self.value
        return encode_custom_mode(main, sub)

    @property
    def px4_name(self) -> str:
        main, sub = self.value
        return px4_mode_name(main, sub)


def encode_custom_mode(main: int, sub: int = 0) -> int:
    return (int(main) & 0xFF) << 16 | (int(sub) & 0xFF) << 24


def decode_custom_mode(custom_mode: int) -> tuple[int, int]:
    """HEARTBEAT.custom_mode -> (main mode, sub mode)."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def px4_mode_name(main: int, sub: int = 0) -> str:
    """PX4's name of a (main, sub) mode, e.g. ``AUTO_LOITER``; unknown numbers are shown as numbers."""
    try:
        main_name = Px4MainMode(main).name
    except ValueError:
        return f"MAIN_{main}_SUB_{sub}"
    if main == Px4MainMode.AUTO:
        try:
            return f"AUTO_{Px4AutoSubMode(sub).name}"
        except ValueError:
            return f"AUTO_SUB_{sub}"
    return main_name


def flight_mode_of(main: int, sub: int) -> FlightMode | None:
    """The flown mode that a DO_SET_MODE (main, sub) asks for; None for modes this vehicle lacks.

    For OFFBOARD PX4 ignores the sub mode.
    """
    if main == Px4MainMode.OFFBOARD:
        return FlightMode.OFFBOARD
    for mode in FlightMode:
        if mode.value == (main, sub):
            return mode
    return None
