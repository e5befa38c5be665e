"""Cheeseman-Bennett ground effect on rotor thrust (pure).

T_IGE / T_OGE = 1 / (1 - (R / 4h)^2), with R the rotor radius (m) and h the rotor
height above the ground (m). The formula is a potential-flow image result that
diverges at h = R/4 and is only trusted down to h ~ R/2, so the height is clamped
at ``min_height_over_radius * R`` (default R/2, which caps the ratio at 4/3).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from esaf2c_offboard.tomlconfig import option, validate


@dataclass(frozen=True)
class GroundEffectConfig:
    """Ground-effect switch and clamp; the rotor radius and height are vehicle parameters."""

    enabled: bool = option(True, doc="ground effect on")
    min_height_over_radius: float = option(0.5, 0.25, lo_open=True,
                                           doc="clamp height over R (the formula diverges at R/4)")

    def __post_init__(self) -> None:
        validate(self)


def ground_effect_ratio(height_m: float, rotor_radius_m: float, min_height_over_radius: float = 0.5) -> float:
    """T_IGE / T_OGE of Cheeseman-Bennett for a rotor ``height_m`` above the ground (m), clamped.

    Heights below ``min_height_over_radius * rotor_radius_m`` (including negative ones) use the
    clamp height, so the ratio never exceeds 1 / (1 - (1 / (4 * min_height_over_radius))^2).
    """
    if not (rotor_radius_m > 0.0 and np.isfinite(rotor_radius_m)):
        raise ValueError(f"rotor_radius_m must be a finite positive number, got {rotor_radius_m!r}")
    if not np.isfinite(height_m):
        raise ValueError(f"height_m must be finite, got {height_m!r}")
    h = max(height_m, min_height_over_radius * rotor_radius_m)
    k = rotor_radius_m / (4.0 * h)
    return 1.0 / (1.0 - k * k)


def ground_effect_ratio_array(height_m: np.ndarray, rotor_radius_m: float | np.ndarray,
                              min_height_over_radius: float = 0.5) -> np.ndarray:
    """Vectorised :func:`ground_effect_ratio` over heights (m); same clamp, same formula."""
    h = np.maximum(height_m, min_height_over_radius * rotor_radius_m)
    k = rotor_radius_m / (4.0 * h)
    return 1.0 / (1.0 - k * k)
