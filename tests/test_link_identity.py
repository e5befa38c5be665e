"""Vehicle identity over real UDP on 127.0.0.1: the SITL as the real vehicle, a forger with its ids beside it."""

from __future__ import annotations

import asyncio
import subprocess
import sys
import time

import pytest

from esaf2c_offboard.config import load_config
from esaf2c_offboard.flight import Flight
from esaf2c_offboard.link.mavlink import MavlinkLink
from esaf2c_offboard.link.url import format_address, parse_address
from forger import Forger


def _port(url: str) -> int:
    return int(url.rsplit(":", 1)[1])


def test_forger_heard_first_beside_the_sitl_is_a_conflict_naming_both_addresses(sitl_vehicle):
    sitl = sitl_vehicle(lockstep=True)
    vehicle = format_address(sitl.vehicle_address)

    async def go():
        link = MavlinkLink(sitl.url)
        await link.open()
        forger = Forger(link.local_port)
        forger.claim()
        connecting = asyncio.create_task(link.connect(5.0))
        while link.vehicle_source is None:       # the forger's HEARTBEAT locked the link
            await asyncio.sleep(0.005)
        sitl.advance(0.3)                        # the real vehicle speaks: its streams claim the same system
        await asyncio.wait_for(connecting, 5.0)  # the conflict ends the identity window at once
        await link.close()
        forger.close()
        return link, forger.address

    link, forger = asyncio.run(go())
    line = link.state.source_conflict
    assert line is not None and "\n" not in line
    assert f"{forger} (heard first) and {vehicle}" in line
    assert 'link.vehicle_address = "HOST:PORT"' in line and "link.signing_key" in line
    assert link.vehicle_source == forger and link.state.counters.foreign_source > 0



@pytest.mark.parametrize("target_system", [0, 1])
def test_another_vehicle_heard_first_is_a_conflict_unless_target_system_names_ours(sitl_vehicle, target_system):
    """An autopilot of system 2 heard first beside the SITL (system 1): with ``link.target_system`` 0 (the first
    heard) which vehicle is meant is a guess, one line names both and the setting; with 1 the SITL is locked."""
    sitl = sitl_vehicle(lockstep=True)
    vehicle = format_address(sitl.vehicle_address)

    async def go():
        link = MavlinkLink(sitl.url, target_system=target_system)
        await link.open()
        other = Forger(link.local_port, system=2)
        other.claim()
        connecting = asyncio.create_task(link.connect(5.0))
        while link.state.counters.datagrams < 2:   # the other vehicle's HEARTBEAT and position are in
            await asyncio.sleep(0.005)
        sitl.advance(0.3)
        while not connecting.done():
            other.claim()                          # it goes on sending beside the SITL
            sitl.advance(0.1)
            await asyncio.sleep(0.005)
        await connecting
        await link.close()
        other.close()
        return link, other.address

    link, other = asyncio.run(go())
    line = link.state.source_conflict
    if target_system == 0:
        assert line == (f"two vehicles on this link: system 2 at {other} (heard first) and system 1 at {vehicle}; "
                        "set link.target_system to the one to fly")
        assert link.vehicle_source == other
    else:
        assert line is None and link.vehicle_source == vehicle
        assert link.state.counters.foreign_address > 0

def test_with_vehicle_address_the_real_vehicle_flies_and_lands_beside_a_forger(sitl_vehicle):
    sitl = sitl_vehicle(autopilot="px4", speed=5.0)
    vehicle = format_address(sitl.vehicle_address)
    cfg = load_config(None, [f'link.url="{sitl.url}"', 'log.dir=""', "link.connect_timeout_s=5.0",
                             f'link.vehicle_address="{vehicle}"', "failsafe.position_max_age_s=1.0",
                             "mission.points=[{x_m=0.3, y_m=0.2, alt_m=1.0, hold_s=3.0}]"])

    async def go():
        link = MavlinkLink(cfg.link.url, vehicle_address=cfg.link.vehicle_address,
                           limits=cfg.vehicle.velocity_limits())
        await link.open()
        forger = Forger(link.local_port)
        claiming = asyncio.create_task(forger.keep_claiming())
        try:
            result = await asyncio.wait_for(Flight(cfg, link).run(), 40.0)
        finally:
            claiming.cancel()
            await link.close()
            forger.close()
        return result, link

    result, link = asyncio.run(go())
    assert result.exit_code == 0 and result.landed, result.exit_reason
    assert link.vehicle_source == vehicle and link.state.source_conflict is None
    c = link.state.counters
    assert c.foreign_source > 100 and c.rejected_jump == 0   # the forger's 50 m away track never reached the track
    assert sitl.counters["setpoints_accepted"] > 100 and sitl.state().landed


def test_vehicle_address_that_never_speaks_times_out_naming_it():
    async def go():
        link = MavlinkLink("udpin://127.0.0.1:0", vehicle_address="127.0.0.1:9")
        await link.open()
        forger = Forger(link.local_port)
        forger.claim()
        try:
            with pytest.raises(TimeoutError, match=r"from 127\.0\.0\.1:9 \(link\.vehicle_address\)"):
                await link.connect(0.3)
        finally:
            await link.close()
            forger.close()
        return link.state.counters

    c = asyncio.run(go())
    assert c.foreign_address == 2 and c.foreign_source == 0 and c.messages == 0


@pytest.mark.parametrize(("text", "problem"), [("localhost:14580", "not an IP address"), ("127.0.0.1", "HOST:PORT"),
                                               ("127.0.0.1:0", "outside 1-65535"), ("127.0.0.1:x", "not a number")])
def test_vehicle_address_must_be_an_ip_and_a_port(text, problem):
    with pytest.raises(ValueError, match=problem):
        parse_address(text)


def test_vehicle_address_reads_as_a_datagrams_source():
    assert parse_address("127.0.0.1:14580") == ("127.0.0.1", 14580)
    assert format_address(parse_address("[::1]:14580")) == "[::1]:14580"


def test_mavsdk_backend_refuses_when_a_forger_claims_the_vehicle_in_its_identity_window(sitl_vehicle):
    from esaf2c_offboard.link.mavsdk_link import MavsdkLink

    sitl = sitl_vehicle(autopilot="px4", speed=5.0)

    async def go():
        link = MavsdkLink(sitl.url)
        await link.open()
        forger = Forger(_port(sitl.url))
        claiming = asyncio.create_task(forger.keep_claiming())
        try:
            await link.connect(10.0)
        finally:
            claiming.cancel()
            await link.close()
            forger.close()
        return link, forger.address

    link, forger = asyncio.run(go())
    line = link.state.source_conflict
    assert line is not None and forger in line and format_address(sitl.vehicle_address) in line
    assert 'link.backend = "pymavlink"' in line


def _cli(url: str, *sets: str) -> list[str]:
    cmd = [sys.executable, "-m", "esaf2c_offboard", "--url", url, "--set", 'log.dir=""',
           "--set", "link.connect_timeout_s=20.0",
           "--set", "mission.points=[{x_m=0.3, y_m=0.2, alt_m=1.0, hold_s=2.0}]"]
    for s in sets:
        cmd += ["--set", s]
    return cmd


def _end(app: subprocess.Popen[str], forger: Forger) -> None:
    """Kill the app if it still runs (its own pid), and close the forger's socket."""
    if app.poll() is None:
        app.kill()
        app.communicate()
    forger.close()


def test_the_cli_refuses_to_fly_when_a_forger_is_heard_first_beside_the_sitl(sitl_vehicle):
    """A forger claims the vehicle until the app answers it (the app locked to it, or gave up), then the lockstep
    SITL speaks: exit 1 before arming, one line naming both addresses and link.vehicle_address."""
    sitl = sitl_vehicle(lockstep=True)
    vehicle = format_address(sitl.vehicle_address)
    forger = Forger(_port(sitl.url))
    forger.sock.settimeout(0.02)
    app = subprocess.Popen(_cli(sitl.url), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 90.0
    try:
        while time.monotonic() < deadline and app.poll() is None:   # until the app's first datagram reaches it
            forger.claim()
            try:
                forger.sock.recv(4096)
                break
            except TimeoutError:
                continue
        while app.poll() is None and time.monotonic() < deadline:
            sitl.advance(0.1)
        out, err = app.communicate(timeout=max(deadline - time.monotonic(), 1.0))
    finally:
        _end(app, forger)
    assert app.returncode == 1, err[-2000:]
    conflict = [line for line in out.splitlines() if "heard first" in line]
    assert conflict, out
    assert forger.address in conflict[0] and vehicle in conflict[0]
    assert "link.vehicle_address" in conflict[0]
    assert sitl.counters.get("setpoints_accepted", 0) == 0 and not sitl.state().armed


def test_the_cli_with_vehicle_address_flies_and_lands_beside_a_forger(sitl_vehicle):
    sitl = sitl_vehicle(autopilot="px4", speed=5.0)
    forger = Forger(_port(sitl.url))
    app = subprocess.Popen(_cli(sitl.url, f'link.vehicle_address="{format_address(sitl.vehicle_address)}"'),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 90.0
    try:
        while app.poll() is None and time.monotonic() < deadline:
            forger.claim()
            time.sleep(0.02)                     # the forger's pace, not a decision
        out, err = app.communicate(timeout=max(deadline - time.monotonic(), 1.0))
    finally:
        _end(app, forger)
    assert app.returncode == 0, err[-2000:]
    assert "landed yes" in out
    assert sitl.state().landed and forger.sent > 100
