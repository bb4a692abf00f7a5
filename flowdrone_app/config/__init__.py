"""Configuration: pydantic models, TOML defaults shipped with the package, command-line overrides."""

from flowdrone_app.config.loader import ConfigError, load_config
from flowdrone_app.config.models import (
    AeroConfig,
    ControllerConfig,
    FlowdroneConfig,
    MissionConfig,
    RateLoopConfig,
    SimConfig,
    VehicleConfig,
)

__all__ = [
    "AeroConfig",
    "ConfigError",
    "ControllerConfig",
    "FlowdroneConfig",
    "MissionConfig",
    "RateLoopConfig",
    "SimConfig",
    "VehicleConfig",
    "load_config",
]
