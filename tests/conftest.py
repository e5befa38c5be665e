"""Suite-wide pytest options and fixtures: ``--runslow`` (or ``ESAF2C_RUNSLOW=1``) runs the tests marked ``slow``;
``--cpu-hog`` (or ``ESAF2C_TEST_HOG=1``) runs the tests marked ``timing`` beside a busy core.

Without ``--runslow`` a ``slow`` test is skipped, saying how to run it; the reliability runs read the same option
for their long forms (``rel_helpers.slow_enabled``).
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator

import pytest

# ------------------------------------------------------------------ CPU hog: the timing tests beside a busy core
#: the hog: spins until its parent (the test process) is gone or HOG_MAX_S wall seconds have passed, so no
#: hog outlives a killed pytest
HOG_MAX_S = 900.0
_HOG_CODE = ("import os, time\n"
             "parent, end = os.getppid(), time.monotonic() + {max_s}\n"
             "while os.getppid() == parent and time.monotonic() < end:\n"
             "    pass\n")


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--runslow", action="store_true", default=os.environ.get("ESAF2C_RUNSLOW") == "1",
                     help="run the long tests marked slow (also ESAF2C_RUNSLOW=1)")
    parser.addoption("--cpu-hog", action="store_true", default=False,
                     help="run each test marked 'timing' beside a busy process pinned to one core "
                          "(or set ESAF2C_TEST_HOG=1)")


def hog_enabled(config: pytest.Config) -> bool:
    """True when the timing tests run beside a CPU hog: ``--cpu-hog`` or ``ESAF2C_TEST_HOG=1``."""
    return bool(config.getoption("--cpu-hog")) or os.environ.get("ESAF2C_TEST_HOG") == "1"


def start_cpu_hog() -> subprocess.Popen[bytes]:
    """A busy Python process pinned (where the OS allows) to the last core this process may run on."""
    proc = subprocess.Popen([sys.executable, "-c", _HOG_CODE.format(max_s=HOG_MAX_S)],
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(proc.pid, {max(os.sched_getaffinity(0))})
    return proc


def stop_cpu_hog(proc: subprocess.Popen[bytes]) -> None:
    """Kill the hog and reap it (bounded)."""
    proc.kill()
    proc.wait(timeout=10)


@pytest.fixture
def cpu_hog() -> Iterator[subprocess.Popen[bytes]]:
    """A busy process on one core for the duration of the test (see :func:`start_cpu_hog`)."""
    proc = start_cpu_hog()
    try:
        yield proc
    finally:
        stop_cpu_hog(proc)


@pytest.fixture(autouse=True)
def _hog_beside_timing_tests(request: pytest.FixtureRequest) -> Iterator[None]:
    """With ``--cpu-hog``, every test marked ``timing`` runs beside :func:`cpu_hog`."""
    if hog_enabled(request.config) and request.node.get_closest_marker("timing") is not None:
        request.getfixturevalue("cpu_hog")
    yield


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption("--runslow"):
        return
    skip = pytest.mark.skip(reason="long run: --runslow or ESAF2C_RUNSLOW=1")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)
