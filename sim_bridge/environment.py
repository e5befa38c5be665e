"""The simulated environment's configuration: wind, ground effect and position noise, from TOML.

``configs/environment.toml`` holds the same values as the dataclass defaults (a test pins
that), shared by the study and the SITL. Every random source has its own seed in the config;
a run combines it with the vehicle's seed, so runs repeat exactly.
"""

from __future__ import annotations

import dataclasses
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from sim_bridge.ground import GroundEffectConfig
from sim_bridge.noise import NoiseConfig
from sim_bridge.wind import WindConfig


@dataclass(frozen=True)
class EnvironmentConfig:
    """Disturbances around the vehicle: ``wind``, ``ground_effect`` and position ``noise``."""

    wind: WindConfig = field(default_factory=WindConfig)
    ground_effect: GroundEffectConfig = field(default_factory=GroundEffectConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)

    def __post_init__(self) -> None:
        for name, cls in (("wind", WindConfig), ("ground_effect", GroundEffectConfig), ("noise", NoiseConfig)):
            if not isinstance(getattr(self, name), cls):
                raise ValueError(f"environment.{name} must be a {cls.__name__}, got {getattr(self, name)!r}")


def load_environment(path_or_mapping: str | Path | Mapping[str, Any] | None = None,
                     **overrides: Any) -> EnvironmentConfig:
    """Environment from a TOML file, a mapping, or the defaults (None), then ``overrides``.

    Overrides are either whole sections (``wind={"gusts_enabled": True}``) merged into the
    file's section, or dotted keys (``**{"noise.power_m2s": 1e-4}``). Unknown sections or keys
    and bad values raise ValueError naming the key path.
    """
    data = _read_mapping(path_or_mapping, "environment")
    merged: dict[str, dict[str, Any]] = {}
    for name, section in data.items():
        if not isinstance(section, Mapping):
            raise ValueError(f"environment.{name} must be a table, got {section!r}")
        merged[name] = dict(section)
    for key, value in overrides.items():
        if "." in key:
            sec, sub = key.split(".", 1)
            merged.setdefault(sec, {})[sub] = value
        elif isinstance(value, Mapping):
            merged.setdefault(key, {}).update(value)
        else:
            raise ValueError(f"environment override {key!r} must be a table or a dotted key like 'wind.w20_mps'")
    kinds = {"wind": WindConfig, "ground_effect": GroundEffectConfig, "noise": NoiseConfig}
    unknown = sorted(set(merged) - set(kinds))
    if unknown:
        raise ValueError(f"unknown environment section(s) {unknown}; expected {sorted(kinds)}")
    parts = {name: dataclass_from_mapping(cls, merged.get(name, {}), f"environment.{name}")
             for name, cls in kinds.items()}
    return EnvironmentConfig(**parts)


def dataclass_from_mapping(cls: type, mapping: Mapping[str, Any], where: str) -> Any:
    """Build frozen dataclass ``cls`` from ``mapping``; ValueError naming ``where.key`` on bad input.

    Lists become tuples (TOML has no tuples); ints are accepted for float fields.
    """
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(mapping) - set(fields))
    if unknown:
        raise ValueError(f"unknown key(s) in {where}: {', '.join(unknown)}; known: {', '.join(sorted(fields))}")
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for key, value in mapping.items():
        hint = hints[key]
        if isinstance(value, list):
            value = tuple(value)
        if hint is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if hint is float and not isinstance(value, float):
            raise ValueError(f"{where}.{key} must be a number, got {value!r}")
        if hint is bool and not isinstance(value, bool):
            raise ValueError(f"{where}.{key} must be true or false, got {value!r}")
        kwargs[key] = value
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: {exc}") from None


def _read_mapping(path_or_mapping: str | Path | Mapping[str, Any] | None, what: str) -> Mapping[str, Any]:
    """The TOML table at a path, a given mapping, or an empty mapping for None."""
    if path_or_mapping is None:
        return {}
    if isinstance(path_or_mapping, Mapping):
        return path_or_mapping
    path = Path(path_or_mapping)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ValueError(f"{what} config file not found: {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{what} config {path} is not valid TOML: {exc}") from None
