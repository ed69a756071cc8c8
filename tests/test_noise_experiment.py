"""Smoke test of experiments/noise_study.py --quick: runs and writes the keys its report relies on."""
import pathlib

import pytest

from conftest import check_report, run_experiment_quick

SCRIPT = pathlib.Path(__file__).resolve().parents[1] / "experiments" / "noise_study.py"
ROW_KEYS = {"algorithm", "estimator", "sigma_rel", "interval_s", "n_intervals", "exploration_s", "median_rel_error",
            "p90_rel_error", "stabilizing_fraction"}


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("noise_quick")
    out, _, results = run_experiment_quick("noise_study.py", out)
    return out, results


def test_rows_and_from_zero_gain(quick):
    out, r = quick
    assert r["rows"] and all(ROW_KEYS <= set(row) for row in r["rows"])
    assert {"consensus_rel_error", "kundur_rel_error"} <= set(r["from_zero_gain"])
    assert r["from_zero_gain"]["consensus_rel_error"] < 1e-6
    assert (out / "report.md").exists() and list(out.glob("*.png"))


def test_noise_free_rows_are_exact(quick):
    _, r = quick
    zero = [row for row in r["rows"] if row["sigma_rel"] == 0 and row["n_intervals"] >= 114]
    assert zero and all(row["median_rel_error"] < 1e-6 for row in zero)



def test_acceptance_checks_and_report(quick):
    out, r = quick
    assert r["acceptance_checks"] and all(c["passed"] for c in r["acceptance_checks"].values()), r["acceptance_checks"]
    check_report(out)


def test_grid_runs_through_the_sweep_and_the_folder_is_complete(quick):
    out, r = quick
    import json
    s = r["sweep"]
    assert s["backend"] == "serial" and s["failures"] == 0 and s["cells_total"] == s["cells_computed"] > 0
    table = [json.loads(line) for line in (out / "table.jsonl").read_text().splitlines()]
    assert len(table) == s["cells_total"]
    assert {"algorithm", "sigma_rel", "draw", "seed", "rel_error"} <= set(table[0])
    marker = json.loads((out / "COMPLETE").read_text())
    assert marker["acceptance"] == "PASS" and not (out / "INCOMPLETE").exists()


def test_noise_draws_do_not_depend_on_their_task():
    """A draw's noise seed depends on (probe seed, algorithm, sigma, draw) only: equal for every exploration,
    interval and estimator, different between draws; measure() with a seed list reproduces each draw alone."""
    import sys
    import torch
    sys.path.insert(0, str(SCRIPT.parent))
    import noise_study as ns
    p = dict(algorithm="alg1", sigma_rel=1e-3, probe_seed=0)
    a = ns.noise_seeds(dict(p, exploration_s=2.0, interval_s=0.01, estimator="ls"), [0, 1, 2])
    b = ns.noise_seeds(dict(p, exploration_s=10.0, interval_s=0.1, estimator="robust"), [2])
    assert a[2] == b[0] and len(set(a)) == 3
    clean = ns._clean("alg1", 0.2, 0)
    both = ns.measure(clean, sigma_rel=1e-3, seed=a[1:])
    alone = ns.measure(clean, sigma_rel=1e-3, seed=[a[2]])
    assert torch.equal(both.x[1], alone.x[0]) and torch.equal(both.Ixx[1], alone.Ixx[0])


def test_the_points_of_one_record_run_together():
    """In the sweep's largest-first order the tasks of one measured record (algorithm, sigma_rel, exploration)
    are consecutive, so the record is measured once (the _measured cache keeps one): 30 records in the full
    grid, 30 changes of record along the 180 tasks."""
    import sys
    sys.path.insert(0, str(SCRIPT.parent))
    import noise_study as ns
    tasks = sorted(ns.make_sweep(ns.FULL, 50, 0).tasks(), key=lambda t: -t.cost)   # run_sweep's order
    rec = [tuple(t.params[0][k] for k in ("algorithm", "sigma_rel", "exploration_s")) for t in tasks]
    changes = 1 + sum(a != b for a, b in zip(rec, rec[1:]))
    assert len(tasks) == 180 and len(set(rec)) == 30 and changes == 30
