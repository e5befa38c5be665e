"""The shared picture of a swarm flown by several processes (``swarm.processes``): one row per vehicle of the whole
swarm in a ``multiprocessing.shared_memory`` block, and the swarm-wide flags.

Each process writes its own vehicles' rows after each batch step and reads the others' (:meth:`SwarmBoard.read`):
the vehicle's home (lat, lon deg, alt AMSL m) and whether it is known or the vehicle is gone, its position (NED m)
and velocity (NED m/s) in the common frame, whether it flies, the position's arrival (``time.perf_counter_ns()``,
CLOCK_MONOTONIC on Linux: one clock for every process of the machine), its clock's speed (vehicle s per wall s) and
the dead time of its control path (s). The flags: land all (which vehicle, why) and the parent's stop requests.

Decision: a seqlock per row against torn reads (a row's writer makes its counter odd, writes, makes it even; a
reader keeps the rows whose counter was even and unchanged across its copy, and retries the others a few times,
else keeps their previous consistent value), so a writer never waits for a reader; the flags, written a few times
a flight, take a lock for their writes and a seqlock for their reads.
"""

from __future__ import annotations

from dataclasses import dataclass
from multiprocessing import shared_memory
from typing import Any

import numpy as np

#: one vehicle's row
ROW = np.dtype([("seq", "<i8"), ("home", "<f8", (3,)), ("home_known", "?"), ("gone", "?"), ("flying", "?"),
                ("pos_ned_m", "<f8", (3,)), ("vel_ned_mps", "<f8", (3,)), ("rx_ns", "<i8"), ("speed", "<f8"),
                ("dead_time_s", "<f8")], align=True)
#: the swarm-wide flags: land all (the vehicle whose failsafe asked, its label; ``land_count`` > 0 once set) and the
#: stop requests (how many, the newest's name)
HEADER = np.dtype([("seq", "<i8"), ("land_count", "<i8"), ("land_vehicle", "<i8"), ("land_reason", "S120"),
                   ("stop_count", "<i8"), ("stop_name", "S32")], align=True)
#: a torn row is read again this many times before its previous value is kept
READ_TRIES = 8


@dataclass(frozen=True)
class BoardPicture:
    """Every vehicle's row as one consistent read (arrays over the whole swarm, N rows; units as :data:`ROW`)."""

    home: np.ndarray
    home_known: np.ndarray
    gone: np.ndarray
    flying: np.ndarray
    pos_ned_m: np.ndarray
    vel_ned_mps: np.ndarray
    rx_ns: np.ndarray
    speed: np.ndarray
    dead_time_s: np.ndarray


class SwarmBoard:
    """The shared block of ``n`` rows: :meth:`create` in the parent, :meth:`attach` by name in each child; ``lock``
    (a ``multiprocessing`` lock of the same context) serialises the flags' writes."""

    def __init__(self, shm: shared_memory.SharedMemory, n: int, lock: Any, owner: bool) -> None:
        self._shm = shm
        self.n = n
        self.lock = lock
        self._owner = owner
        self._header = np.ndarray((1,), HEADER, buffer=shm.buf, offset=0)
        self._rows = np.ndarray((n,), ROW, buffer=shm.buf, offset=HEADER.itemsize)
        self._last = np.zeros(n, ROW)   # the newest consistent read of each row

    @classmethod
    def create(cls, n: int, lock: Any) -> SwarmBoard:
        """A new zeroed block for ``n`` vehicles (the parent's; it unlinks it in :meth:`close`)."""
        shm = shared_memory.SharedMemory(create=True, size=HEADER.itemsize + n * ROW.itemsize)
        board = cls(shm, n, lock, owner=True)
        board._header[:] = np.zeros(1, HEADER)
        board._rows[:] = np.zeros(n, ROW)
        return board

    @classmethod
    def attach(cls, name: str, n: int, lock: Any) -> SwarmBoard:
        """The block ``name`` made by :meth:`create` (a child's)."""
        return cls(shared_memory.SharedMemory(name=name), n, lock, owner=False)

    @property
    def name(self) -> str:
        """The block's name, for :meth:`attach`."""
        return self._shm.name

    def close(self) -> None:
        """Detach (and, in the parent, free the block)."""
        del self._header, self._rows
        self._shm.close()
        if self._owner:
            self._shm.unlink()

    # -- the rows --------------------------------------------------------------------------
    def _begin(self, rows: slice | np.ndarray) -> None:
        self._rows["seq"][rows] += 1   # odd: being written

    def _end(self, rows: slice | np.ndarray) -> None:
        self._rows["seq"][rows] += 1   # even: consistent

    def write_home(self, i: int, home: tuple[float, float, float] | None, gone: bool) -> None:
        """Vehicle ``i``'s home (lat, lon deg, alt AMSL m; None: not known) and whether its flight is over."""
        self._begin(slice(i, i + 1))
        if home is not None:
            self._rows["home"][i] = home
            self._rows["home_known"][i] = True
        self._rows["gone"][i] = self._rows["gone"][i] or gone
        self._end(slice(i, i + 1))

    def write_state(self, first: int, pos_ned_m: np.ndarray, vel_ned_mps: np.ndarray, flying: np.ndarray,
                    rx_ns: np.ndarray, speed: np.ndarray, dead_time_s: np.ndarray) -> None:
        """The rows ``first`` .. ``first + len(flying) - 1`` (one process's vehicles): positions (M, 3) NED m and
        velocities (M, 3) NED m/s in the common frame, flying (M,), arrival of each position (M,) perf ns, its
        clock's speed (M,) and its path's dead time (M,) s."""
        rows = slice(first, first + len(flying))
        r = self._rows
        self._begin(rows)
        r["pos_ned_m"][rows] = pos_ned_m
        r["vel_ned_mps"][rows] = vel_ned_mps
        r["flying"][rows] = flying
        r["rx_ns"][rows] = rx_ns
        r["speed"][rows] = speed
        r["dead_time_s"][rows] = dead_time_s
        self._end(rows)

    def read(self) -> BoardPicture:
        """Every row, each consistent (the seqlock; a row still torn after :data:`READ_TRIES` copies keeps its
        previous consistent value)."""
        todo = np.arange(self.n)
        for _ in range(READ_TRIES):
            copy = self._rows[todo].copy()
            after = self._rows["seq"][todo]
            ok = (copy["seq"] == after) & (after % 2 == 0)
            self._last[todo[ok]] = copy[ok]
            todo = todo[~ok]
            if not len(todo):
                break
        last = self._last
        return BoardPicture(last["home"].copy(), last["home_known"].copy(), last["gone"].copy(),
                            last["flying"].copy(), last["pos_ned_m"].copy(), last["vel_ned_mps"].copy(),
                            last["rx_ns"].copy(), last["speed"].copy(), last["dead_time_s"].copy())

    # -- the flags -------------------------------------------------------------------------
    def _read_header(self) -> np.ndarray:
        head = self._header
        for _ in range(READ_TRIES * 1000):
            seq = int(head["seq"][0])
            copy = head.copy()
            if seq % 2 == 0 and int(head["seq"][0]) == seq:
                return copy
        raise RuntimeError("swarm board: its flags stayed torn")   # a writer died between its two increments

    def claim_land_all(self, vehicle: int, reason: str) -> bool:
        """Ask every process to land its vehicles, for ``vehicle``'s failsafe ``reason`` (its label); False when
        another vehicle asked first (the first one stays)."""
        with self.lock:
            head = self._header
            if int(head["land_count"][0]) > 0:
                return False
            head["seq"] += 1
            head["land_vehicle"] = vehicle
            head["land_reason"] = reason.encode()[:120]
            head["land_count"] = 1
            head["seq"] += 1
            return True

    def land_all(self) -> tuple[int, str] | None:
        """Which vehicle asked every process to land, and why; None when none did."""
        if int(self._header["land_count"][0]) == 0:   # the common case: one read, no copy
            return None
        head = self._read_header()
        return int(head["land_vehicle"][0]), bytes(head["land_reason"][0]).decode()

    def request_stop(self, name: str) -> int:
        """The parent's stop request (a signal's name, ``"SIGINT"``); returns how many there were."""
        with self.lock:
            head = self._header
            head["seq"] += 1
            head["stop_name"] = name.encode()[:32]
            head["stop_count"] += 1
            head["seq"] += 1
            return int(head["stop_count"][0])

    def stops(self) -> tuple[int, str]:
        """How many stops the parent requested and the newest's name (0, "" before one)."""
        if int(self._header["stop_count"][0]) == 0:
            return 0, ""
        head = self._read_header()
        return int(head["stop_count"][0]), bytes(head["stop_name"][0]).decode()
