"""FlowDrone: wind-aware multirotor flight with MEMS hot-wire wind sensing."""

__version__ = "0.1.0"
