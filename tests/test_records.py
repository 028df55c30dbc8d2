"""Contract of onboard.units.interfaces.fast_init: every record it speeds up is built exactly as
the dataclass's generated __init__ builds it, and stays frozen."""

from __future__ import annotations

import dataclasses
import importlib
import pickle
import pkgutil

import pytest

import onboard.units
from onboard.units.interfaces import fast_init


def _fast_records() -> list[type]:
    found = []
    for info in pkgutil.iter_modules(onboard.units.__path__):
        mod = importlib.import_module(f"onboard.units.{info.name}")
        found += [v for v in vars(mod).values() if isinstance(v, type)
                  and v.__module__ == mod.__name__ and "__dataclass_init__" in v.__dict__]
    return found


RECORDS = _fast_records()


def test_the_per_step_records_are_fast():
    names = {c.__name__ for c in RECORDS}
    assert {"GiveWayState", "StandOnState", "StepOutput", "LocalState"} <= names


@pytest.mark.parametrize("cls", RECORDS, ids=lambda c: c.__qualname__)
def test_fast_init_builds_what_the_generated_init_builds(cls):
    fields = dataclasses.fields(cls)
    values = {f.name: object() for f in fields}  # distinct sentinels: identity is checked
    required = [f.name for f in fields if f.default is dataclasses.MISSING]
    for kwargs in (values, {n: values[n] for n in required}):
        fast = cls(**kwargs)
        slow = object.__new__(cls)
        cls.__dataclass_init__(slow, **kwargs)
        for f in fields:
            assert getattr(fast, f.name) is getattr(slow, f.name), f.name
    positional = cls(*[values[f.name] for f in fields])
    assert all(getattr(positional, f.name) is values[f.name] for f in fields)
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(positional, fields[0].name, 1)
    with pytest.raises(TypeError):
        cls(**{n: values[n] for n in required[1:]})  # a required field missing
    with pytest.raises(TypeError):
        cls(**values, not_a_field=1)
    changed = dataclasses.replace(positional, **{fields[-1].name: 7})
    assert getattr(changed, fields[-1].name) == 7
    assert getattr(changed, fields[0].name) is values[fields[0].name]


def test_records_survive_pickling():
    from onboard.units.interfaces import StepOutput

    out = StepOutput((), None, False, ())
    assert pickle.loads(pickle.dumps(out)) == out


@pytest.mark.parametrize("kind", ["not_frozen", "no_slots", "post_init", "factory"])
def test_fast_init_refuses_what_it_cannot_build_alike(kind):
    opts = {"not_frozen": {"slots": True}, "no_slots": {"frozen": True}}.get(
        kind, {"frozen": True, "slots": True})
    ns = {"post_init": {"__post_init__": lambda self: None}}.get(kind, {})
    ann = {"a": int}
    if kind == "factory":
        ns["a"] = dataclasses.field(default_factory=int)
    cls = dataclasses.dataclass(**opts)(type("R", (), {"__annotations__": ann, **ns}))
    with pytest.raises(TypeError):
        fast_init(cls)
