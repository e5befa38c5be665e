"""Memory figures for ``esaf2c-study bench``: the app's resident size over a long flight.

The app (``esaf2c_offboard.flight``: the pymavlink link, three ESAF2C axes, the streaming summary
and the flight log's CSV rows, formatted and written to the null device, as two hours of them are
gigabytes) hovers at 250 Hz on the vehicle clock against the app bench's kinematic vehicle peer in
lockstep: the peer's clock advances one period per setpoint it receives, so the mission runs as
fast as the two processes go (two hours in about ten minutes on a free core). The resident set
size of the app's process is sampled along the flight and logged (INFO).

- ``rss_start_mb`` / ``rss_end_mb``: RSS at the first controlled step and at the end of the flight, MB.
- ``rss_growth_mb_2h_250hz``: their difference over a two-hour mission (``quick``: ten minutes,
  ``rss_growth_mb_10min_250hz``). Flat means the flight runs in bounded memory.
"""

from __future__ import annotations

import logging

from sim_bridge.bench.app import fly_app

FIGURES = ("rss_start_mb", "rss_end_mb", "rss_growth_mb_2h_250hz", "rss_growth_mb_10min_250hz")
RATE_HZ = 250.0
log = logging.getLogger(__name__)


def suite(quick: bool) -> dict[str, float]:
    """The memory figures (see the module docstring)."""
    mission_s, name = (600.0, "rss_growth_mb_10min_250hz") if quick else (7200.0, "rss_growth_mb_2h_250hz")
    s = fly_app(RATE_HZ, "vehicle", mission_s, "", lockstep=True, rss_every_s=10.0)
    if s["exit"] != "ok" or len(s["rss_mb"]) < 2:
        log.warning("the %g s memory flight ended early (exit %s): no memory figures", mission_s, s["exit"])
        return {}
    start, end = s["rss_mb"][0], s["rss_mb"][-1]
    return {"rss_start_mb": start, "rss_end_mb": end, name: end - start}
