"""companion/frozen.py: the fast constructor gives the very instances the class would, and
refuses the classes it cannot build faithfully; and the hot-path states built with it."""

from __future__ import annotations

import dataclasses
import pickle

import numpy as np
import pytest

from companion.frozen import builder


@dataclasses.dataclass(frozen=True, slots=True)
class Point:
    x_m: float
    y_m: float = 0.0
    tag: tuple = ()


def test_the_built_instance_is_the_classes_own_and_stays_frozen() -> None:
    make = builder(Point)
    p = make(1.5, -2.0, ("a",))
    assert type(p) is Point and p == Point(1.5, -2.0, ("a",))
    assert hash(p) == hash(Point(1.5, -2.0, ("a",)))
    assert make(x_m=1.0, y_m=2.0, tag=()) == Point(1.0, 2.0)  # keywords too
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.x_m = 3.0  # type: ignore[misc]
    assert p.x_m == 1.5
    assert dataclasses.replace(p, y_m=5.0) == Point(1.5, 5.0, ("a",))
    assert pickle.loads(pickle.dumps(p)) == p
    assert repr(p) == repr(Point(1.5, -2.0, ("a",)))
    with pytest.raises(TypeError):
        make(1.0, 2.0)  # every field is needed: no defaults applied


def test_classes_it_cannot_build_faithfully_are_refused() -> None:
    @dataclasses.dataclass(frozen=True)
    class NoSlots:
        a: int

    @dataclasses.dataclass(slots=True)
    class NotFrozen:
        a: int

    @dataclasses.dataclass(frozen=True, slots=True)
    class Checked:
        a: int

        def __post_init__(self) -> None:
            if self.a < 0:
                raise ValueError("a < 0")

    @dataclasses.dataclass(frozen=True, slots=True)
    class Derived:
        a: int
        b: int = dataclasses.field(init=False, default=0)

    for cls, why in ((NoSlots, "slots"), (NotFrozen, "frozen"), (Checked, "__post_init__"),
                     (Derived, "outside __init__"), (int, "dataclass")):
        with pytest.raises(TypeError, match=why):
            builder(cls)


def _random_fields(cls: type, rng: np.random.Generator) -> dict:
    """A value for every field, none of them the default (so a field the builder mixes up
    or forgets shows)."""
    out = {}
    for f in dataclasses.fields(cls):
        out[f.name] = (f.name, float(rng.normal()))  # distinct per field, hashable
    return out


@pytest.mark.parametrize("where, name", [
    ("sitl_plant.autopilot.core", "AutopilotState"),
    ("companion.linkhealth", "LinkHealthState"),
    ("companion.mavlink.offboard", "OffboardState"),
    ("companion.estimation.ekf", "EkfState"),
    ("companion.mavlink.link", "LinkUpdate"),
    ("companion.process", "OffboardInputs"),
])
def test_the_hot_path_states_build_as_their_classes_do(where: str, name: str) -> None:
    import importlib

    mod = importlib.import_module(where)
    cls = getattr(mod, name)
    build = {"LinkUpdate": "_build_update", "OffboardInputs": "_build_inputs"}.get(
        name, "_build_state")
    values = _random_fields(cls, np.random.default_rng(len(name)))
    built = getattr(mod, build)(**values)
    assert type(built) is cls and built == cls(**values)
    for f in dataclasses.fields(cls):
        assert getattr(built, f.name) == values[f.name]
