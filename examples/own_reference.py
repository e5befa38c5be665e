"""Fly your own reference function: a circle of radius r through the take-off point, then land.

    python examples/own_reference.py udpin://0.0.0.0:14540 --radius 0.5 --period 10
"""

from __future__ import annotations

import asyncio
import math

from _common import connect, parser, report

from esaf2c_offboard.api import FlightAborted


async def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--radius", type=float, default=0.5, help="m")
    p.add_argument("--period", type=float, default=10.0, help="one lap, s")
    args = p.parse_args()
    r, w = args.radius, 2.0 * math.pi / args.period
    v = connect(args)
    try:
        async with v:
            await v.takeoff(1.0)
            x0, y0, z0 = v.position_ned_m

            def circle(t: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
                """Position (NED, m) and velocity (NED, m/s) at t s: north r sin(wt), east r (1 - cos(wt))."""
                pos = (x0 + r * math.sin(w * t), y0 + r * (1.0 - math.cos(w * t)), z0)
                return pos, (r * w * math.cos(w * t), r * w * math.sin(w * t), 0.0)

            await v.follow(circle, duration_s=args.period)
            await v.land()
    except FlightAborted as exc:
        print(f"flight aborted: {exc}")
    report(v)


if __name__ == "__main__":
    asyncio.run(main())
