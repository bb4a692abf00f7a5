"""A cheaper ``__init__`` for the frozen, slotted dataclasses the control loop builds every tick.

A frozen dataclass's generated ``__init__`` stores each field with ``object.__setattr__(self, name,
value)``: a name lookup through the type per field. :func:`slot_init` gives the class an ``__init__`` with
the same parameters, the same defaults and the same effect that stores each field through its slot's own
descriptor instead, about 40 % cheaper per object (~1 us for an eight-field record); a simulated tick
builds about nine of them. Everything else stays the dataclass's: ``repr``, equality, the frozen
``FrozenInstanceError``, ``dataclasses.replace`` (which calls the new ``__init__``).

Used as the outer decorator, so that type checkers still see a plain dataclass::

    @slot_init
    @dataclass(frozen=True, slots=True)
    class WindEstimate: ...

Only what the hot records use is supported (positional-or-keyword fields with or without a default,
``init=False`` fields with a default); a class with anything else is refused at import, by name.
"""

from __future__ import annotations

import dataclasses
import keyword
from typing import Any, TypeVar

T = TypeVar("T")


def slot_init(cls: type[T]) -> type[T]:
    """``cls`` (a frozen dataclass with slots) with the cheaper ``__init__``; TypeError, naming the class
    and the field, for one it cannot serve."""
    frozen = getattr(getattr(cls, "__dataclass_params__", None), "frozen", False)
    if not dataclasses.is_dataclass(cls) or not frozen or "__slots__" not in vars(cls):
        raise TypeError(f"slot_init: {cls.__name__} is not a frozen dataclass with slots")
    if hasattr(cls, "__post_init__"):
        raise TypeError(f"slot_init: {cls.__name__} has __post_init__ (not supported)")
    namespace: dict[str, Any] = {}
    params: list[str] = []
    body: list[str] = []
    for f in dataclasses.fields(cls):
        name = f.name
        if not name.isidentifier() or keyword.iskeyword(name):  # pragma: no cover - dataclasses refuses these
            raise TypeError(f"slot_init: {cls.__name__}.{name} is not an identifier")
        if f.kw_only or f.default_factory is not dataclasses.MISSING:
            raise TypeError(
                f"slot_init: {cls.__name__}.{name}: keyword-only or default_factory (not supported)"
            )
        namespace[f"_set_{name}"] = vars(cls)[name].__set__  # the slot's member descriptor
        if not f.init:
            if f.default is dataclasses.MISSING:
                raise TypeError(f"slot_init: {cls.__name__}.{name}: init=False needs a default")
            namespace[f"_default_{name}"] = f.default
            body.append(f"_set_{name}(self, _default_{name})")
            continue
        if f.default is not dataclasses.MISSING:
            namespace[f"_default_{name}"] = f.default
            params.append(f"{name}=_default_{name}")
        else:
            params.append(name)
        body.append(f"_set_{name}(self, {name})")
    source = f"def __init__(self, {', '.join(params)}):\n    " + "\n    ".join(body or ["pass"]) + "\n"
    exec(source, namespace)  # the source is built above from the class's own field names only
    init = namespace["__init__"]
    init.__qualname__ = f"{cls.__qualname__}.__init__"
    init.__module__ = cls.__module__
    init.__doc__ = f"{cls.__name__}'s fields, stored through their slots (core.slot_init)."
    init.__annotations__ = dict(cls.__init__.__annotations__)  # the dataclass's: the same signature
    cls.__init__ = init  # type: ignore[method-assign]
    return cls
