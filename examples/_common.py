"""What the examples share: their command line (the URL, a config, ``--set``) and how they end."""

from __future__ import annotations

import argparse
import sys

from esaf2c_offboard.api import Vehicle
from esaf2c_offboard.log import format_summary


def parser(description: str) -> argparse.ArgumentParser:
    """The examples' arguments: the vehicle's URL, ``-c`` a TOML config, ``--set`` overrides as the CLI's."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("url", nargs="?", default="udpin://0.0.0.0:14540", help="connection string (PX4 SITL's default)")
    p.add_argument("-c", "--config", help="config TOML (default: the built-in defaults)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE")
    return p


def connect(args: argparse.Namespace) -> Vehicle:
    """The vehicle the arguments name (``async with`` it)."""
    return Vehicle.connect(args.url, args.config, overrides=args.overrides)


def report(v: Vehicle) -> None:
    """Print the flight's summary and exit with its code (0: flown and landed)."""
    print(format_summary(v.result.summary))
    sys.exit(v.result.exit_code)
