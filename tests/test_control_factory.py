"""make_controller / controller_config: names, axes, overrides, shipped defaults, the protocol."""

from __future__ import annotations

import dataclasses
from importlib import resources

import pytest

from esaf2c_offboard.control import (
    AXES,
    NAMES,
    AxisController,
    BatchAxisController,
    ESAF2CConfig,
    PIDConfig,
    controller_config,
    controller_from_config,
    make_batch_controller,
    make_controller,
    shipped_defaults,
)


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("axis", AXES)
def test_every_name_and_axis_builds_a_fresh_controller(name, axis):
    a = make_controller(name, axis)
    b = make_controller(name, axis)
    assert isinstance(a, AxisController)
    assert a is not b
    assert (a.name, a.axis) == (name, axis)
    u = a.update(0.3, -0.1, 0.01)
    assert abs(u) <= a.config.u_max
    assert b.state.u == 0.0
    assert isinstance(make_batch_controller(name, axis, 3), BatchAxisController)


def test_the_shipped_defaults_are_the_robust_tune_and_say_the_command_that_made_them():
    text = resources.files("esaf2c_offboard.control").joinpath("defaults.toml").read_text(encoding="utf-8")
    assert text.startswith("# Tuned by `esaf2c-study tune --controller all --budget ")
    assert set(shipped_defaults()) == set(NAMES)
    assert all(set(per_axis) == set(AXES) for per_axis in shipped_defaults().values())


def test_every_shipped_value_is_a_field_of_its_config():
    for name, per_axis in shipped_defaults().items():
        assert name in NAMES
        for axis, values in per_axis.items():
            cfg = controller_config(name, axis)
            assert {k: getattr(cfg, k) for k in values} == values


def test_overrides_replace_defaults():
    cfg = controller_config("esaf2c", "x", lam=3.0, u_max=0.5)
    assert isinstance(cfg, ESAF2CConfig)
    assert (cfg.lam, cfg.u_max) == (3.0, 0.5)
    assert make_controller("esaf2c", "x", lam=3.0).config.lam == 3.0


def test_controller_from_config_uses_the_config_type():
    c = controller_from_config(PIDConfig(kp=2.0), "y")
    assert (c.name, c.axis, c.config.kp) == ("pid", "y", 2.0)
    c = controller_from_config(dataclasses.replace(controller_config("t1fsmc", "z"), beta=0.1), "z")
    assert (c.name, c.config.beta) == ("t1fsmc", 0.1)
    with pytest.raises(ValueError, match="not a controller config"):
        controller_from_config("esaf2c")  # type: ignore[arg-type]


@pytest.mark.parametrize("args, kwargs, match", [
    (("lqr", "x"), {}, "unknown controller name 'lqr'; valid: esaf2c, it2fsmc, t1fsmc, pid"),
    (("esaf2c", "w"), {}, "unknown axis 'w'; valid: x, y, z"),
    (("esaf2c", "x"), {"gamma": 1.0}, "unknown parameter 'gamma' for controller 'esaf2c'; valid: delta, lam"),
    (("it2fsmc", "x"), {"kappa": 0.1}, "unknown parameter 'kappa' for controller 'it2fsmc'"),
    (("pid", "x"), {"kp": float("inf")}, "PIDConfig.kp must be a finite number"),
    (("esaf2c", "x"), {"lam": 0.0}, "ESAF2CConfig.lam must be > 0"),
])
def test_bad_names_and_parameters_raise_naming_them(args, kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_controller(*args, **kwargs)


def test_batch_size_must_be_positive():
    with pytest.raises(ValueError, match="batch size"):
        make_batch_controller("esaf2c", "x", 0)
