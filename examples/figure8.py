"""Fly a figure-8 (the built-in shape) from where the take-off ends, then land.

    python examples/figure8.py udpin://0.0.0.0:14540 --laps 2
"""

from __future__ import annotations

import asyncio

import numpy as np
from _common import connect, parser, report

from esaf2c_offboard.api import FlightAborted
from esaf2c_offboard.mission import Trajectory
from esaf2c_offboard.mission.trajectory import shape_samples


async def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--alt", type=float, default=1.0, help="altitude, m")
    p.add_argument("--size", type=float, nargs=2, default=(1.2, 0.6), help="extent north, east, m")
    p.add_argument("--period", type=float, default=8.0, help="one lap, s")
    p.add_argument("--laps", type=int, default=1)
    args = p.parse_args()
    v = connect(args)
    try:
        async with v:
            await v.takeoff(args.alt)
            t, pos, vel, acc = shape_samples("figure8", args.size, args.period, args.laps, 2.0, args.alt, 0.0)
            here = np.array(v.position_ned_m)
            pos[:, :2] += here[:2]                       # the shape starts (its crossing) over the vehicle
            await v.follow(Trajectory.from_samples(t, pos, vel, acc))
            await v.hold(1.0)
            await v.land()
    except FlightAborted as exc:
        print(f"flight aborted: {exc}")
    report(v)


if __name__ == "__main__":
    asyncio.run(main())
