"""The simulated environment's configuration: wind, ground effect and position noise, from TOML.

``configs/environment.toml`` holds the same values as the dataclass defaults (a test pins
that), shared by the study and the SITL. Every random source has its own seed in the config;
a run combines it with the vehicle's seed, so runs repeat exactly.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from esaf2c_offboard.tomlconfig import ConfigError, build, merge, read_toml, validate
from sim_bridge.world.ground import GroundEffectConfig
from sim_bridge.world.noise import NoiseConfig
from sim_bridge.world.wind import WindConfig


@dataclass(frozen=True)
class EnvironmentConfig:
    """Disturbances around the vehicle: ``wind``, ``ground_effect`` and position ``noise``."""

    wind: WindConfig = field(default_factory=WindConfig)
    ground_effect: GroundEffectConfig = field(default_factory=GroundEffectConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)

    def __post_init__(self) -> None:
        validate(self)


def load_environment(path_or_mapping: str | Path | Mapping[str, Any] | None = None,
                     **overrides: Any) -> EnvironmentConfig:
    """Environment from a TOML file, a mapping, or the defaults (None), then ``overrides``.

    Overrides are either whole sections (``wind={"gusts_enabled": True}``) merged into the
    file's section, or dotted keys (``**{"noise.power_m2s": 1e-4}``). Unknown sections or keys
    and bad values raise ConfigError (a ValueError) naming the key path.
    """
    data = read_tables(path_or_mapping, "environment")
    for key, value in overrides.items():
        if isinstance(value, Mapping):
            for sub, v in value.items():
                merge(data, [key, sub], v)
        elif "." in key:
            merge(data, key.split("."), value)
        else:
            raise ConfigError(f"environment override {key!r} must be a table or a dotted key like 'wind.w20_mps'")
    return build(EnvironmentConfig, data, "environment")


def read_tables(path_or_mapping: str | Path | Mapping[str, Any] | None, what: str) -> dict[str, Any]:
    """The TOML document at a path, a copy of a given mapping (its tables copied too), or {} for None."""
    if path_or_mapping is None:
        return {}
    if isinstance(path_or_mapping, Mapping):
        return {k: dict(v) if isinstance(v, Mapping) else v for k, v in path_or_mapping.items()}
    return read_toml(path_or_mapping, what)
