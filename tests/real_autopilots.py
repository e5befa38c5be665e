"""Real autopilots for ``tests/test_real_autopilots.py``: PX4 SIH and ArduCopter SITL as child processes.

What a test here has around the app (``esaf2c-offboard``, run as a child process through its CLI):

- the autopilot (:class:`AutopilotProcess`), started in a temporary run folder, killed by its pid;
- a :class:`Relay` between the autopilot's offboard port and the app, real UDP on 127.0.0.1, which
  can cut the link both ways and sees every setpoint that reaches the vehicle;
- an :class:`Observer`, a second pymavlink client on the autopilot's other link (PX4's GCS port,
  ArduPilot's second serial port), which watches mode, arming and position, and can take the mode.

Times: ``*_wall_s`` are ``time.monotonic()`` seconds; vehicle seconds come from the autopilot's
``time_boot_ms``. Frames: MAVLink local NED (m).
"""

from __future__ import annotations

import json
import math
import os
import queue
import selectors
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as dialect

from esaf2c_offboard.link.autopilot import ARDUPILOT, PX4, Autopilot
from sim_bridge.sitl.pytest_plugin import free_udp_port

REPO = Path(__file__).resolve().parent.parent
#: PX4's ports for instance N (px4-rc.mavlink): offboard link binds 14580+N and sends to 14540+N, GCS binds 18570+N.
PX4_PORTS = (14540, 14580, 18570, 14280, 13030, 19450)
#: SIH's default home (SIH_LOC_LAT0, SIH_LOC_LON0 in simulator_sih/sih_params.c), deg
SIH_HOME_DEG = (47.397742, 8.545594)
#: ArduPilot SITL ports for instance N (-I N): TCP 5760+10N (serial0 default), UDP 5501+10N (RC input).
APM_BASE_PORTS = (5760, 5501)


def _bindable(port: int, kind: int) -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind(("0.0.0.0", port))
        except OSError:
            return False
    return True




def free_instance(ports: Callable[[int], list[int]], first: int = 1, last: int = 9) -> int:
    """The first instance number whose ``ports(n)`` are all free for UDP and TCP (other jobs share this machine)."""
    for n in range(first, last + 1):
        if all(_bindable(p, socket.SOCK_DGRAM) and _bindable(p, socket.SOCK_STREAM) for p in ports(n)):
            return n
    raise RuntimeError(f"no free autopilot instance in {first}..{last}")


@dataclass
class AutopilotProcess:
    """One autopilot child process (its own session, so it is killed alone by its pid)."""

    flavour: Autopilot
    cmd: list[str]
    run_dir: Path
    env: dict[str, str]
    #: where it sends its offboard link (the relay listens there)
    offboard_port: int
    #: observer's connection string (pymavlink mavutil)
    observer_url: str
    system_id: int
    speed: float
    proc: subprocess.Popen[bytes] | None = None

    def start(self) -> None:
        """Start it; its output goes to ``run_dir/autopilot.log``."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        out = open(self.run_dir / "autopilot.log", "wb")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(self.cmd, cwd=self.run_dir, env=self.env, stdin=subprocess.DEVNULL,
                                     stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
        out.close()

    def stop(self) -> None:
        """SIGTERM, then SIGKILL after 5 s; only this process, by its pid."""
        p = self.proc
        if p is None or p.poll() is not None:
            return
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(5.0)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5.0)


def sih_home_east_of(east_m: float) -> tuple[float, float]:
    """(lat, lon deg) ``east_m`` east of SIH's default home (flat earth; the app's ``home_offsets_ned`` inverted).

    Decision: a row of homes runs east. SIH_LOC_LAT0 / LON0 are float32 parameters, whose step at this place is
    3.8e-6 deg of latitude (0.42 m north) but 9.5e-7 deg of longitude (0.07 m east)."""
    k = math.radians(1.0) * 6378137.0
    return SIH_HOME_DEG[0], SIH_HOME_DEG[1] + east_m / (k * math.cos(math.radians(SIH_HOME_DEG[0])))


def px4_process(build_dir: Path, run_dir: Path, speed: float, instance: int | None = None,
                home_deg: tuple[float, float] | None = None) -> AutopilotProcess:
    """PX4 SIH quadrotor (headless) from ``build_dir`` (``.../build/px4_sitl_default``) on a free instance, or on
    ``instance`` (RuntimeError when its ports are taken).

    ``home_deg`` (lat, lon): where SIH starts, through PX4_HOME_LAT / PX4_HOME_LON, which its
    ``px4-rc.simulator`` sets as SIH_LOC_LAT0 / LON0 before ``simulator_sih`` starts. EKF2 takes its origin and
    the commander its home from SIH's GPS there (0.2 m of horizontal noise, 0.5 m vertical).
    """
    first, last = (1, 9) if instance is None else (instance, instance)
    n = free_instance(lambda i: [p + i for p in PX4_PORTS], first, last)
    env = dict(os.environ, PX4_SIMULATOR="sihsim", PX4_SIM_MODEL="sihsim_quadx", HEADLESS="1",
               PX4_SIM_SPEED_FACTOR=f"{speed:g}")
    if home_deg is not None:
        env.update(PX4_HOME_LAT=f"{home_deg[0]:.9f}", PX4_HOME_LON=f"{home_deg[1]:.9f}")
    cmd = [str(build_dir / "bin" / "px4"), "-i", str(n), "-d", str(build_dir / "etc"), "-w", str(run_dir),
           "-s", "etc/init.d-posix/rcS"]
    return AutopilotProcess(PX4, cmd, run_dir, env, offboard_port=14540 + n,
                            observer_url=f"udpout:127.0.0.1:{18570 + n}", system_id=1 + n, speed=speed)


def ardupilot_process(src_dir: Path, run_dir: Path, speed: float) -> AutopilotProcess:
    """ArduCopter SITL (quad, Canberra home) from the source folder ``src_dir`` on a free instance.

    serial0 goes to the relay (the app's link), serial1 to the observer; serial2's TCP port is closed.
    """
    n = free_instance(lambda i: [p + 10 * i for p in APM_BASE_PORTS])
    offboard, obs = free_udp_port(), free_udp_port()
    cmd = [str(src_dir / "build" / "sitl" / "bin" / "arducopter"), "--model", "quad",
           "--home", "-35.363261,149.165230,584,353",
           "--defaults", str(src_dir / "Tools" / "autotest" / "default_params" / "copter.parm"),
           "-I", str(n), "--sysid", str(1 + n), "--speedup", f"{speed:g}", "-w",
           "--serial0", f"udpclient:127.0.0.1:{offboard}", "--serial1", f"udpclient:127.0.0.1:{obs}",
           "--serial2", "none"]
    return AutopilotProcess(ARDUPILOT, cmd, run_dir, dict(os.environ), offboard_port=offboard,
                            observer_url=f"udpin:127.0.0.1:{obs}", system_id=1 + n, speed=speed)


class Relay:
    """UDP between the autopilot's offboard link and the app, on 127.0.0.1, with a switch to cut it.

    The autopilot sends to ``vehicle_port`` (bound here); datagrams go on to the app's ``app_port`` from
    a socket of our own, and the app's answers go back to wherever the autopilot last sent from. While
    ``cut`` is set both directions are dropped. Every SET_POSITION_TARGET_LOCAL_NED and COMMAND_LONG
    that reaches the vehicle and every COMMAND_ACK it answers is timed, parsed with pymavlink.
    """

    def __init__(self, vehicle_port: int, app_port: int) -> None:
        self.vehicle_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.vehicle_sock.bind(("127.0.0.1", vehicle_port))
        self.app_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.app_sock.bind(("127.0.0.1", 0))
        self.app_addr = ("127.0.0.1", app_port)
        self.vehicle_addr: tuple[str, int] | None = None
        self.cut = threading.Event()
        self.setpoint_wall_s: list[float] = []
        #: (wall s, MAV_CMD, param1) of every COMMAND_LONG that reached the vehicle
        self.commands: list[tuple[float, int, float]] = []
        #: (wall s, MAV_CMD, MAV_RESULT) of every COMMAND_ACK the vehicle sent the app
        self.acks: list[tuple[float, int, int]] = []
        #: wall s of every datagram from the vehicle with no MAVLink message in it (ArduPilot's boot text)
        self.junk_wall_s: list[float] = []
        self._parser = dialect.MAVLink(None)
        self._parser.robust_parsing = True
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="relay", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self.vehicle_sock, selectors.EVENT_READ)
        sel.register(self.app_sock, selectors.EVENT_READ)
        while not self._stop.is_set():
            for key, _ in sel.select(0.1):
                sock = key.fileobj
                try:
                    data, addr = sock.recvfrom(65535)  # type: ignore[union-attr]
                except OSError:
                    continue
                if self.cut.is_set():
                    continue
                if sock is self.vehicle_sock:
                    self.vehicle_addr = addr
                    if not self._record(data):
                        self.junk_wall_s.append(time.monotonic())
                    self._send(self.app_sock, data, self.app_addr)
                elif self.vehicle_addr is not None:
                    self._record(data)
                    self._send(self.vehicle_sock, data, self.vehicle_addr)
        sel.close()

    @staticmethod
    def _send(sock: socket.socket, data: bytes, addr: tuple[str, int]) -> None:
        try:
            sock.sendto(data, addr)
        except OSError:
            pass  # the other end is not listening (yet, or any more)

    def _record(self, data: bytes) -> bool:
        """Time what matters in one datagram; False when it holds no MAVLink message."""
        self._parser.buf, self._parser.buf_index, self._parser.expected_length = bytearray(), 0, 8
        msgs = [m for m in self._parser.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]
        for msg in msgs:
            kind = msg.get_type()
            if kind == "SET_POSITION_TARGET_LOCAL_NED":
                self.setpoint_wall_s.append(time.monotonic())
            elif kind == "COMMAND_LONG":
                self.commands.append((time.monotonic(), int(msg.command), float(msg.param1)))
            elif kind == "COMMAND_ACK":
                self.acks.append((time.monotonic(), int(msg.command), int(msg.result)))
        return bool(msgs)

    def setpoints_after(self, wall_s: float) -> list[float]:
        """Wall times of the setpoints that reached the vehicle after ``wall_s``."""
        return [t for t in self.setpoint_wall_s if t > wall_s]

    def close(self) -> None:
        """Stop and close both sockets."""
        self._stop.set()
        self._thread.join(2.0)
        self.vehicle_sock.close()
        self.app_sock.close()


@dataclass
class ModeChange:
    """The vehicle's mode or arming changed (seen in a HEARTBEAT)."""

    wall_s: float
    vehicle_s: float
    mode: str
    armed: bool


@dataclass
class Observed:
    """What the observer saw; read while it runs (lists only grow)."""

    mode: str = ""
    armed: bool = False
    vehicle_s: float = 0.0
    pos_ned_m: tuple[float, float, float] | None = None
    #: (wall s, vehicle s, NED position m, NED velocity m/s) of every LOCAL_POSITION_NED
    track: list[tuple[float, float, tuple[float, float, float], tuple[float, float, float]]] = field(
        default_factory=list)
    changes: list[ModeChange] = field(default_factory=list)
    #: (wall s, vehicle s, text) of every STATUSTEXT
    texts: list[tuple[float, float, str]] = field(default_factory=list)


class Observer:
    """A second MAVLink client (pymavlink mavutil, system 245) on the autopilot's other link.

    It sends its HEARTBEAT at 1 Hz (PX4 answers a link only once it hears one; ArduPilot streams only on
    request, so it asks for LOCAL_POSITION_NED at 20 Hz), records what it
    sees in ``seen`` and sends commands from its own thread (``command``).
    """

    def __init__(self, ap: AutopilotProcess) -> None:
        self.flavour = ap.flavour
        self.system_id = ap.system_id
        self.conn = mavutil.mavlink_connection(ap.observer_url, source_system=245, source_component=190,
                                               dialect="ardupilotmega")
        self.seen = Observed()
        self._jobs: queue.Queue[tuple[Callable[[], None], threading.Event]] = queue.Queue()
        self._acks: dict[int, int] = {}
        self._params: dict[str, float] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="observer", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        next_hb = 0.0
        next_rates = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                self.conn.mav.heartbeat_send(dialect.MAV_TYPE_GCS, dialect.MAV_AUTOPILOT_INVALID, 0, 0,
                                             dialect.MAV_STATE_ACTIVE)
                next_hb = now + 1.0
            if now >= next_rates and self.seen.mode:
                self._request_rates()
                next_rates = now + 5.0
            while not self._jobs.empty():
                job, done = self._jobs.get_nowait()
                job()
                done.set()
            msg = self.conn.recv_match(blocking=True, timeout=0.02)
            while msg is not None:
                self._on(msg)
                msg = self.conn.recv_match(blocking=False)

    def _request_rates(self) -> None:
        self.conn.mav.command_long_send(self.system_id, 1, dialect.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                        dialect.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 1e6 / 20.0, 0, 0, 0, 0, 0)

    def _on(self, msg: Any) -> None:
        if msg.get_srcSystem() != self.system_id or msg.get_srcComponent() != 1:
            return
        kind, s, now = msg.get_type(), self.seen, time.monotonic()
        if kind == "HEARTBEAT":
            mode = self.flavour.mode_name(int(msg.custom_mode))
            armed = bool(msg.base_mode & dialect.MAV_MODE_FLAG_SAFETY_ARMED)
            if (mode, armed) != (s.mode, s.armed):
                s.changes.append(ModeChange(now, s.vehicle_s, mode, armed))
            s.mode, s.armed = mode, armed
        elif kind == "LOCAL_POSITION_NED":
            s.vehicle_s = msg.time_boot_ms / 1000.0
            s.pos_ned_m = (msg.x, msg.y, msg.z)
            s.track.append((now, s.vehicle_s, s.pos_ned_m, (msg.vx, msg.vy, msg.vz)))
        elif kind == "STATUSTEXT":
            s.texts.append((now, s.vehicle_s, str(msg.text)))
        elif kind == "COMMAND_ACK":
            self._acks[int(msg.command)] = int(msg.result)
        elif kind == "PARAM_VALUE":
            self._params[str(msg.param_id)] = float(msg.param_value)

    def wait(self, pred: Callable[[Observed], bool], timeout_s: float, what: str) -> None:
        """Until ``pred(seen)``; AssertionError naming ``what`` after ``timeout_s`` wall seconds."""
        end = time.monotonic() + timeout_s
        while not pred(self.seen):
            if time.monotonic() > end:
                raise AssertionError(f"{what} not seen within {timeout_s:g} s wall (mode {self.seen.mode}, "
                                     f"armed {self.seen.armed}, position {self.seen.pos_ned_m}, "
                                     f"last texts {[t for _, _, t in self.seen.texts[-5:]]})")
            time.sleep(0.01)

    def wait_vehicle_s(self, duration_s: float, timeout_s: float) -> None:
        """Until ``duration_s`` more vehicle seconds have passed."""
        start = self.seen.vehicle_s
        self.wait(lambda s: s.vehicle_s >= start + duration_s, timeout_s, f"{duration_s:g} vehicle s")

    def command(self, command: int, *params: float, timeout_s: float = 5.0) -> int | None:
        """COMMAND_LONG to the autopilot, sent again every 0.5 s until its COMMAND_ACK; MAV_RESULT or None."""
        p = list(params) + [0.0] * (7 - len(params))
        self._acks.pop(command, None)
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            done = threading.Event()
            self._jobs.put((lambda: self.conn.mav.command_long_send(self.system_id, 1, command, 0, *p), done))
            done.wait(1.0)
            stop = time.monotonic() + 0.5
            while time.monotonic() < stop:
                if command in self._acks:
                    return self._acks[command]
                time.sleep(0.01)
        return None

    def param(self, name: str, timeout_s: float = 5.0) -> float:
        """The autopilot's parameter ``name`` (PARAM_REQUEST_READ, asked again every 0.5 s)."""
        self._params.pop(name, None)
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            done = threading.Event()
            self._jobs.put((lambda: self.conn.mav.param_request_read_send(self.system_id, 1, name.encode(), -1),
                            done))
            done.wait(1.0)
            stop = time.monotonic() + 0.5
            while time.monotonic() < stop:
                if name in self._params:
                    return self._params[name]
                time.sleep(0.01)
        raise AssertionError(f"parameter {name} not read within {timeout_s:g} s")

    def set_param(self, name: str, value: float, timeout_s: float = 10.0) -> None:
        """PARAM_SET ``name`` to ``value`` (REAL32), sent again every 0.5 s until its PARAM_VALUE echoes it."""
        self._params.pop(name, None)
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            done = threading.Event()
            self._jobs.put((lambda: self.conn.mav.param_set_send(self.system_id, 1, name.encode(), value,
                                                                 dialect.MAV_PARAM_TYPE_REAL32), done))
            done.wait(1.0)
            stop = time.monotonic() + 0.5
            while time.monotonic() < stop:
                if abs(self._params.get(name, math.nan) - value) < 1e-3:
                    return
                time.sleep(0.01)
        raise AssertionError(f"parameter {name} not set to {value:g} within {timeout_s:g} s")

    def set_mode(self, mode: str) -> int | None:
        """MAV_CMD_DO_SET_MODE to ``mode`` (the app's own encoding of the flavour's modes)."""
        return self.command(dialect.MAV_CMD_DO_SET_MODE, *self.flavour.mode_params(mode))

    def close(self) -> None:
        """Stop the thread and close the connection."""
        self._stop.set()
        self._thread.join(2.0)
        self.conn.close()


@dataclass
class AppRun:
    """``esaf2c-offboard`` as a child process (``python -m esaf2c_offboard``) in ``work_dir``."""

    args: list[str]
    work_dir: Path
    proc: subprocess.Popen[bytes] | None = None
    exit_code: int | None = None
    output: str = ""

    @property
    def summary_path(self) -> Path:
        return self.work_dir / "summary.json"

    def start(self) -> None:
        """Start the app; its stdout and stderr go to ``work_dir/app.log``."""
        self.work_dir.mkdir(parents=True, exist_ok=True)
        out = open(self.work_dir / "app.log", "wb")  # noqa: SIM115 - closed right after Popen
        cmd = [sys.executable, "-m", "esaf2c_offboard", *self.args, "--summary-json", str(self.summary_path),
               "--set", f'log.dir="{self.work_dir}"']
        self.proc = subprocess.Popen(cmd, cwd=REPO, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                                     start_new_session=True)
        out.close()

    def finish(self, timeout_s: float) -> dict[str, Any]:
        """Wait for the exit (SIGKILL after ``timeout_s`` wall s, then AssertionError); the summary JSON."""
        assert self.proc is not None
        try:
            self.exit_code = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError(f"the app did not exit within {timeout_s:g} s:\n{self.read_output()}") from None
        self.read_output()
        assert self.summary_path.exists(), f"no summary (exit {self.exit_code}):\n{self.output}"
        return json.loads(self.summary_path.read_text())

    def read_output(self) -> str:
        path = self.work_dir / "app.log"
        self.output = path.read_text(errors="replace") if path.exists() else ""
        return self.output

    def kill(self) -> None:
        """SIGKILL the app if it still runs (its own pid only)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5.0)


def max_drift_m(track: list[tuple[float, float, Any, Any]], t0_wall_s: float, t1_wall_s: float) -> float:
    """Largest distance (m) from the first position seen after ``t0_wall_s`` to any up to ``t1_wall_s``."""
    window = [p for w, _, p, _ in track if t0_wall_s <= w <= t1_wall_s]
    if not window:
        raise AssertionError("no position seen in the window")
    return max(math.dist(p, window[0]) for p in window)
