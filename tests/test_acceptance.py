"""The paper's claims, measured on full 20-s runs through the FMU.

The same thresholds, with the same default controller settings, hold for scenarios with
other truths (tests/scenarios/). The paper-example-1 run is also compared with the
committed reference in results/.
"""
import json
import subprocess
import sys

import pytest

from conftest import ROOT, scenario_file
from coopcl.orchestrator.compare import compare_logs
from coopcl.orchestrator.master import run_scenario
from coopcl.orchestrator.scenario import load_scenario

# the module's tests on one pytest-xdist worker (--dist loadgroup): its fixture (example1_run) made once
pytestmark = pytest.mark.xdist_group("test_acceptance")


def check_claims(s: dict):
    assert s["status"] == "completed"
    for who, v in s["velocity_error"].items():
        assert v["final"] < 1e-2, (who, v)
    assert abs(s["payload"]["M"]["rel_error"]) < 0.01
    for c in ("x", "y"):
        assert abs(s["payload"][f"F_d.{c}"]["rel_error"]) < 0.01
    for key, d in s["drag"].items():
        limit = 0.05 if key.endswith(".z") else 0.02
        assert abs(d["rel_error"]) < limit, (key, d)
    for who, f in s["contact_force_error"].items():
        assert f["final_vs_setpoint"] < 0.05, (who, f)


@pytest.fixture(scope="module")
def example1_run(tmp_path_factory, fmu_cache):
    out = tmp_path_factory.mktemp("ex1")
    res = run_scenario(load_scenario("paper-example-1"), out)
    return out, res


def test_paper_example_1_meets_the_claims(example1_run):
    out, res = example1_run
    check_claims(res.summary)
    s = json.loads((out / "summary.json").read_text())
    assert s["rows"] == 2001 and s["t_final"] == 20.0


def test_paper_example_1_matches_committed_reference(example1_run):
    """Band: 1e-6 of each signal's own scale. Differences in the last bits between machines
    (BLAS, libm, compiler) stay orders of magnitude below it in this contracting closed loop;
    any change to the model, the controller or the timing moves some signal far past it."""
    out, _ = example1_run
    # The committed log keeps every 4th row of the 10-ms log: compared at the times both hold.
    cmp = compare_logs(ROOT / "results" / "paper-example-1" / "log.csv", out / "log.csv", rtol=1e-6, atol=1e-12,
                       on_common_times=True)
    assert cmp.ok, cmp.report()
    from coopcl.orchestrator.master import log_columns

    assert cmp.signals == log_columns(2)[1:]  # every signal of the log, time aside
    assert cmp.rows_compared == 501 == cmp.rows_a and cmp.rows_b == 2001


@pytest.mark.parametrize("order", ["fresh-first", "reference-first"])
def test_compare_fresh_run_against_the_committed_log_as_the_readme_says(example1_run, order):
    """`coopcl compare` of a fresh run and results/paper-example-1/log.csv (every 4th row): on the
    same grid it fails for the grid, saying how to compare; on the common times it passes; either order."""
    out, _ = example1_run
    files = [str(out / "log.csv"), str(ROOT / "results" / "paper-example-1" / "log.csv")]
    if order == "reference-first":
        files.reverse()
    cli = [sys.executable, "-m", "coopcl.orchestrator.cli", "compare", *files]
    r = subprocess.run(cli, capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 1 and r.stderr == "", r.stderr
    fails = [line for line in r.stdout.splitlines() if line.startswith("FAIL ")]
    assert len(fails) == 1 and fails[0].startswith("FAIL time: not the same grid: the row counts differ"), r.stdout
    assert "--on-common-times compares the 501 times both hold" in fails[0]
    r = subprocess.run([*cli, "--on-common-times"], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stdout
    from coopcl.orchestrator.master import log_columns

    n = len(log_columns(2)) - 1
    assert f"passed: {n} signals at 501 common times" in r.stdout.splitlines()[-1]


@pytest.mark.parametrize("name", ["heavy-three-agents", "four-agents-mixed"])
def test_other_truths_meet_the_same_claims(tmp_path, name):
    res = run_scenario(load_scenario(scenario_file(name)), tmp_path)
    check_claims(res.summary)
