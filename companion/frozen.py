"""Fast construction of frozen, slotted dataclass instances, for the per-step hot paths.

A frozen dataclass's generated ``__init__`` stores each field through ``object.__setattr__``
(the class's own ``__setattr__`` raises): ~0.1 µs a field on this machine, ~6 µs for the
autopilot's 59-field state, which the plant builds twice per control step. :func:`builder`
returns a constructor that fills a mutable twin class with the same slots by plain attribute
stores (~12 ns a field), then gives the object the frozen class (``__class__`` assignment,
which CPython allows between classes of one slot layout). The result is an ordinary instance
of the frozen class: equal to one made by the class itself, of that exact type, and immutable
from then on (``tests/test_frozen.py``).

The constructor takes every field, by position or keyword, in field order; it does not
apply defaults or run ``__post_init__`` (classes with one are refused). It is for internal
state objects rebuilt at every step, whose fields the caller has all at hand.
"""

from __future__ import annotations

import dataclasses
import keyword
from collections.abc import Callable
from typing import Any, TypeVar

T = TypeVar("T")


def builder(cls: type[T]) -> Callable[..., T]:
    """A fast constructor for the frozen, slotted dataclass ``cls`` (module docstring).

    Raises TypeError if ``cls`` is not a frozen dataclass with ``slots=True``, has a
    ``__post_init__`` or a field that is not an ``__init__`` parameter. Where the
    interpreter refuses the class assignment (another Python implementation), the class
    itself is returned: the same results, at the ordinary cost.
    """
    if not dataclasses.is_dataclass(cls) or not isinstance(cls, type):
        raise TypeError(f"builder: {cls!r} is not a dataclass")
    params = getattr(cls, "__dataclass_params__", None)
    if params is None or not params.frozen:
        raise TypeError(f"builder: {cls.__name__} is not frozen")
    if "__dict__" in dir(cls) or not hasattr(cls, "__slots__"):
        raise TypeError(f"builder: {cls.__name__} has no slots (dataclass(slots=True))")
    if hasattr(cls, "__post_init__"):
        raise TypeError(f"builder: {cls.__name__} has a __post_init__, which would be skipped")
    fields = dataclasses.fields(cls)
    if any(not f.init for f in fields):
        raise TypeError(f"builder: {cls.__name__} has a field outside __init__")
    names = tuple(f.name for f in fields)
    if tuple(cls.__slots__) != names or any(keyword.iskeyword(n) for n in names):
        raise TypeError(f"builder: {cls.__name__}'s slots are not its fields")
    twin = type(f"_{cls.__name__}Builder", (), {"__slots__": names})
    probe: Any = object.__new__(twin)
    try:
        probe.__class__ = cls
    except TypeError:
        return cls
    # Straight-line source, as dataclasses generates __init__ (a loop would cost more).
    src = (f"def build({', '.join(names)}):\n    o = _new(_twin)\n"
           + "".join(f"    o.{n} = {n}\n" for n in names)
           + "    o.__class__ = _cls\n    return o\n")
    ns: dict[str, Any] = {"_new": object.__new__, "_twin": twin, "_cls": cls}
    exec(compile(src, f"<builder {cls.__name__}>", "exec"), ns)  # noqa: S102 - fixed source
    build = ns["build"]
    build.__doc__ = f"{cls.__name__}(...) without the frozen __init__'s per-field cost."
    return build
