"""Smoke test of experiments/kundur.py --quick (the CI configuration): runs, writes the required keys, and its
headline claims hold against independent references (python-control, numpy eigenvalues)."""
import math
import pathlib

import numpy as np
import pytest

from conftest import check_report, run_experiment_quick

control = pytest.importorskip("control")

SCRIPT = pathlib.Path(__file__).resolve().parents[1] / "experiments" / "kundur.py"
# Intended wall-clock budget of --quick; documented, never asserted (no timed tests); the subprocess
# timeout only guards against a hang.
QUICK_BUDGET_S = 60.0
# The study's acceptance level: learned gains on the linearised model within 1e-6 relative of the model-based gain
# (--quick uses 10 RK4 substeps, measured 7.9e-7 for Algorithm 1 and 7.3e-8 for ARRL).
GAIN_RTOL = 1e-6
# control.lqr recomputed from the JSON matrices (17 significant digits): CARE rounding only.
LQR_RTOL = 1e-9
# Lemma 1 on the linearised model: the nominal eavesdropper is exact to rounding.
LEMMA1_RATIO = 1e-10
# The nonlinear error is first order in the probe amplitude: the fitted exponent lies near 1.
EXPONENT_RANGE = (0.8, 1.2)
# With an antithetic pair of explorations (rows summed) the odd-order bias cancels: exponent near 2.
ANTITHETIC_EXPONENT_RANGE = (1.6, 2.4)

REQUIRED_TOP = ["A", "B", "Q", "R", "modes", "K_model_based", "K_alg1", "K_arrl", "rel_error_alg1", "rel_error_arrl",
                "nonlinear", "attacker_id_error", "residual_energy", "hidden_energy", "attack_cost", "detected",
                "detection_time"]
KEYED = ["attacker_id_error", "residual_energy", "hidden_energy", "attack_cost", "detected", "detection_time"]
FIGURES = ["grid_nominal_actual_freq.png", "grid_nominal_measured_freq.png", "grid_nominal_K_convergence.png",
           "grid_nominal_K_error.png", "grid_nominal_angle23.png", "grid_arrl_actual_freq.png",
           "grid_arrl_measured_freq.png", "grid_arrl_K_convergence.png", "grid_arrl_K_error.png",
           "grid_arrl_angle23.png", "grid_residual_detector.png", "grid_nonlinear_amplitude_sweep.png"]


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("kundur_quick")
    return run_experiment_quick("kundur.py", out)



def test_required_keys_and_shapes(quick_run):
    out, _, r = quick_run
    for key in REQUIRED_TOP:
        assert key in r, key
    assert np.shape(r["A"]) == (15, 15) and np.shape(r["B"]) == (15, 4)
    assert np.shape(r["Q"]) == (15, 15) and np.shape(r["R"]) == (4, 4)
    for key in ("K_model_based", "K_alg1", "K_arrl"):
        assert np.shape(r[key]) == (4, 15), key
    for key in KEYED:
        assert set(r[key]) >= {"nominal", "arrl"}, key
    for d in ("nominal", "arrl"):
        assert isinstance(r["detected"][d], bool)
        assert r["detection_time"][d] is None or isinstance(r["detection_time"][d], float)
    assert {"rel_error_alg1", "rel_error_arrl", "amplitude_sweep"} <= set(r["nonlinear"])
    assert r["modes"] and all({"freq_hz", "damping_ratio", "kind"} <= set(m) for m in r["modes"])
    for f in FIGURES:
        assert (out / f).stat().st_size > 0, f
    assert (out / "report.md").read_text().startswith("# Kundur")


def test_model_based_gain_is_control_lqr(quick_run):
    r = quick_run[2]
    K, _, _ = control.lqr(np.array(r["A"]), np.array(r["B"]), np.array(r["Q"]), np.array(r["R"]))
    np.testing.assert_allclose(r["K_model_based"], K, rtol=LQR_RTOL, atol=LQR_RTOL * np.abs(K).max())


def test_learned_gains_match_model_based(quick_run):
    r = quick_run[2]
    K = np.array(r["K_model_based"])
    for key in ("K_alg1", "K_arrl"):
        err = np.linalg.norm(np.array(r[key]) - K) / np.linalg.norm(K)
        assert err < GAIN_RTOL, (key, err)


def _inter_area_damping(A):
    """Damping of the slowest oscillatory pair below 0.8 Hz (the inter-area mode of this grid)."""
    lam = np.linalg.eigvals(A)
    osc = [l for l in lam if l.imag > 2 * np.pi * 0.3 and l.imag < 2 * np.pi * 0.8]
    l = min(osc, key=lambda z: z.imag)
    return -l.real / abs(l)


def test_learned_gain_damps_inter_area_mode(quick_run):
    r = quick_run[2]
    A, B = np.array(r["A"]), np.array(r["B"])
    z_open = _inter_area_damping(A)
    z_k0 = _inter_area_damping(A - B @ np.array(r["K0"]))
    z_learned = _inter_area_damping(A - B @ np.array(r["K_alg1"]))
    assert z_open < 0 < z_k0 < z_learned
    assert math.isclose(r["inter_area_damping"]["learned K (Alg. 1)"]["damping_ratio"], z_learned, rel_tol=1e-6)


def test_lemma1_and_detection(quick_run):
    r = quick_run[2]
    assert r["residual_energy"]["nominal"] < LEMMA1_RATIO * r["hidden_energy"]["nominal"]
    assert r["residual_energy"]["arrl"] > 1e-3 * r["hidden_energy"]["arrl"]
    assert r["detected"]["arrl"] and not r["detected"]["nominal"]
    assert r["attacker_id_error"]["nominal"] < 1e-10 < 1e-2 < r["attacker_id_error"]["arrl"]


def test_nonlinear_error_scales_with_amplitude(quick_run):
    nl = quick_run[2]["nonlinear"]
    for key in ("rel_error_alg1", "rel_error_arrl"):
        p = nl["scaling_fit"][key]["exponent"]
        assert EXPONENT_RANGE[0] < p < EXPONENT_RANGE[1], (key, p)
    for key in ("rel_error_alg1_antithetic", "rel_error_arrl_antithetic"):
        p = nl["scaling_fit"][key]["exponent"]
        assert ANTITHETIC_EXPONENT_RANGE[0] < p < ANTITHETIC_EXPONENT_RANGE[1], (key, p)
        assert nl[key] < nl[key.replace("_antithetic", "")]



def test_acceptance_checks_and_report(quick_run):
    out, _, r = quick_run
    assert r["acceptance_checks"] and all(c["passed"] for c in r["acceptance_checks"].values()), r["acceptance_checks"]
    check_report(out)


def test_lqr_reference_scipy_route_equals_python_control_bit_for_bit():
    """experiments/_lqr_ref.py's SciPy route (the --quick runs' reference) is what python-control computes."""
    import control
    import numpy as np
    import sys
    import torch
    sys.path.insert(0, str(SCRIPT.parent))
    from _lqr_ref import dlqr_gain, lqr_gain
    from arrl_torch import consensus_network
    from arrl_torch.systems.kundur import KundurGrid
    grid = KundurGrid.from_case("d2asbeg")
    red = grid.reduced()
    system, st = consensus_network("table")
    cases = [(red.A, red.B, grid.Q_paper(angle=100.0, speed=100.0), 1e4 * torch.eye(4, dtype=torch.float64)),
             (system.A, system.B, st["Q"], st["R"])]
    for A, B, Q, R in cases:
        ref = control.lqr(A.numpy(), B.numpy(), Q.numpy(), R.numpy())[0]
        assert np.array_equal(lqr_gain(A, B, Q, R, scipy=True), ref)
        assert np.array_equal(lqr_gain(A, B, Q, R), ref)
    rng = np.random.default_rng(0)
    Ad, Bd = np.eye(6) + 0.01 * rng.standard_normal((6, 6)), 0.01 * np.eye(6)
    ref = control.dlqr(Ad, Bd, 10 * np.eye(6), np.eye(6))[0]
    assert np.array_equal(dlqr_gain(Ad, Bd, 10 * np.eye(6), np.eye(6), scipy=True), ref)
