"""Smoke test of experiments/camouflage_design.py --quick (the CI configuration): runs, writes the keys."""
import pathlib

import pytest

from conftest import check_report, run_experiment_quick

SCRIPT = pathlib.Path(__file__).resolve().parents[1] / "experiments" / "camouflage_design.py"
# Intended wall-clock budget of --quick; documented, never asserted (no timed tests); the subprocess
# timeout only guards against a hang.
QUICK_BUDGET_S = 60.0
DESIGNS = ["none", "paper", "constant", "random_fourier", "optimized_id", "optimized_game"]
FIELDS = ["sup_norm_F", "exploration_energy", "arrl_rel_error", "attacker_id_error_ls", "attacker_id_error_aware",
          "covert_damage", "detection_time"]
FIGURES = ["objectives.png", "camouflage_traces.png", "attack_trajectories.png"]
# The exact normalisation of the reported designs reaches gamma up to rounding.
ISS_RTOL = 1e-9


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("camouflage_quick")
    return run_experiment_quick("camouflage_design.py", out)



def test_results_keys(quick_run):
    _, _, r = quick_run
    for key in ("gamma", "eps", "designs"):
        assert key in r
    assert sorted(r["designs"]) == sorted(DESIGNS)
    for name in DESIGNS:
        for f in FIELDS:
            assert f in r["designs"][name], (name, f)


def test_bound_and_learner(quick_run):
    _, _, r = quick_run
    for name in DESIGNS:
        d = r["designs"][name]
        assert d["sup_norm_F"] <= r["gamma"] * (1 + ISS_RTOL)
        assert d["arrl_rel_error"] <= 1e-6
    assert r["designs"]["none"]["sup_norm_F"] == 0.0


def test_outputs_written(quick_run):
    out, _, _ = quick_run
    for f in FIGURES + ["report.md"]:
        assert (out / f).stat().st_size > 0



def test_acceptance_checks_and_report(quick_run):
    out, _, r = quick_run
    assert r["acceptance_checks"] and all(c["passed"] for c in r["acceptance_checks"].values()), r["acceptance_checks"]
    check_report(out)


FAMILIES = ["constant", "fourier", "piecewise_linear", "mlp"]


def test_frontier_in_quick(quick_run):
    """The designer's frontier exists in --quick too (class best response at three budgets, per family)."""
    out, _, r = quick_run
    assert sorted(r["frontier"]) == sorted(FAMILIES)
    assert r["frontier_config"]["quantity"] == "class_best_response"
    for fam, rows in r["frontier"].items():
        gammas = [z["gamma"] for z in rows]
        assert len(rows) == 3 and gammas == sorted(gammas), fam
        assert gammas[1] == pytest.approx(r["gamma"])
        assert all(z["class_best_response"] > 0 and z["energy_ratio"] > 0 for z in rows), fam
    assert (out / "frontier.png").stat().st_size > 0
    assert "## The designer's frontier" in (out / "report.md").read_text()
    assert r["nonlinear"] == {}                  # the consensus network has no nonlinear model
