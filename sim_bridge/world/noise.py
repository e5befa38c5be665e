"""Seeded random streams and band-limited white position noise (pure).

The noise is Simulink's Band-Limited White Noise block: a zero-mean Gaussian sample
held for ``sample_time_s``, with variance = noise power / sample time (power in m^2 s,
variance in m^2), drawn independently on the x, y and z position (NED, m).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from esaf2c_offboard.tomlconfig import option, validate

BLOCK_ROWS = 1024
"""Rows drawn at a time by a :class:`NormalStream`; scalar and batch paths use the same value."""

STREAM_DRYDEN = 1
STREAM_GUSTS = 2
STREAM_NOISE = 3


@dataclass(frozen=True)
class NoiseConfig:
    """Position measurement noise: on/off, power per axis (m^2 s), sample time (s), stream seed."""

    enabled: bool = option(False, doc="position noise on")
    power_m2s: float = option(1e-5, 0.0, doc="noise power per axis, m^2 s")
    sample_time_s: float = option(0.01, 0.0, lo_open=True, doc="a sample is held this long, s")
    seed: int = option(STREAM_NOISE, 0, doc="stream seed, combined with the run's seed")

    def __post_init__(self) -> None:
        validate(self)

    @property
    def variance_m2(self) -> float:
        """Variance of each held sample, power / sample time (m^2)."""
        return self.power_m2s / self.sample_time_s


def noise_std_m(power_m2s: float, sample_time_s: float) -> float:
    """Standard deviation of band-limited white noise, sqrt(power / Ts) (m)."""
    check_nonneg("power_m2s", power_m2s)
    _check_pos("sample_time_s", sample_time_s)
    return math.sqrt(power_m2s / sample_time_s)


class NormalStream:
    """Standard normal numbers for one (run seed, source seed) pair, drawn in fixed blocks.

    ``default_rng([seed, source_seed])`` gives independent, repeatable streams per source;
    drawing ``(BLOCK_ROWS, width)`` at a time makes the scalar plant (one row per sample) and
    the batched plant (one block per vehicle) consume exactly the same numbers.
    """

    def __init__(self, seed: int, source_seed: int, width: int) -> None:
        check_seed("seed", seed)
        check_seed("source seed", source_seed)
        if width < 1:
            raise ValueError(f"NormalStream width must be >= 1, got {width}")
        self._rng = np.random.default_rng([int(seed), int(source_seed)])
        self.width = width
        self._rows: list[list[float]] = []
        self._next = 0

    def next_block(self) -> np.ndarray:
        """The next ``(BLOCK_ROWS, width)`` block of standard normals."""
        return self._rng.standard_normal((BLOCK_ROWS, self.width))

    def next_row(self) -> list[float]:
        """The next row of ``width`` standard normals, as Python floats."""
        if self._next >= len(self._rows):
            self._rows = self.next_block().tolist()
            self._next = 0
        row = self._rows[self._next]
        self._next += 1
        return row


class UniformStream:
    """Uniform [0, 1) numbers for one (run seed, source seed) pair, one at a time (rare events)."""

    def __init__(self, seed: int, source_seed: int) -> None:
        check_seed("seed", seed)
        check_seed("source seed", source_seed)
        self._rng = np.random.default_rng([int(seed), int(source_seed)])
        self._buf: list[float] = []
        self._next = 0

    def next(self) -> float:
        """The next uniform number in [0, 1)."""
        if self._next >= len(self._buf):
            self._buf = self._rng.random(256).tolist()
            self._next = 0
        u = self._buf[self._next]
        self._next += 1
        return u


def _check_pos(name: str, value: float) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (value > 0.0 and math.isfinite(value)):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")


def check_nonneg(name: str, value: float) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (value >= 0.0 and math.isfinite(value)):
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")


def check_seed(name: str, value: int) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise ValueError(f"{name} must be an integer >= 0, got {value!r}")
