"""Suite-wide options: ``--runslow`` (or ``ESAF2C_RUNSLOW=1``) runs the tests marked ``slow``.

Without it a ``slow`` test is skipped, saying how to run it; the reliability runs read the same option
for their long forms (``rel_helpers.slow_enabled``).
"""

from __future__ import annotations

import os

import pytest


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--runslow", action="store_true", default=os.environ.get("ESAF2C_RUNSLOW") == "1",
                     help="run the long tests marked slow (also ESAF2C_RUNSLOW=1)")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption("--runslow"):
        return
    skip = pytest.mark.skip(reason="long run: --runslow or ESAF2C_RUNSLOW=1")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)
