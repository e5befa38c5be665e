"""The flight's phases and its failsafe actions, as enums whose values are the words of the log, summary and config.

Both are ``enum.StrEnum``: a member is the string it stands for, so the CSV's ``phase`` column, the
summary and the config's ``failsafe.*_action`` keys read the same words as before there were enums.
"""

from __future__ import annotations

from enum import StrEnum


class Phase(StrEnum):
    """Where a flight is, in the order a flight passes them; then where a failsafe leaves it.

    A logged step's phase is ``TAKEOFF`` or ``CONTROL``, or ``STALE`` while the position is too old (the flight itself
    stays in ``CONTROL`` then, streaming zero velocity).
    """

    CONNECT = "connect"              # waiting for the vehicle's HEARTBEAT, asking for its message rates
    WAIT_POSITION = "wait_position"  # waiting for a valid LOCAL_POSITION_NED
    PRESTREAM = "prestream"          # PX4: zero setpoints before OFFBOARD is asked for
    ARMING = "arming"                # OFFBOARD / GUIDED and arming, zero setpoints streamed (PX4)
    ARMING_QUIET = "arming_quiet"    # the same without setpoints (ArduCopter takes off on a command)
    TAKEOFF = "takeoff"              # climbing to the first altitude (ArduCopter: NAV_TAKEOFF; PX4: the controllers)
    CONTROL = "control"              # the controllers fly the mission
    LAND = "land"                    # landing, then disarming
    FAILSAFE = "failsafe"            # a failsafe tripped; its action follows
    HOLD = "hold"                    # the autopilot holds the vehicle (HOLD / LOITER)
    WAIT_MODE = "wait_mode"          # zero setpoints until the pilot hands OFFBOARD / GUIDED back
    RELEASED = "released"            # commanding nothing: the pilot or the autopilot has the vehicle
    STALE = "stale"                  # a logged step while the position is stale (see above)
    SEPARATION = "separation"        # a swarm's logged step braking for the separation guard (docs/swarm.md)


class Action(StrEnum):
    """What the app does when a failsafe trips; the config's ``failsafe.*`` keys name the ones they allow."""

    LAND = "land"        # land and wait until landed
    HOLD = "hold"        # switch to the autopilot's hold mode (HOLD / LOITER)
    RELEASE = "release"  # stop commanding at once (the pilot took the mode)
    EXIT = "exit"        # end the flight, command nothing more
    WAIT = "wait"        # a rebooted vehicle: command nothing until the pilot hands it back
    SHIFT = "shift"      # a position reset: move the reference by the reset's jump and fly on
