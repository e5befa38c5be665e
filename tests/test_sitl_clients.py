"""Clients no one here wrote fly the SITL over UDP: MAVSDK 4, a pymavlink mavutil script, MAVProxy."""

from __future__ import annotations

import asyncio
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common

from esaf2c_offboard.link.wire import parse_datagram
from sim_bridge.sitl.pytest_plugin import free_udp_port


async def _until(get, pred, timeout_s: float):
    """Poll an async getter until ``pred(value)``; TimeoutError after ``timeout_s`` wall seconds."""
    end = time.monotonic() + timeout_s
    while True:
        value = await get()
        if pred(value):
            return value
        if time.monotonic() > end:
            raise TimeoutError(f"last value {value!r}")
        await asyncio.sleep(0.05)


def test_mavsdk_flies_an_offboard_velocity_mission(sitl_vehicle) -> None:
    mavsdk = pytest.importorskip("mavsdk.asyncio")
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw
    from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync

    # pace "wall": this script sets a velocity once and MAVSDK resends it at 20 Hz, it does not answer each position
    sitl = sitl_vehicle(speed=4.0, pace="wall", rules={"prearm_delay_s": 0.5})

    async def fly() -> None:
        cfg = mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION)
        async with mavsdk.Mavsdk(cfg) as m:
            await m.add_any_connection(sitl.url)
            system = await m.first_autopilot(timeout_s=10)
            assert system is not None
            tel, act, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
            await _until(tel.health, lambda h: h.is_armable and h.is_local_position_ok, 5.0)
            await act.arm()
            await _until(tel.armed, bool, 3.0)
            await off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, -1.0, 0.0))
            await off.start()
            await _until(tel.flight_mode, lambda f: f == FlightMode.OFFBOARD, 3.0)
            pv = await _until(tel.position_velocity_ned, lambda p: p.position.down_m < -1.5, 5.0)
            await off.set_velocity_ned(VelocityNedYaw(1.0, 0.0, 0.0, 0.0))
            pv = await _until(tel.position_velocity_ned, lambda p: p.position.north_m > 2.0, 5.0)
            assert pv.velocity.north_m_s == pytest.approx(1.0, abs=0.2)
            assert pv.position.north_m == pytest.approx(sitl.state().pos_ned_m[0], abs=0.5)
            await off.stop()
            await _until(tel.flight_mode, lambda f: f == FlightMode.HOLD, 3.0)
            await act.land()
            await _until(tel.flight_mode, lambda f: f == FlightMode.LAND, 3.0)
            await _until(tel.landed_state, lambda s: s.name == "ON_GROUND", 10.0)
            await act.disarm()
            await _until(tel.armed, lambda a: not a, 3.0)
            del off, act, tel

    asyncio.run(fly())
    st = sitl.state()
    assert st.landed and not st.armed and st.pos_ned_m[0] > 2.0


MAVUTIL_SCRIPT = r"""
import sys
from pymavlink import mavutil
port = int(sys.argv[1])
m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
assert m.wait_heartbeat(timeout=5) is not None and m.target_system == 1
def command(cmd, *p):
    p = list(p) + [0] * (7 - len(p))
    m.mav.command_long_send(1, 1, cmd, 0, *p)
    ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=3, condition=f"COMMAND_ACK.command=={cmd}")
    return None if ack is None else ack.result
assert command(400, 1) == 0, "arm"
m.motors_armed_wait()
assert command(22, 0, 0, 0, float("nan"), float("nan"), float("nan"), 488.0 + 2.0) == 0, "takeoff"
lp = m.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=10, condition="LOCAL_POSITION_NED.z < -1.8")
assert lp is not None, "climb"
assert command(21) == 0, "land"
m.motors_disarmed_wait()
print("flown", round(-lp.z, 2))
"""


def test_pymavlink_mavutil_script_arms_takes_off_lands(sitl_vehicle) -> None:
    sitl = sitl_vehicle(speed=10.0, rules={"prearm_delay_s": 0.0})
    out = subprocess.run([sys.executable, "-c", MAVUTIL_SCRIPT, str(sitl.config.remote_port)],
                         capture_output=True, text=True, timeout=60, cwd=Path(__file__).parent)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.startswith("flown")
    st = sitl.state()
    assert st.landed and not st.armed


def test_mavproxy_relays_the_vehicle_to_a_second_port(sitl_vehicle, tmp_path: Path) -> None:
    mavproxy = shutil.which("mavproxy.py")
    if mavproxy is None:
        pytest.skip("MAVProxy is not installed (pip install MAVProxy)")
    sitl = sitl_vehicle(speed=4.0, rules={"prearm_delay_s": 0.0})
    out_port = free_udp_port()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", out_port))
    sock.settimeout(0.5)
    proc = subprocess.Popen([mavproxy, f"--master=udpin:127.0.0.1:{sitl.config.remote_port}",
                             f"--out=udp:127.0.0.1:{out_port}", "--daemon", "--non-interactive",
                             "--default-modules=", "--state-basedir", str(tmp_path)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp_path)
    try:
        parser = common.MAVLink(None)
        parser.robust_parsing = True
        relay = None
        end = time.monotonic() + 30.0
        heartbeat = None
        while heartbeat is None and time.monotonic() < end:
            try:
                data, relay = sock.recvfrom(65535)
            except TimeoutError:
                continue
            for msg in parse_datagram(parser, data)[0]:
                if msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == 1:
                    heartbeat = msg
        assert heartbeat is not None and heartbeat.autopilot == 12
        gcs = common.MAVLink(None, srcSystem=255, srcComponent=190)
        frame = common.MAVLink_command_long_message(1, 1, 21, 0, 0, 0, 0, 0, 0, 0, 0).pack(gcs)
        ack = None
        end = time.monotonic() + 10.0
        while ack is None and time.monotonic() < end:
            sock.sendto(frame, relay)
            try:
                data = sock.recv(65535)
            except TimeoutError:
                continue
            ack = next((m for m in parse_datagram(parser, data)[0] if m.get_type() == "COMMAND_ACK"), None)
        assert ack is not None and ack.command == 21 and ack.result == 0
        assert sitl.state().mode == "LAND"
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
        sock.close()


def test_the_fixture_example_in_the_docs_runs(sitl_vehicle) -> None:
    text = (Path(__file__).parent.parent / "docs" / "sitl.md").read_text()
    code = text.split("```python\n", 1)[1].split("```", 1)[0]
    assert len(code.strip().splitlines()) <= 12
    namespace: dict = {}
    exec(compile(code, "docs/sitl.md", "exec"), namespace)
    namespace["test_vehicle_arms"](sitl_vehicle)
