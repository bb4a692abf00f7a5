"""The drag model lives in the pure core (the wind-feedforward controller flies with it too)."""

from flowdrone_app.core.aero import DragModel

__all__ = ["DragModel"]
