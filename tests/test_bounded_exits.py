"""Every wait bounded, every exit defined (#26): the real app (``esaf2c-offboard`` as a subprocess) against a small
vehicle or forger socket in the test, over real UDP on 127.0.0.1; signals sent with ``os.kill``. The tests decide
on what the fake vehicle saw, exit codes and the summary, never on a sleep."""

from __future__ import annotations

import json
import math
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Self

from pymavlink.dialects.v20 import common as mavlink2

from esaf2c_offboard.link.autopilot import PX4
from esaf2c_offboard.link.wire import parse_datagram
from sim_bridge.sitl.pytest_plugin import free_udp_port

#: wall s any one app run may take before the test gives up on it (the process is then killed and the test fails)
RUN_BOUND_S = 60.0


class FakeVehicle:
    """A PX4-like vehicle (system 1) in a thread: HEARTBEAT with the mode and arming it was told, every COMMAND_LONG
    acked, LOCAL_POSITION_NED at 1 m altitude that never lands (landed state in air). ``forge``: instead, only
    forged traffic: heartbeats claiming OFFBOARD and armed, NaN and absurd positions whose clock stops, mutated
    frames. ``seen`` holds every message type it received and the modes it was asked for; ``freeze`` stops its
    clock (its positions keep coming, their time_boot_ms no longer advances)."""

    def __init__(self, app_port: int, *, forge: bool = False, positions: bool = True) -> None:
        self.target = ("127.0.0.1", app_port)
        self.forge, self.positions = forge, positions
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.seen: list[str] = []
        self.modes: list[str] = []
        self.custom_mode, self.armed = PX4.custom_mode("POSCTL"), False
        self.freeze = False
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> Self:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(5.0)
        self.sock.close()

    def _run(self) -> None:
        out = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        rx = mavlink2.MAVLink(None)
        rx.robust_parsing = True
        names = {v: k for k, v in ((m, PX4.custom_mode(m)) for m in ("POSCTL", "OFFBOARD", "LAND", "HOLD"))}
        t0, k, boot_ms = time.monotonic(), 0, 0
        end = t0 + RUN_BOUND_S
        while not self.stop.is_set() and time.monotonic() < end:
            k += 1
            if not self.freeze:
                boot_ms = 1000 if self.forge else int((time.monotonic() - t0) * 1000)
            frames = []
            if self.forge:
                offboard = PX4.custom_mode("OFFBOARD")
                frames.append(mavlink2.MAVLink_heartbeat_message(2, 12, 128 | 1, offboard, 4, 3).pack(out))
                pos = (math.nan, 0.0, -1.0) if k % 2 else (1e9, -1e9, 1e9)
                frames.append(mavlink2.MAVLink_local_position_ned_message(boot_ms, *pos, 0.0, 0.0, 0.0).pack(out))
                mutated = bytearray(frames[-1])
                mutated[k % len(mutated)] ^= 0x5A
                frames.append(bytes(mutated))
            else:
                base = 1 | (128 if self.armed else 0)
                frames.append(mavlink2.MAVLink_heartbeat_message(2, 12, base, self.custom_mode, 4, 3).pack(out))
                frames.append(mavlink2.MAVLink_extended_sys_state_message(0, 2).pack(out))   # in air, forever
                if self.positions:
                    frames.append(mavlink2.MAVLink_local_position_ned_message(boot_ms, 0.0, 0.0, -1.0, 0.0, 0.0,
                                                                              0.0).pack(out))
            for f in frames:
                self.sock.sendto(f, self.target)
            if select.select([self.sock], [], [], 0.02)[0]:
                data, _ = self.sock.recvfrom(4096)
                for m in parse_datagram(rx, data)[0]:
                    self.seen.append(m.get_type())
                    if m.get_type() != "COMMAND_LONG":
                        continue
                    if m.command == mavlink2.MAV_CMD_DO_SET_MODE and not self.forge:
                        self.custom_mode = (int(m.param2) << 16) | (int(m.param3) << 24)
                        self.modes.append(names.get(self.custom_mode, str(self.custom_mode)))
                    elif m.command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM and not self.forge:
                        self.armed = m.param1 == 1.0
                    ack = mavlink2.MAVLink_command_ack_message(m.command, mavlink2.MAV_RESULT_ACCEPTED, 0, 0, 0, 0)
                    self.sock.sendto(ack.pack(out), self.target)




def start_app(port: int, tmp_path: Path, *sets: str) -> subprocess.Popen[bytes]:
    args = [sys.executable, "-c", "import sys; from esaf2c_offboard.cli import main; sys.exit(main())", "--url", f"udpin://127.0.0.1:{port}",
            "--summary-json", str(tmp_path / "summary.json"), "--set", 'log.dir=""',
            "--set", "mission.points=[{x_m=0.0, y_m=0.0, alt_m=1.0, hold_s=1.0}]"]
    for s in sets:
        args += ["--set", s]
    return subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def finish(app: subprocess.Popen[bytes], bound_s: float) -> tuple[int, float]:
    """The app's exit code and wall s until it exited, within ``bound_s`` (else it is killed and this fails)."""
    t0 = time.monotonic()
    try:
        code = app.wait(bound_s)
    except subprocess.TimeoutExpired:
        app.kill()
        app.wait()
        raise AssertionError(f"the app did not exit within {bound_s:g} s") from None
    return code, time.monotonic() - t0


def until(pred, what: str) -> None:
    """Wait (wall-bounded) for the fake vehicle to see what ``pred`` checks."""
    end = time.monotonic() + RUN_BOUND_S
    while not pred():
        if time.monotonic() > end:
            raise AssertionError(f"never saw {what}")
        time.sleep(0.01)


def summary(tmp_path: Path) -> dict:
    return json.loads((tmp_path / "summary.json").read_text())


def test_forged_traffic_only_exits_1_within_the_position_timeout_and_30_s_never_arming(tmp_path):
    port = free_udp_port()
    with FakeVehicle(port, forge=True) as forger:
        t0 = time.monotonic()
        app = start_app(port, tmp_path, "vehicle.position_timeout_s=3.0")
        code, _ = finish(app, 3.0 + 30.0)
        wall = time.monotonic() - t0
    assert code == 1 and wall < 33.0
    assert summary(tmp_path)["exit"] == "no valid LOCAL_POSITION_NED within 3 s"
    assert "SET_POSITION_TARGET_LOCAL_NED" not in forger.seen and summary(tmp_path)["landed"] is False


def test_sigterm_before_arming_exits_at_once(tmp_path):
    port = free_udp_port()
    with FakeVehicle(port, positions=False) as vehicle:
        app = start_app(port, tmp_path, "vehicle.position_timeout_s=600.0")
        until(lambda: "COMMAND_LONG" in vehicle.seen, "the app's message-rate requests")   # past the connect
        os.kill(app.pid, signal.SIGTERM)
        code, _ = finish(app, 10.0)
    assert code == 1 and summary(tmp_path)["exit"] == "signal:SIGTERM"
    assert not vehicle.armed and vehicle.modes == []


def test_a_landing_the_vehicle_never_confirms_ends_after_land_timeout_saying_what_was_seen(tmp_path):
    port = free_udp_port()
    with FakeVehicle(port) as vehicle:
        app = start_app(port, tmp_path, "vehicle.land_timeout_s=2.0", "vehicle.prestream_s=0.2")
        code, _ = finish(app, RUN_BOUND_S)
        err = app.stderr.read().decode() if app.stderr else ""
    s = summary(tmp_path)
    assert code == 1 and not s["landed"] and s["failsafe"] is None
    assert s["exit"].startswith("not landed within vehicle.land_timeout_s = 2 s (last seen: mode LAND, armed True")
    assert "altitude 1.00 m" in s["exit"] and "MAV_LANDED_STATE_IN_AIR" in s["exit"]
    assert vehicle.modes[-1] == "LAND" and vehicle.armed and "autopilot's own failsafe" in err


def test_a_second_signal_while_landing_exits_at_once(tmp_path):
    port = free_udp_port()
    with FakeVehicle(port) as vehicle:
        app = start_app(port, tmp_path, "vehicle.land_timeout_s=600.0", "vehicle.prestream_s=0.2",
                        "mission.points=[{x_m=0.0, y_m=0.0, alt_m=1.0, hold_s=600.0}]")
        until(lambda: vehicle.armed and vehicle.seen.count("SET_POSITION_TARGET_LOCAL_NED") > 50, "the app flying")
        os.kill(app.pid, signal.SIGTERM)
        until(lambda: "LAND" in vehicle.modes, "the landing asked for")
        os.kill(app.pid, signal.SIGTERM)
        code, _ = finish(app, 10.0)
    s = summary(tmp_path)
    assert code == 1 and s["exit"] == "signal:SIGTERM" and s["failsafe"] == "signal:SIGTERM" and not s["landed"]


def test_a_vehicle_clock_that_stops_in_flight_ends_the_mission_on_the_stale_failsafe(tmp_path):
    port = free_udp_port()
    with FakeVehicle(port) as vehicle:
        app = start_app(port, tmp_path, "vehicle.prestream_s=0.2", "vehicle.land_timeout_s=2.0",
                        "mission.points=[{x_m=0.0, y_m=0.0, alt_m=1.0, hold_s=600.0}]")
        until(lambda: vehicle.armed and vehicle.seen.count("SET_POSITION_TARGET_LOCAL_NED") > 50, "the app flying")
        vehicle.freeze = True
        code, _ = finish(app, 30.0)
    s = summary(tmp_path)
    assert code == 1 and s["failsafe"] == "stale_position" and s["failsafes"] == ["stale_position"]
    assert vehicle.modes[-1] == "HOLD"                                     # failsafe.stale_action
