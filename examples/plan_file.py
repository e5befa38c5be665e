"""Fly a QGroundControl plan file's waypoints (about the plan's home, the local origin), then land.

    python examples/plan_file.py udpin://0.0.0.0:14540 --plan configs/square.plan
"""

from __future__ import annotations

import asyncio

from _common import connect, parser, report

from esaf2c_offboard.api import FlightAborted
from esaf2c_offboard.mission import mission_from_items
from esaf2c_offboard.mission.plan import read_plan, route_trajectory


async def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--plan", default="configs/square.plan", help="the .plan file")
    p.add_argument("--speed", type=float, default=0.5, help="cruise speed, m/s")
    args = p.parse_args()
    plan = read_plan(args.plan)
    route = mission_from_items(plan.items, plan.home_lat_lon_alt, args.speed)
    v = connect(args)
    try:
        async with v:
            await v.takeoff(route.takeoff_alt_m)
            await v.follow(route_trajectory(route, v.position_ned_m, v.cfg.mission.route_accel_mps2))
            await v.land()
    except FlightAborted as exc:
        print(f"flight aborted: {exc}")
    report(v)


if __name__ == "__main__":
    asyncio.run(main())
