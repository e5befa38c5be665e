"""A SITL vehicle in a background thread with its own asyncio loop: what tests, the app and scripts drive."""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Callable
from dataclasses import fields, replace
from typing import Any

from sim_bridge.sitl.config import SitlConfig
from sim_bridge.sitl.faults import LinkFaults
from sim_bridge.sitl.server import Sitl, SitlSnapshot
from sim_bridge.world.environment import EnvironmentConfig


class FaultControl:
    """Run-time control of the link faults of a running SITL (thread-safe)."""

    def __init__(self, handle: SitlHandle) -> None:
        self._h = handle

    def set(self, direction: str = "both", **changes: float) -> LinkFaults:
        """Change fault fields (loss, delay_s, jitter_s, duplicate, reorder, reorder_delay_s).

        ``direction`` is "rx" (towards the vehicle), "tx" (from it) or "both".
        """
        if direction not in ("rx", "tx", "both"):
            raise ValueError(f"direction must be 'rx', 'tx' or 'both', got {direction!r}")
        unknown = set(changes) - {f.name for f in fields(LinkFaults)}
        if unknown:
            raise ValueError(f"unknown fault field(s): {', '.join(sorted(unknown))}")

        def apply(s: Sitl) -> LinkFaults:
            injectors = {"rx": [s.rx_faults], "tx": [s.tx_faults], "both": [s.rx_faults, s.tx_faults]}[direction]
            new = replace(injectors[0].faults, **changes)
            for inj in injectors:
                inj.faults = replace(inj.faults, **changes)
            return new
        return self._h.call(apply)

    def get(self, direction: str = "rx") -> LinkFaults:
        """The faults in force in one direction ("rx" = towards the vehicle, "tx" = from it)."""
        if direction not in ("rx", "tx"):
            raise ValueError(f"direction must be 'rx' or 'tx', got {direction!r}")
        return self._h.call(lambda s: (s.rx_faults if direction == "rx" else s.tx_faults).faults)

    def clear(self) -> None:
        """No faults in either direction."""
        def clear_both(sitl: Sitl) -> None:
            for injector in (sitl.rx_faults, sitl.tx_faults):
                injector.faults = LinkFaults()

        self._h.call(clear_both)


class SitlHandle:
    """A SITL vehicle in a background thread with its own asyncio loop; every method is thread-safe."""

    def __init__(self, config: SitlConfig, factory: Callable[[SitlConfig], Sitl] = Sitl) -> None:
        self.config = config
        self._factory = factory
        self._loop: asyncio.AbstractEventLoop | None = None
        self._sitl: Sitl | None = None
        self._stop: asyncio.Event | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self.ports: list[int] = []
        self.final_counters: dict[str, int] = {}
        self.faults = FaultControl(self)

    # ------------------------------------------------------------ lifecycle
    def start(self, timeout_s: float = 10.0) -> SitlHandle:
        """Start the thread, bind the sockets, and return once the vehicle is up."""
        self._thread = threading.Thread(target=self._main, name="esaf2c-sitl", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise TimeoutError("SITL did not start in time")
        if self._error is not None:
            raise self._error
        return self

    def _main(self) -> None:
        asyncio.run(self._amain())

    async def _amain(self) -> None:
        try:
            self._loop = asyncio.get_running_loop()
            self._stop = asyncio.Event()
            self._sitl = self._factory(self.config)
            await self._sitl.open()
            self.ports = self._sitl.local_ports
        except Exception as exc:  # noqa: BLE001 - reported to the starting thread
            self._error = exc
            self._ready.set()
            return
        self._ready.set()
        try:
            if self.config.lockstep:
                await self._stop.wait()
            else:
                await self._sitl.run(self._stop)
        finally:
            self.final_counters = self._sitl.all_counters()
            self._sitl.close()

    def stop(self, timeout_s: float = 10.0) -> None:
        """Stop the loop, close the sockets, join the thread (idempotent)."""
        if self._loop is not None and self._stop is not None and self._thread and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stop.set)
            self._thread.join(timeout_s)

    def __enter__(self) -> SitlHandle:
        return self.start() if self._thread is None else self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------ calls into the loop
    def call(self, fn: Callable[[Sitl], Any], timeout_s: float = 10.0) -> Any:
        """Run ``fn(sitl)`` in the SITL's thread and return its result."""
        if self._loop is None or self._sitl is None or not (self._thread and self._thread.is_alive()):
            raise RuntimeError("SITL is not running")
        sitl = self._sitl

        async def run() -> Any:
            return fn(sitl)
        return asyncio.run_coroutine_threadsafe(run(), self._loop).result(timeout_s)

    @property
    def url(self) -> str:
        """What a client passes (MAVSDK/pymavlink): it listens where the SITL sends, like PX4 SITL's 14540."""
        return f"udpin://{self.config.remote_host}:{self.config.remote_port}"

    @property
    def vehicle_address(self) -> tuple[str, int]:
        """(host, port) the SITL's offboard link is bound to."""
        return (self.config.bind_host, self.ports[0])

    @property
    def environment(self) -> EnvironmentConfig:
        """The disturbances the plant flies in (wind, ground effect, noise)."""
        return self.call(lambda s: s.environment)

    def state(self) -> SitlSnapshot:
        """Snapshot: mode name, armed, landed, pos_ned_m, vel_ned_mps, wind_ned_mps, t_s (sim), ..."""
        return self.call(lambda s: s.state())

    @property
    def counters(self) -> dict[str, int]:
        """Link, parser, setpoint, ACK and fault counters (a copy)."""
        if self._sitl is not None and self._thread is not None and not self._thread.is_alive():
            return dict(self.final_counters)
        return self.call(lambda s: s.all_counters())

    def cut_link(self, duration_s: float, direction: str = "both") -> None:
        """Drop every datagram for ``duration_s`` sim seconds ("rx", "tx" or "both")."""
        if direction not in ("rx", "tx", "both"):
            raise ValueError(f"direction must be 'rx', 'tx' or 'both', got {direction!r}")

        def apply(s: Sitl) -> None:
            for inj, d in ((s.rx_faults, "rx"), (s.tx_faults, "tx")):
                if direction in (d, "both"):
                    inj.cut(s.t_s, duration_s)
        self.call(apply)

    def restart(self) -> None:
        """Reboot the autopilot mid-flight: new boot time, state reset (the plant keeps its motion)."""
        self.call(lambda s: s.reboot())

    def reset_position(self, delta_ned_m: tuple[float, float, float]) -> None:
        """Inject an estimator position reset: the reported local position jumps by ``delta_ned_m`` (NED, m) now and
        stays offset (``Sitl.reset_position``)."""
        self.call(lambda s: s.reset_position(delta_ned_m))

    def set_speed(self, speed: float) -> None:
        """Change the real-time factor K."""
        self.call(lambda s: s.set_speed(speed))

    def step(self, n: int = 1) -> SitlSnapshot:
        """Lockstep only: advance ``n`` control steps and return the state after them."""
        if not self.config.lockstep:
            raise ValueError("step() needs a lockstep SITL (lockstep=True)")
        if not (isinstance(n, int) and n >= 0):
            raise ValueError(f"n must be an integer >= 0, got {n!r}")
        if self._loop is None or self._sitl is None:
            raise RuntimeError("SITL is not running")
        sitl = self._sitl

        async def run() -> SitlSnapshot:
            await sitl.advance(n)
            return sitl.state()
        return asyncio.run_coroutine_threadsafe(run(), self._loop).result(max(10.0, n * 0.01))

    def advance(self, sim_s: float) -> SitlSnapshot:
        """Lockstep only: advance ``sim_s`` seconds of sim time."""
        return self.step(max(0, int(round(sim_s / self.config.control_dt_s))))

    def wait_until(self, pred: Callable[[SitlSnapshot], bool], timeout_s: float,
                   poll_s: float = 0.02) -> SitlSnapshot:
        """Wait (bounded) until ``pred(state)`` holds; ``timeout_s`` is sim seconds. TimeoutError otherwise.

        In lockstep the wait steps the sim itself; otherwise it polls, with a wall-clock bound of
        ``timeout_s / speed`` plus 5 s in case the sim stalls.
        """
        st = self.state()
        t_end = st.t_s + timeout_s
        if self.config.lockstep:
            chunk = max(1, int(round(poll_s / self.config.control_dt_s)))
            while not pred(st):
                if st.t_s >= t_end:
                    raise TimeoutError(f"condition not met within {timeout_s} s sim; last state {st}")
                st = self.step(chunk)
            return st
        wall_end = time.monotonic() + timeout_s / self.config.speed + 5.0
        while not pred(st):
            if st.t_s >= t_end or time.monotonic() > wall_end:
                raise TimeoutError(f"condition not met within {timeout_s} s sim; last state {st}")
            time.sleep(poll_s)
            st = self.state()
        return st
