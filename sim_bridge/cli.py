"""``esaf2c-study``: the offline study (``run``, ``tune``, ``identify``, ``floor``) and the speed figures (``bench``).

``run`` and ``tune`` are ``sim_bridge.study.cli``'s, ``bench`` is ``sim_bridge.bench.core``'s. This module
sits above both: the benches time the study, so the command that offers the two lives over them. It needs
the ``[study]`` extra: without it, it exits 2 with one line naming the extra, before importing either.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable

from esaf2c_offboard.extras import MissingExtra, require_extra

Subcommands = dict[str, tuple[Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], int], str]]


def subcommands() -> Subcommands:
    """Subcommand -> (its options, its main, what it does); imports the study, so call it with the extra present."""
    from sim_bridge.bench import core as bench
    from sim_bridge.study.cli import (
        add_floor_arguments,
        add_identify_arguments,
        add_run_arguments,
        add_tune_arguments,
        floor_main,
        identify_main,
        run_main,
        tune_main,
    )

    return {
        "run": (add_run_arguments, run_main, "fly the paper's cases for several controllers and seeds"),
        "tune": (add_tune_arguments, tune_main, "search a controller's parameters with a fixed budget"),
        "identify": (add_identify_arguments, identify_main, "fit the vehicle's velocity response from flight logs"),
        "floor": (add_floor_arguments, floor_main, "the best a controller could do on the step (an optimised command)"),
        "bench": (bench.add_arguments, bench.main, "measure the speed figures (medians of repeats, microseconds)"),
    }


def build_parser() -> argparse.ArgumentParser:
    """The command line with its subcommands."""
    parser = argparse.ArgumentParser(prog="esaf2c-study", description=__doc__.split("\n\n")[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (add_arguments, main, help_text) in subcommands().items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        add_arguments(p)
        p.set_defaults(command_main=main)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``esaf2c-study``; exit 2 with one line on stderr when the ``[study]`` extra is not installed."""
    try:
        require_extra("study", "esaf2c-study")
    except MissingExtra as exc:
        sys.stderr.write(f"{exc}\n")
        return 2
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    return int(args.command_main(args) or 0)
