"""``esaf2c-study bench``: the JSON figures, the --only filter, the suite registry, the pyit2fls cross-check."""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import re

import pytest

from esaf2c_offboard.config import load_config
from esaf2c_offboard.fuzzy import N_PARAMS, RuleBase, it2_evaluate
from esaf2c_offboard.tomlconfig import ConfigError
from sim_bridge.bench import core as bench
from sim_bridge.bench.app import RATES_HZ

CORE_KEYS = {"esaf2c_axis_update_us", "type_reduce_eiasc_us", "type_reduce_km_us", "batch_axis_update_ns_per_system",
             "it2_eval_us", "pyit2fls_eiasc_us", "pyit2fls_it2_eval_us", "eiasc_speedup_vs_pyit2fls",
             "it2_eval_speedup_vs_pyit2fls", "eiasc_core_us", "eiasc_core_speedup_vs_pyit2fls"}


@pytest.fixture(autouse=True)
def only_core_suites(monkeypatch):
    """Keep the other engineers' suites (seconds of simulation) out of these smoke tests."""
    monkeypatch.setattr(bench, "SUITES", [])


def run_cli(*argv: str) -> int:
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    return bench.main(parser.parse_args(list(argv)))


def test_quick_bench_writes_positive_finite_core_figures(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert run_cli("--quick", "--runs", "1", "--only", "core", "--json", str(out)) == 0
    figures = json.loads(out.read_text())
    assert CORE_KEYS <= set(figures)
    for key, value in figures.items():
        assert isinstance(value, float) and math.isfinite(value) and value > 0.0, key
    table = capsys.readouterr().out
    assert "esaf2c_axis_update_us" in table and "<= 25" in table


def test_only_prefix_selects_figures(tmp_path):
    out = tmp_path / "b.json"
    assert run_cli("--quick", "--runs", "1", "--only", "type_reduce", "--json", str(out)) == 0
    assert set(json.loads(out.read_text())) == {"type_reduce_eiasc_us", "type_reduce_km_us"}
    assert run_cli("--quick", "--only", "no_such_figure") == 2
    assert run_cli("--quick", "--runs", "0", "--only", "type_reduce") == 2


def test_registered_suites_run_and_bad_values_are_rejected():
    name = "test_suite_for_registry"
    bench.register(name, lambda quick: {"test_registry_us": 1.5 if quick else 2.5}, ("test_registry_us",))
    try:
        assert bench.run(quick=True, only="test_registry") == {"test_registry_us": 1.5}
        with pytest.raises(ValueError, match="already registered"):
            bench.register(name, lambda quick: {})
        bench._REGISTRY[name] = lambda quick: {"test_registry_us": math.nan}
        with pytest.raises(ValueError, match="test_registry_us is not a finite number"):
            bench.run(quick=True, only="test_registry")
    finally:
        bench._REGISTRY.pop(name)
        bench._FIGURES.pop(name)


@pytest.fixture
def three_run_suite():
    """A registered suite whose figure is 1.0, 5.0, 2.0 on its first three runs, and 600.0 for a target."""
    values = iter([1.0, 5.0, 2.0])
    bench.register("test_table", lambda quick: {"test_table_us": next(values), "study_full_s": 600.0},
                   ("test_table_us", "study_full_s"))
    yield
    bench._REGISTRY.pop("test_table")
    bench._FIGURES.pop("test_table")


def test_each_figure_is_the_median_of_the_runs_with_their_spread(three_run_suite, capsys):
    assert bench.summarise(bench.run_repeated(3, quick=True, only="test_table")) == {
        "test_table_us": (2.0, 4.0), "study_full_s": (600.0, 0.0)}
    assert bench.summarise([{"a_us": 3.0}]) == {"a_us": (3.0, 0.0)}


def test_the_table_file_carries_date_machine_commit_median_and_spread(three_run_suite, tmp_path, capsys):
    table, out = tmp_path / "sub" / "bench.md", tmp_path / "bench.json"
    assert run_cli("--quick", "--only", "test_table", "--table", str(table), "--json", str(out)) == 0
    printed = capsys.readouterr().out.splitlines()
    assert printed[0].split() == ["figure", "median", "spread", "target"]
    assert [line.split()[:3] for line in printed[1:]] == [["study_full_s", "600.000", "0.000"],
                                                          ["test_table_us", "2.000", "4.000"]]
    assert json.loads(out.read_text()) == {"test_table_us": 2.0, "study_full_s": 600.0}   # medians, as before
    text = table.read_text()
    assert re.search(r"^- date: 20\d\d-[01]\d-[0-3]\d \d\d:\d\d UTC$", text, re.MULTILINE)
    assert re.search(rf"^- machine: .+, {os.cpu_count()} CPUs, ", text, re.MULTILINE)
    commit = r"^- commit: ([0-9a-f]{40}( \+local changes)?|unknown \(not a git checkout\))$"
    assert re.search(commit, text, re.MULTILINE)
    assert "- runs: 3 (quick" in text
    assert "| `test_table_us` | 2.000 | 4.000 |  |  |" in text
    assert "| `study_full_s` | 600.000 | 0.000 | <= 50 | MISSED |" in text


def test_the_commit_is_none_outside_a_git_checkout(tmp_path):
    assert bench.git_commit(tmp_path) is None


def test_pyit2fls_pipeline_computes_the_same_evaluation_as_ours():
    pytest.importorskip("pyit2fls")
    rng = random.Random(5)
    rb = RuleBase()
    for _ in range(50):
        params = [rng.uniform(-1.0, 1.0) for _ in range(N_PARAMS)]
        e, edot = rng.uniform(-6.0, 6.0), rng.uniform(-6.0, 6.0)
        assert bench.pyit2fls_it2_evaluate(rb, params, e, edot) == pytest.approx(it2_evaluate(rb, params, e, edot),
                                                                                  abs=1e-9)


def test_the_app_rate_search_climbs_to_the_configs_limit_and_no_further():
    for rate in RATES_HZ:                                   # a rate the config refused ended the whole bench (exit 1)
        assert load_config(None, [f"loop.rate_hz={rate}"]).loop.rate_hz == rate
    assert list(RATES_HZ) == sorted(RATES_HZ)
    with pytest.raises(ConfigError, match="loop.rate_hz"):   # the last rate is the limit itself
        load_config(None, [f"loop.rate_hz={RATES_HZ[-1] + 1.0}"])
