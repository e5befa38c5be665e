"""Link faults of the SITL: seeded loss, delay + jitter, duplication and reordering of datagrams, in sim seconds."""

from __future__ import annotations

import math
import random
from collections import Counter
from dataclasses import dataclass

from esaf2c_offboard.tomlconfig import Limits, option, validate

_P: Limits = {"lo": 0.0, "hi": 1.0}
_DELAY: Limits = {"lo": 0.0, "hi": 60.0}


@dataclass(frozen=True)
class LinkFaults:
    """Link faults for one direction: probabilities in [0, 1], delays in sim seconds."""

    loss: float = option(0.0, doc="probability a datagram is dropped", **_P)
    delay_s: float = option(0.0, doc="fixed delay, s", **_DELAY)
    jitter_s: float = option(0.0, doc="extra uniform random delay up to this, s", **_DELAY)
    duplicate: float = option(0.0, doc="probability a datagram is sent twice", **_P)
    reorder: float = option(0.0, doc="probability a datagram is held back behind later ones", **_P)
    reorder_delay_s: float = option(0.03, doc="how long a reordered datagram is held back, s", **_DELAY)

    def __post_init__(self) -> None:
        validate(self)


class FaultInjector:
    """Seeded loss, delay + jitter, duplication and reordering of datagrams in one direction (sim s)."""

    def __init__(self, faults: LinkFaults, seed: int) -> None:
        self.faults = faults
        self._rng = random.Random(seed)
        self.cut_until_s = -math.inf
        self.counters: Counter[str] = Counter()

    def cut(self, now_s: float, duration_s: float) -> None:
        """Drop everything for ``duration_s`` sim seconds from ``now_s`` (a 100 % loss)."""
        if not (math.isfinite(duration_s) and duration_s >= 0.0):
            raise ValueError(f"cut duration must be finite and >= 0 s, got {duration_s!r}")
        self.cut_until_s = now_s + duration_s

    def plan(self, now_s: float) -> list[float]:
        """Release times (sim s) of the copies of one datagram; empty when it is dropped."""
        f = self.faults
        if now_s < self.cut_until_s:
            self.counters["cut"] += 1
            return []
        rng = self._rng
        if f.loss and rng.random() < f.loss:
            self.counters["dropped"] += 1
            return []
        copies = 2 if f.duplicate and rng.random() < f.duplicate else 1
        if copies == 2:
            self.counters["duplicated"] += 1
        out = []
        for _ in range(copies):
            d = f.delay_s + (rng.uniform(0.0, f.jitter_s) if f.jitter_s else 0.0)
            if f.reorder and rng.random() < f.reorder:
                d += f.reorder_delay_s
                self.counters["reordered"] += 1
            if d > 0.0:
                self.counters["delayed"] += 1
            out.append(now_s + d)
        self.counters["passed"] += 1
        return out
