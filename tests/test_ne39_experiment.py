"""Smoke test of experiments/ne39.py --quick (the CI configuration): it runs, passes its own acceptance
checks, writes the required keys and figures, and its headline claims hold against independent references
(python-control, numpy eigenvalues)."""
import numpy as np
import pytest

from conftest import run_experiment_quick

control = pytest.importorskip("control")

# control.lqr recomputed from the JSON matrices (17 significant digits): CARE rounding only.
LQR_RTOL = 1e-9
# --quick learns with 2 RK4 substeps per 0.01 s interval: the gain error is the RK4 truncation (measured 6e-4);
# the full run meets 1e-6 (its own acceptance check).
QUICK_GAIN_RTOL = 5e-2
# Lemma 1 on the linearised model: the nominal eavesdropper is exact to rounding.
LEMMA1_RATIO = 1e-10
N_STATES, N_INPUTS, UNKNOWNS = 38, 9, 38 * 39 // 2 + 38 * 9

REQUIRED = ["A", "B", "Q", "R", "x_eq", "power_flow", "modes", "K_model_based", "K_alg1", "K_arrl", "rel_error_alg1",
            "rel_error_arrl", "cond", "rank", "exploration_s", "nominal", "arrl", "runtime_s", "provenance",
            "acceptance_checks", "peak_memory_mb", "nonlinear_camouflage"]
FIGURES = ["ne39_power_flow.png", "ne39_modes.png", "ne39_mode_shapes.png", "ne39_K_convergence.png",
           "ne39_attack_freq.png", "ne39_residual_detector.png", "ne39_nonlinear_camouflage.png"]


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    return run_experiment_quick("ne39.py", tmp_path_factory.mktemp("ne39_quick"))


def test_required_keys_shapes_and_figures(quick_run):
    out, _, r = quick_run
    for key in REQUIRED:
        assert key in r, key
    assert np.shape(r["A"]) == (N_STATES, N_STATES) and np.shape(r["B"]) == (N_STATES, N_INPUTS)
    assert np.shape(r["Q"]) == (N_STATES, N_STATES) and np.shape(r["R"]) == (N_INPUTS, N_INPUTS)
    assert np.shape(r["x_eq"]) == (39,)
    for key in ("K_model_based", "K_alg1", "K_arrl"):
        assert np.shape(r[key]) == (N_INPUTS, N_STATES), key
    for d in ("nominal", "arrl"):
        assert {"attacker_id_error", "residual_energy", "hidden_energy", "detected", "detection_time"} <= set(r[d])
    assert len(r["power_flow"]["vm"]) == 39 and len(r["power_flow"]["va_deg"]) == 39
    assert all({"freq_hz", "damping_ratio", "kind", "machines"} <= set(m) for m in r["modes"])
    assert {"arrl_torch", "torch", "threads", "git_commit"} <= set(r["provenance"]) and r["provenance"]["threads"] == 1
    for f in FIGURES:
        assert (out / f).stat().st_size > 0, f
    assert (out / "report.md").read_text().startswith("# New England 39-bus")
    assert all(c["passed"] for c in r["acceptance_checks"].values()), \
        [c["detail"] for c in r["acceptance_checks"].values() if not c["passed"]]
    assert (out / "COMPLETE").exists() and not (out / "INCOMPLETE").exists()


def test_model_and_power_flow(quick_run):
    r = quick_run[2]
    K, _, _ = control.lqr(np.array(r["A"]), np.array(r["B"]), np.array(r["Q"]), np.array(r["R"]))
    np.testing.assert_allclose(r["K_model_based"], K, rtol=LQR_RTOL, atol=LQR_RTOL * np.abs(K).max())
    assert r["power_flow"]["max_mismatch"] <= 1e-10
    assert np.diag(r["Q"])[:19].tolist() == [100.0] * 19 and np.diag(r["Q"])[19:].tolist() == [1.0] * 19
    # Nine electromechanical modes in 38 states, as numpy finds them; the open loop is unstable.
    lam = np.linalg.eigvals(np.array(r["A"]))
    assert len(r["modes"]) == 9 and lam.real.max() > 0
    for m in r["modes"]:
        assert np.min(np.abs(lam - complex(*m["eigenvalue"]))) < 1e-8 * abs(complex(*m["eigenvalue"]))


def test_learning_rank_and_gains(quick_run):
    r = quick_run[2]
    assert r["rank"]["alg1"] == [UNKNOWNS, UNKNOWNS] and r["rank"]["arrl"] == [UNKNOWNS, UNKNOWNS]
    K = np.array(r["K_model_based"])
    for key in ("K_alg1", "K_arrl"):
        err = np.linalg.norm(np.array(r[key]) - K) / np.linalg.norm(K)
        assert err < QUICK_GAIN_RTOL, (key, err)
    A, B = np.array(r["A"]), np.array(r["B"])
    assert np.linalg.eigvals(A - B @ np.array(r["K0"])).real.max() < 0
    assert np.linalg.eigvals(A - B @ np.array(r["K_alg1"])).real.max() < 0


def test_lemma1_and_detection(quick_run):
    r = quick_run[2]
    assert r["nominal"]["residual_energy"] < LEMMA1_RATIO * r["nominal"]["hidden_energy"]
    assert r["arrl"]["residual_energy"] > 1e-6 * r["arrl"]["hidden_energy"]
    assert r["arrl"]["detected"] and not r["nominal"]["detected"]
    assert r["nominal"]["attacker_id_error"] < 1e-10 < 1e-3 < r["arrl"]["attacker_id_error"]


def test_designs_on_the_nonlinear_grid(quick_run):
    """(d): the paper's and the best constant camouflage on the nonlinear grid, in the --quick smoke configuration
    (no gain learned: 150 intervals for 1,083 unknowns; the attack under the LQR gain)."""
    out, _, r = quick_run
    nl = r["nonlinear_camouflage"]
    assert list(nl["designs"]) == ["none", "paper f(t) 0.3 K0", "best constant"]
    gamma = nl["setup"]["gamma"]
    assert gamma == pytest.approx(nl["design_problem"]["gamma"], rel=1e-15)
    for name, row in nl["designs"].items():
        assert row["iss_respected"] and row["iss_ratio"] <= 1 + 1e-9
        assert row["iss_margin"] == pytest.approx(1 - row["iss_ratio"], abs=1e-15)
        assert row["sup_norm_F"] <= gamma * (1 + 1e-9)
        assert row["reduced_arrl_K_error"] is None and row["gain_learned"] is False
        assert row["attack_detected"] in (True, False) and row["residual_energy"] >= 0
    # the best constant is normalised exactly to the budget; the pair's eavesdropper sees the linearisation
    # without camouflage (the quadratic bias cancels) and A + B F0 with the constant
    assert nl["designs"]["best constant"]["sup_norm_F"] == pytest.approx(gamma, rel=1e-9)
    assert nl["designs"]["none"]["eavesdropper_error"] < 1e-4 < 1e-2 < nl["designs"]["best constant"]["eavesdropper_error"]
    assert nl["designs"]["none"]["iss_ratio"] == 0.0
    assert r["acceptance_checks"]["nonlinear_camouflage_iss"]["passed"]
    assert "nonlinear_camouflage_gain" not in r["acceptance_checks"]     # --quick learns nothing: not claimed
    text = (out / "report.md").read_text()
    assert "## Designed camouflage on the nonlinear grid" in text and "| best constant |" in text
