"""``esaf2c-study``: the offline study (``run``, ``tune``) and the benchmarks (``bench``)."""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

#: subcommand -> module that provides ``add_arguments(parser)`` and ``main(args) -> int``.
SUBCOMMANDS = {
    "run": ("sim_bridge.study", "fly the paper's cases for several controllers and seeds"),
    "tune": ("sim_bridge.tune", "search a controller's parameters with a fixed budget"),
    "bench": ("sim_bridge.bench", "measure the speed figures (medians, microseconds)"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="esaf2c-study", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        module = importlib.import_module(module_name)
        p = sub.add_parser(name, help=help_text, description=help_text)
        module.add_arguments(p)
        p.set_defaults(_module=module)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    return int(args._module.main(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
