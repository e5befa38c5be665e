"""A forger for the identity tests: a socket of its own claiming the vehicle's ids, pymavlink-encoded."""

from __future__ import annotations

import asyncio
import socket
import threading

from esaf2c_offboard.link.url import format_address
from esaf2c_offboard.link.wire import DIALECT

FORGED_NED_M = (50.0, -50.0, -80.0)


class Forger:
    """A socket of its own sending pymavlink-encoded HEARTBEATs and LOCAL_POSITION_NEDs with the vehicle's ids."""

    def __init__(self, target_port: int, system: int = 1) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.address = format_address(self.sock.getsockname())
        self.target = ("127.0.0.1", target_port)
        self.mav = DIALECT.MAVLink(None, srcSystem=system, srcComponent=1)
        self.t_ms = 1000
        self.sent = 0

    def claim(self) -> None:
        """One HEARTBEAT (PX4 in OFFBOARD, armed) and one position 10 ms on from the last."""
        self.t_ms += 10
        for msg in (self.mav.heartbeat_encode(DIALECT.MAV_TYPE_QUADROTOR, DIALECT.MAV_AUTOPILOT_PX4, 129, 6 << 16,
                                              DIALECT.MAV_STATE_ACTIVE),
                    self.mav.local_position_ned_encode(self.t_ms, *FORGED_NED_M, 0.0, 0.0, 0.0)):
            self.sock.sendto(msg.pack(self.mav), self.target)
            self.sent += 1

    async def keep_claiming(self, period_s: float = 0.02) -> None:
        while True:
            self.claim()
            await asyncio.sleep(period_s)

    def close(self) -> None:
        self.sock.close()


class ForgerThread:
    """A :class:`Forger` claiming every ``period_s`` from a thread until :meth:`stop` (for tests whose app is a
    child process); the period is the forger's pace, nothing decides on it."""

    def __init__(self, target_port: int, system: int = 1, period_s: float = 0.02) -> None:
        self.forger = Forger(target_port, system)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(period_s,), name="forger", daemon=True)
        self._thread.start()

    def _run(self, period_s: float) -> None:
        while not self._stop.wait(period_s):
            try:
                self.forger.claim()
            except OSError:
                continue

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.forger.close()
