"""The lean install: the app and the SITL need none of the study's packages; the study says which extra it needs."""

from __future__ import annotations

import importlib.metadata
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from esaf2c_offboard.extras import EXTRAS, MissingExtra, require, require_extra

ROOT = Path(__file__).resolve().parents[1]
STUDY_ONLY = ("dask", "distributed", "matplotlib", "tqdm", "pyulog", "cmaes")

#: a ``sitecustomize`` that refuses the study's packages in every Python started with it on the path (the SITL
#: child the app starts inherits it), as if they were not installed
BLOCKER = f"""
import sys


class _Refuse:
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in {STUDY_ONLY!r}:
            raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
        return None


sys.meta_path.insert(0, _Refuse())
"""


def project_name(requirement: str) -> str:
    """``"dask[distributed]>=2024.8; extra == 'study'"`` -> ``"dask"`` (lower case)."""
    match = re.match(r"[A-Za-z0-9._-]+", requirement)
    assert match is not None, requirement
    return match.group(0).lower().replace("_", "-")


@pytest.fixture
def without_study(tmp_path: Path) -> dict[str, str]:
    """An environment in which Python (and every child it starts) cannot import the study's packages."""
    site = tmp_path / "block"
    site.mkdir()
    (site / "sitecustomize.py").write_text(BLOCKER, encoding="utf-8")
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(site), str(ROOT)])
    probe = subprocess.run([sys.executable, "-c", "import matplotlib"], check=False, env=env, capture_output=True,
                           timeout=30)
    assert probe.returncode != 0, "the blocker did not block"
    return env


def test_the_base_requirements_hold_none_of_the_study_packages():
    requires = importlib.metadata.requires("esaf2c-offboard") or []
    base = {project_name(r) for r in requires if "extra ==" not in r}
    assert base == {"numpy", "scipy", "pymavlink", "mavsdk", "tomli-w", "fastcrc", "uvloop"}
    assert not base & set(STUDY_ONLY)


def test_the_study_extra_brings_the_study_packages_and_the_test_extra_includes_it():
    requires = importlib.metadata.requires("esaf2c-offboard") or []
    study = {project_name(r) for r in requires if re.search(r"""extra\s*==\s*['"]study['"]""", r)}
    test = {project_name(r) for r in requires if re.search(r"""extra\s*==\s*['"]test['"]""", r)}
    assert study == {"dask", "matplotlib", "tqdm", "pyulog", "cmaes"}
    assert "esaf2c-offboard" in test                        # [test] = [study] + the test tools
    assert set(EXTRAS["study"]) == set(STUDY_ONLY)          # dask[distributed] brings the distributed module


def test_require_names_the_extra_of_a_module_that_is_not_installed():
    assert require("json", "study") is json
    with pytest.raises(MissingExtra, match=re.escape("pip install 'esaf2c-offboard[study]'")):
        require("no_such_module_esaf2c", "study")


def test_require_extra_passes_when_the_study_is_installed():
    require_extra("study", "esaf2c-study")


def test_the_study_command_without_the_extra_exits_2_with_one_line_naming_it(without_study):
    code = "import sys; from sim_bridge.cli import main; sys.exit(main(['run']))"
    done = subprocess.run([sys.executable, "-c", code], check=False, env=without_study, capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1, done.stderr
    assert "[study]" in lines[0] and "pip install 'esaf2c-offboard[study]'" in lines[0]
    assert "Traceback" not in done.stderr


def test_the_app_flies_the_sitl_without_the_study_packages(without_study, tmp_path):
    summary = tmp_path / "summary.json"
    cmd = [sys.executable, "-m", "esaf2c_offboard", "--sitl", "--speed", "10", "--no-gusts",
           "--set", "mission.points=[{x_m=0.3, y_m=0.0, alt_m=0.8, hold_s=2.0}]", "--summary-json", str(summary)]
    done = subprocess.run(cmd, check=False, env=without_study, cwd=tmp_path, capture_output=True, text=True, timeout=90)
    assert done.returncode == 0, done.stderr[-2000:]
    result = json.loads(summary.read_text())
    assert result["exit"] == "ok" and result["landed"] is True
    assert result["mission_time_s"] == pytest.approx(2.0, abs=0.1)


def test_plot_without_the_study_extra_exits_2_before_connecting_naming_it(without_study, tmp_path):
    cmd = [sys.executable, "-m", "esaf2c_offboard", "--sitl", "--plot", str(tmp_path / "flight.png")]
    done = subprocess.run(cmd, check=False, env=without_study, cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1, done.stderr
    assert lines[0].startswith("esaf2c-offboard: --plot: matplotlib is not installed")
    assert "[study]" in lines[0] and "pip install 'esaf2c-offboard[study]'" in lines[0]
    assert done.stdout == "" and not (tmp_path / "flight.png").exists()


def test_plotting_functions_without_matplotlib_raise_missing_extra_naming_study(without_study):
    code = ("import sys\nfrom esaf2c_offboard.extras import MissingExtra\nfrom esaf2c_offboard.log import plot_flight\n"
            "from esaf2c_offboard.swarm.run import plot_top_view\n"
            "for call in (lambda: plot_flight([], 'x.png'), lambda: plot_top_view(None, 'x.png')):\n"
            "    try:\n        call()\n    except MissingExtra as exc:\n        print(exc)\n")
    done = subprocess.run([sys.executable, "-c", code], check=False, env=without_study, capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.count("it comes with the [study] extra") == 2


def test_a_single_vehicle_app_loads_neither_a_spline_nor_the_swarm_until_it_needs_one():
    """scipy (45 MB of the app's resident size, half a second of its start) loads with a trajectory, the swarm
    (1.5 MB) with ``--vehicles``, not with the app."""
    code = ("import sys\nimport esaf2c_offboard.cli\n"
            "loaded = lambda: ('scipy' in sys.modules, 'esaf2c_offboard.swarm.run' in sys.modules)\nprint(*loaded())\n"
            "from esaf2c_offboard.mission import shape_samples\n"
            "from esaf2c_offboard.mission.trajectory import Trajectory\n"
            "t, p, v, a = shape_samples('circle', (2.0, 1.0), 10.0, 1.0, 2.0, 1.0, 0.0)\n"
            "Trajectory.from_samples(t, p, v, a)\nprint(*loaded())\n")
    done = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["False", "False", "True", "False"]


def test_a_flight_that_will_build_a_spline_loads_scipy_before_it_flies_not_after_the_take_off(tmp_path):
    """A trajectory or plan mission builds its spline after the take-off; scipy imported then held the loop for
    0.6 s or more (no setpoint: offboard loss). The flight, ``read_plan`` and the API's ``Vehicle`` (a program builds
    its trajectories between its calls) load it before; a hover does not."""
    code = ("import sys\nfrom esaf2c_offboard.config import load_config\nfrom esaf2c_offboard.flight import Flight\n"
            "from esaf2c_offboard.link.mavlink import MavlinkLink\n"
            "Flight(load_config(None, []), MavlinkLink('udpin://127.0.0.1:0'))\nprint('scipy' in sys.modules)\n"
            "Flight(load_config(None, ['mission.kind=\"circle\"']), MavlinkLink('udpin://127.0.0.1:0'))\n"
            "print('scipy' in sys.modules)\n")
    plan = ("import sys\nfrom esaf2c_offboard.mission.plan import read_plan\nprint('scipy' in sys.modules)\n"
            f"read_plan({str(ROOT / 'configs' / 'square.plan')!r})\nprint('scipy' in sys.modules)\n")
    api = ("import sys\nfrom esaf2c_offboard.api import Vehicle\nprint('scipy' in sys.modules)\n"
           f"Vehicle.connect('udpin://127.0.0.1:0', log_path={str(tmp_path / 'f.csv')!r})\n"
           "print('scipy' in sys.modules)\n")
    for source, expected in ((code, ["False", "True"]), (plan, ["False", "True"]), (api, ["False", "True"])):
        done = subprocess.run([sys.executable, "-c", source], check=False, capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr
        assert done.stdout.split() == expected
