"""``core.slot_init``: the per-tick records' cheaper ``__init__`` builds the same objects as the
dataclass's own, takes the same arguments, keeps them frozen, and refuses classes it cannot serve."""

from __future__ import annotations

import dataclasses
import inspect

import numpy as np
import pytest

from flowdrone_app.core.controllers import ControlOutput
from flowdrone_app.core.kinematics import Kinematics
from flowdrone_app.core.px4_control import Px4Output
from flowdrone_app.core.slot_init import slot_init
from flowdrone_app.core.types import DaqBlock, RateThrustCommand, VehicleState, WindEstimate
from sim.px4_onboard import OnboardCommand

RECORDS = [
    VehicleState,
    RateThrustCommand,
    WindEstimate,
    DaqBlock,
    Kinematics,
    Px4Output,
    ControlOutput,
    OnboardCommand,
]


def _plain_twin(cls: type) -> type:
    """The same fields as a plain frozen slotted dataclass (the generated __init__)."""
    fields = [
        (f.name, f.type, dataclasses.field(default=f.default, init=f.init))
        if f.default is not dataclasses.MISSING
        else (f.name, f.type)
        for f in dataclasses.fields(cls)
    ]
    return dataclasses.make_dataclass(cls.__name__ + "Plain", fields, frozen=True, slots=True)


@pytest.mark.parametrize("cls", RECORDS, ids=lambda c: c.__name__)
def test_same_signature_same_fields_still_frozen(cls):
    twin = _plain_twin(cls)
    assert inspect.signature(cls) == inspect.signature(twin)  # names, order, defaults
    params = list(inspect.signature(cls).parameters.values())
    args = [object() for p in params if p.default is inspect.Parameter.empty]
    a, b = cls(*args), twin(*args)
    for f in dataclasses.fields(cls):  # every field, the init=False ones at their defaults too
        assert getattr(a, f.name) is getattr(b, f.name)
    by_keyword = cls(**{p.name: v for p, v in zip(params, args, strict=False)})
    assert all(getattr(by_keyword, f.name) is getattr(a, f.name) for f in dataclasses.fields(cls))
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(a, dataclasses.fields(cls)[0].name, 1)
    with pytest.raises(TypeError):
        cls(*args[:-1])  # an argument short: the same TypeError as the dataclass's
    with pytest.raises(TypeError):
        cls(*args, **{params[0].name: 1})  # one given twice


def test_replace_and_repr_and_equality_stay_the_dataclasses():
    w = WindEstimate(1.0, np.zeros(3), np.ones(3), True, "sensor")
    r = dataclasses.replace(w, valid=False, reason="stale")
    assert (r.valid, r.reason, r.t_s, r.raw_wind_enu_m_s) == (False, "stale", 1.0, None)
    assert repr(RateThrustCommand(np.zeros(3), 2.0)).startswith("RateThrustCommand(rate_flu_rad_s=")
    assert RateThrustCommand.__init__.__qualname__ == "RateThrustCommand.__init__"


def test_refuses_what_it_cannot_serve():
    @dataclasses.dataclass(frozen=True)
    class NoSlots:
        x: float

    @dataclasses.dataclass(slots=True)
    class NotFrozen:
        x: float

    @dataclasses.dataclass(frozen=True, slots=True)
    class Factory:
        x: list = dataclasses.field(default_factory=list)

    @dataclasses.dataclass(frozen=True, slots=True)
    class PostInit:
        x: float

        def __post_init__(self) -> None:
            pass

    for cls, why in (
        (NoSlots, "not a frozen dataclass with slots"),
        (NotFrozen, "not a frozen dataclass with slots"),
        (Factory, "default_factory"),
        (PostInit, "__post_init__"),
    ):
        with pytest.raises(TypeError, match=why):
            slot_init(cls)
