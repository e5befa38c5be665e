"""Tuning speed for ``esaf2c-study bench``: the default robust tune of all four controllers.

``tune_robust_s``: wall time (s) of ``esaf2c-study tune --controller all`` at the config's defaults (budget
``tune.budget`` per axis, the case ``tune.case``, every plant of ``tune.plants``, a local Dask cluster of one
worker per core, its start included): the command in the shipped defaults' header (target <= 900 s on 2
cores). ``quick``: budget 2, the nominal plant only, 2 s runs: a smoke test of the path.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import tempfile
import time
from pathlib import Path

from sim_bridge.study.cli import add_tune_arguments, tune_main

#: the figures :func:`suite` returns (``esaf2c-study bench --only`` matches their names)
FIGURES = ("tune_robust_s",)


def suite(quick: bool) -> dict[str, float]:
    """``tune_robust_s`` (see the module docstring); ValueError if the tune fails."""
    with tempfile.TemporaryDirectory() as tmp:
        argv = ["--controller", "all", "--no-progress", "--out", str(Path(tmp) / "tuned.toml")]
        if quick:
            short = Path(tmp) / "study.toml"
            short.write_text("[timing]\nduration_s = 2.0\nsplit_s = 1.0\n")
            argv += ["--budget", "2", "--plants", "nominal", "--config", str(short)]
        parser = argparse.ArgumentParser(prog="esaf2c-study tune")
        add_tune_arguments(parser)
        args = parser.parse_args(argv)
        t0 = time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()):
            code = tune_main(args)
        wall_s = time.perf_counter() - t0
    if code != 0:
        raise ValueError(f"esaf2c-study tune {' '.join(argv)} exited {code}")
    return {"tune_robust_s": wall_s}
