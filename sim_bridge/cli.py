"""``esaf2c-study``: the offline study (``run``, ``tune``, ``identify``, ``floor``) and the speed figures (``bench``).

``run`` and ``tune`` are ``sim_bridge.study.cli``'s, ``bench`` is ``sim_bridge.bench.core``'s. This module
sits above both: the benches time the study, so the command that offers the two lives over them.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Callable

from sim_bridge.bench import core as bench
from sim_bridge.study.cli import (add_floor_arguments, add_identify_arguments, add_run_arguments, add_tune_arguments,
                                  floor_main, identify_main, run_main, tune_main)

#: subcommand -> (its options, its main, what it does)
SUBCOMMANDS: dict[str, tuple[Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], int], str]] = {
    "run": (add_run_arguments, run_main, "fly the paper's cases for several controllers and seeds"),
    "tune": (add_tune_arguments, tune_main, "search a controller's parameters with a fixed budget"),
    "identify": (add_identify_arguments, identify_main, "fit the vehicle's velocity response from flight logs"),
    "floor": (add_floor_arguments, floor_main, "the best a controller could do on the step (an optimised command)"),
    "bench": (bench.add_arguments, bench.main, "measure the speed figures (medians, microseconds)"),
}


def build_parser() -> argparse.ArgumentParser:
    """The command line with its subcommands."""
    parser = argparse.ArgumentParser(prog="esaf2c-study", description=__doc__.split("\n\n")[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (add_arguments, main, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        add_arguments(p)
        p.set_defaults(_main=main)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``esaf2c-study``."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    return int(args._main(args) or 0)
