"""The few PX4 parameters the simulated vehicle has, readable and settable over MAVLink.

Names, units and defaults are PX4's. Integers travel as PX4 sends them (MAVLink "bytewise" encoding:
the int32's bytes in PARAM_VALUE.param_value, which MAVSDK expects from a PX4 autopilot). Pure.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping
from dataclasses import dataclass

MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9

OBL_ACT_RETURN = 3  # COM_OBL_RC_ACT values PX4 uses for Return, Land and Hold
OBL_ACT_LAND = 4
OBL_ACT_HOLD = 5


class ParamError(ValueError):
    """An unknown parameter, or a value it cannot take; the message says which and why."""

    def __init__(self, message: str, name: str = "") -> None:
        super().__init__(message)
        self.name = name


@dataclass(frozen=True, slots=True)
class ParamDef:
    name: str
    default: float
    is_int: bool
    min_value: float
    max_value: float
    description: str
    read_only: bool = False

    @property
    def mav_type(self) -> int:
        return MAV_PARAM_TYPE_INT32 if self.is_int else MAV_PARAM_TYPE_REAL32


PARAM_DEFS: tuple[ParamDef, ...] = (
    ParamDef("COM_OF_LOSS_T", 1.0, False, 0.0, 60.0, "s without offboard setpoints before the failsafe"),
    ParamDef(
        "COM_OBL_RC_ACT",
        OBL_ACT_HOLD,
        True,
        OBL_ACT_RETURN,
        OBL_ACT_HOLD,
        "offboard loss action: 3 Return, 4 Land, 5 Hold",
    ),
    ParamDef("MIS_TAKEOFF_ALT", 1.0, False, 0.1, 100.0, "m above home: the takeoff altitude"),
    ParamDef("MPC_TKO_SPEED", 1.5, False, 0.1, 5.0, "m/s: climb speed in Takeoff"),
    ParamDef("MPC_LAND_SPEED", 0.7, False, 0.1, 3.0, "m/s: descent speed in Land"),
    ParamDef("MPC_ACC_UP_MAX", 4.0, False, 0.5, 15.0, "m/s^2: vertical acceleration limit, climbing"),
    ParamDef("MPC_ACC_DOWN_MAX", 3.0, False, 0.5, 15.0, "m/s^2: vertical acceleration limit, descending"),
    ParamDef("MPC_Z_V_AUTO_UP", 3.0, False, 0.5, 8.0, "m/s: climb speed in Return"),
    ParamDef(
        "MPC_Z_V_AUTO_DN", 1.5, False, 0.5, 4.0, "m/s: descent speed in Return, down to RTL_DESCEND_ALT"
    ),
    ParamDef("MPC_XY_CRUISE", 5.0, False, 1.0, 20.0, "m/s: horizontal speed in Return"),
    ParamDef("MPC_ACC_HOR", 3.0, False, 2.0, 15.0, "m/s^2: horizontal acceleration limit in Return"),
    ParamDef("MPC_XY_VEL_MAX", 12.0, False, 0.0, 20.0, "m/s: horizontal speed limit (caps DO_REPOSITION's)"),
    ParamDef("RTL_RETURN_ALT", 60.0, False, 0.0, 150.0, "m above home: lowest altitude Return flies home at"),
    ParamDef("RTL_DESCEND_ALT", 30.0, False, 2.0, 100.0, "m above home: Return lands slowly from here"),
    ParamDef("RTL_MIN_DIST", 5.0, False, 0.5, 100.0, "m: closer to home, Return lands without climbing"),
    ParamDef("COM_DISARM_LAND", 2.0, False, -1.0, 20.0, "s landed before auto-disarm (< 0: never)"),
    ParamDef(
        "COM_DISARM_PRFLT", 10.0, False, -1.0, 60.0, "s armed without takeoff before disarm (< 0: never)"
    ),
    # PX4's defaults are 0 (off); here a geofence is on, so that a reposition to nonsense coordinates
    # is refused as PX4 refuses one outside its geofence (docs/SIM_VEHICLE.md)
    ParamDef("GF_MAX_HOR_DIST", 100.0, False, 0.0, 10000.0, "m from home: geofence radius (0: off)"),
    ParamDef("GF_MAX_VER_DIST", 100.0, False, 0.0, 10000.0, "m above home: geofence ceiling (0: off)"),
    ParamDef("MAV_SYS_ID", 1, True, 1, 254, "MAVLink system id", read_only=True),
)


class ParamTable:
    """Current values by PX4 name, in the fixed order of :data:`PARAM_DEFS` (the MAVLink index)."""

    def __init__(self, values: Mapping[str, float] | None = None) -> None:
        self._defs = {d.name: d for d in PARAM_DEFS}
        self._order = [d.name for d in PARAM_DEFS]
        self._values = {d.name: float(d.default) for d in PARAM_DEFS}
        for name, value in (values or {}).items():
            self._store(name, value)

    def __getitem__(self, name: str) -> float:
        return self._values[name]

    def __len__(self) -> int:
        return len(self._order)

    @property
    def names(self) -> list[str]:
        return list(self._order)

    def definition(self, name: str) -> ParamDef:
        try:
            return self._defs[name]
        except KeyError:
            raise ParamError(f"unknown parameter {name!r}; known: {', '.join(self._order)}") from None

    def index(self, name: str) -> int:
        self.definition(name)
        return self._order.index(name)

    def name_at(self, index: int) -> str:
        if not 0 <= index < len(self._order):
            raise ParamError(f"parameter index {index} out of range 0..{len(self._order) - 1}")
        return self._order[index]

    def _store(self, name: str, value: float) -> float:
        d = self.definition(name)
        v = float(value)
        if not math.isfinite(v):
            raise ParamError(f"{name} = {value!r}: not a finite number", name)
        if d.is_int and v != round(v):
            raise ParamError(f"{name} = {value!r}: must be an integer", name)
        if not d.min_value <= v <= d.max_value:
            raise ParamError(
                f"{name} = {value!r}: out of range [{d.min_value:g}, {d.max_value:g}] ({d.description})", name
            )
        self._values[name] = v
        return v

    def set(self, name: str, value: float) -> float:
        """Set over MAVLink (read-only parameters refuse); the value stored."""
        if self.definition(name).read_only:
            raise ParamError(f"{name} is read-only here")
        return self._store(name, value)

    def wire_value(self, name: str) -> float:
        """PARAM_VALUE.param_value: the float, or the int32's bytes read as a float."""
        d = self.definition(name)
        v = self._values[name]
        if d.is_int:
            return struct.unpack("<f", struct.pack("<i", int(v)))[0]
        return v

    def from_wire(self, name: str, wire: float, mav_type: int) -> float:
        """The number a PARAM_SET carries (bytewise for integer types)."""
        if mav_type in (MAV_PARAM_TYPE_REAL32, 10):  # REAL32, REAL64
            return float(wire)
        fmt = _INT_FORMATS.get(mav_type)
        if fmt is None:
            raise ParamError(f"{name}: parameter type {mav_type} is not supported")
        return float(struct.unpack_from(fmt, struct.pack("<f", wire))[0])


# MAV_PARAM_TYPE UINT8, INT8, UINT16, INT16, UINT32, INT32: bytewise in the float's first bytes
_INT_FORMATS = {1: "<B", 2: "<b", 3: "<H", 4: "<h", 5: "<I", 6: "<i"}
