"""The one TOML loader's generic parts: open upper limits, keys in a sub-table, checks of objects made in code."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import pytest

from esaf2c_offboard.tomlconfig import ConfigError, build, option, validate


@dataclass(frozen=True)
class Inner:
    """A nested table."""

    gain: float = option(1.0, 0.0, 10.0)


@dataclass(frozen=True)
class Outer:
    """Top-level keys written in a ``[main]`` table, beside a nested ``[inner]`` one."""

    speed: float = option(1.0, 0.0, 5.0, hi_open=True, table="main")
    name: str = option("a", choices=("a", "b"), table="main")
    axes: tuple[float, float] = option((0.0, 1.0))
    inner: Inner = field(default_factory=Inner)
    strong: Inner = field(default_factory=lambda: Inner(5.0))

    def __post_init__(self) -> None:
        validate(self)


def test_keys_of_a_sub_table_fill_top_level_fields():
    cfg = build(Outer, {"main": {"speed": 2, "name": "b"}, "inner": {"gain": 3}})
    assert (cfg.speed, cfg.name, cfg.inner.gain) == (2.0, "b", 3.0)
    assert build(Outer, {}) == Outer()


@pytest.mark.parametrize("data, message", [
    ({"speed": 2.0}, r"^speed: unknown key \(known: axes, inner, strong, main\)"),
    ({"main": {"sped": 2.0}}, r"^main\.sped: unknown key \(known: speed, name\)"),
    ({"main": 3}, r"^main: expected a table"),
    ({"main": {"speed": 5.0}}, r"^main\.speed: expected a value < 5"),
    ({"main": {"name": "c"}}, r"^main\.name: expected one of a, b"),
    ({"inner": {"gain": 11.0}}, r"^inner\.gain: expected a value <= 10"),
])
def test_sub_table_keys_and_open_limits_are_named_by_their_key_path(data, message):
    with pytest.raises(ConfigError, match=message):
        build(Outer, data)


def test_an_object_made_in_code_is_checked_like_one_read_from_toml():
    assert Outer(speed=4, axes=[1, 2]) == Outer(speed=4.0, axes=(1.0, 2.0))      # normalised as build does
    with pytest.raises(ConfigError, match=r"^speed: expected a value < 5"):
        Outer(speed=5.0)
    with pytest.raises(ConfigError, match=r"^axes: expected 2 numbers"):
        replace(Outer(), axes=(1.0,))
    with pytest.raises(ConfigError, match=r"^name: expected a string"):
        Outer(name=3)


def test_a_ready_object_may_stand_for_its_table():
    assert build(Outer, {"inner": Inner(2.0)}).inner == Inner(2.0)


def test_a_table_overrides_its_fields_default_key_by_key():
    assert build(Outer, {"strong": {}}).strong == Inner(5.0)
    assert build(Inner, {}, base=Inner(7.0)) == Inner(7.0)
