"""Trust in learn: stabilising gains accepted, non-stabilising refused with the right diagnosis, error
estimates that bound the true error, batches that name their bad elements (references: control.lqr and
numpy eigenvalues of A - B K0)."""
import warnings

import control
import numpy as np
import pytest
import torch

from arrl_torch import (LinearSystem, ParameterError, StabilityError, SumOfSines, interval_data, learn, simulate)
from arrl_torch.errors import AccuracyWarning, ConditioningWarning
from arrl_torch.learn import model_stability
from arrl_torch.systems.random import random_stable_matrices, random_unstable_matrices

T = torch.float64

# The car-engine example of Jiang & Jiang (2012), Section 5, with its weights and initial state.
ENGINE_A = np.array([[-0.4125, -0.0248, 0.0741, 0.0089, 0, 0],
                     [101.5873, -7.2651, 2.7608, 2.8068, 0, 0],
                     [0.0704, 0.0085, -0.0741, -0.0089, 0, 0.0200],
                     [0.0878, 0.2672, 0, -0.3674, 0.0044, 0.3962],
                     [-1.8414, 0.0990, 0, 0, -0.0343, -0.0330],
                     [0, 0, 0, -359, 187.5364, -87.0316]])
ENGINE_B = np.array([[-0.0042, 0.0064], [-1.0360, 1.5849], [0.0042, 0], [0.1261, 0], [0, -0.0168], [0, 0]])


def rel(K, K_ref):
    return float(np.linalg.norm(np.asarray(K) - K_ref) / np.linalg.norm(K_ref))


def small_data(A, B, K=None, seed=0, n_samples=120):
    n, m = B.shape
    probe = SumOfSines.random(m, n_sines=20, band=(0.1, 10.0), seed=seed)
    return interval_data(simulate(LinearSystem(A, B), torch.ones(n, dtype=T), dt=0.05, n_samples=n_samples,
                                  probe=probe, K=K), samples_per_interval=1)


ENGINE_Q = np.diag([1.0, 1.0, 0.1, 0.1, 0.1, 0.1])


def test_engine_stabilising_k0_is_accepted_and_error_is_bounded():
    # Default sub-steps (chosen by simulate from the probe band and the plant): K error <= 1e-6.
    probe = SumOfSines.random(2, n_sines=20, band=(1.0, 100.0), seed=0)
    x0 = torch.tensor([10.0, 2, 10, 2, -1, -2], dtype=T)
    traj = simulate(LinearSystem(ENGINE_A, ENGINE_B), x0, dt=0.01, n_samples=200, probe=probe)
    assert traj.rel_error is not None and traj.rel_error < 1e-10
    K_ref, _, _ = control.lqr(ENGINE_A, ENGINE_B, ENGINE_Q, np.eye(2))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConditioningWarning)
        warnings.simplefilter("ignore", AccuracyWarning)
        res = learn(interval_data(traj), torch.tensor(ENGINE_Q), torch.eye(2, dtype=T), None)
    err = rel(res.K, K_ref)
    assert err <= 1e-6
    assert float(res.K_error_estimate) >= err


def test_non_stabilising_k0_is_refused():
    A, B = random_unstable_matrices(4, 2, 3)
    with pytest.raises(StabilityError):
        learn(small_data(A, B), torch.eye(4, dtype=T), torch.eye(2, dtype=T), None)


def test_model_stability_agrees_with_eigenvalues():
    A, B = random_stable_matrices(4, 2, 5)
    st = model_stability(small_data(A, B), torch.zeros(2, 4, dtype=T))
    assert int(st["status"]) == 1
    assert abs(float(st["abscissa"]) - np.linalg.eigvals(A).real.max()) < 1e-6
    A, B = random_unstable_matrices(4, 2, 5)
    assert int(model_stability(small_data(A, B), torch.zeros(2, 4, dtype=T))["status"]) == -1


def test_broadcast_Q_batch():
    A, B = random_stable_matrices(3, 1, 1)
    data = small_data(A, B)
    K_ref, _, _ = control.lqr(A, B, np.eye(3), np.eye(1))
    res = learn(data, torch.eye(3, dtype=T).expand(4, 3, 3), torch.eye(1, dtype=T))
    assert res.K.shape == (4, 1, 3) and res.ok.shape == (4,)
    for i in range(4):
        assert rel(res.K[i], K_ref) < 1e-6


def test_max_iter_zero_is_a_parameter_error():
    A, B = random_stable_matrices(3, 1, 1)
    with pytest.raises(ParameterError, match="max_iter"):
        learn(small_data(A, B), torch.eye(3, dtype=T), torch.eye(1, dtype=T), max_iter=0)


def test_zero_Q_is_accepted():
    A, B = random_stable_matrices(3, 1, 2)
    res = learn(small_data(A, B), torch.zeros(3, 3, dtype=T), torch.eye(1, dtype=T))
    assert float(res.K.abs().max()) < 1e-8      # stable A, Q = 0: the optimal gain is zero


def test_batch_bad_element_is_flagged_and_named():
    A, B = random_unstable_matrices(3, 1, 4)
    K_good, _, _ = control.lqr(A, B, np.eye(3), np.eye(1))
    K0 = torch.stack([torch.tensor(K_good), torch.zeros(1, 3, dtype=T)])
    data = small_data(A, B, K=torch.tensor(K_good))
    with pytest.raises(StabilityError, match=r"batch elements 1"):
        learn(data, torch.eye(3, dtype=T), torch.eye(1, dtype=T), K0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = learn(data, torch.eye(3, dtype=T), torch.eye(1, dtype=T), K0, check_stability=False)
    assert bool(res.ok[0]) and not bool(res.ok[1]) and not res.converged
    assert rel(res.K[0], K_good) < 1e-6


@pytest.mark.parametrize("pd_chol_min", [1, 10 ** 9])
def test_batch_bad_element_flagged_with_and_without_the_cholesky_definiteness_test(monkeypatch, pd_chol_min):
    # The definiteness test of the P_k first tried by one batched Cholesky factorisation (_pd_certain) or straight
    # by the eigenvalues: the same findings.
    import importlib
    L = importlib.import_module("arrl_torch.learn")
    monkeypatch.setattr(L, "PD_CHOL_MIN", pd_chol_min)
    test_batch_bad_element_is_flagged_and_named()


def test_cholesky_definiteness_test_is_certain():
    # _pd_certain says "every P passes" only when learn's eigenvalue test (lambda_min > PD_RTOL |lambda_max|, or
    # >= -PD_RTOL |lambda_max| for a semi-definite Q) passes for every matrix (numpy's eigenvalues as reference).
    from arrl_torch.learn import PD_RTOL, _pd_certain
    g = np.random.default_rng(1)
    n = 6
    for lo in (1.0, 1e-3, 1e-8, 3e-9, 1.5e-9, 1e-9, 5e-10, 0.0, -1e-10, -3e-10, -1e-9, -1e-6):
        for q_definite in (True, False):
            V = np.linalg.qr(g.standard_normal((n, n)))[0]
            ev = np.concatenate([[lo], g.uniform(0.5, 1.0, n - 2), [1.0]])
            P = torch.tensor((V * ev) @ V.T)
            P = (P + P.T) / 2
            w = np.linalg.eigvalsh(P.numpy())
            passes = w[0] > PD_RTOL * abs(w[-1]) if q_definite else w[0] >= -PD_RTOL * abs(w[-1])
            certain = _pd_certain(P.expand(3, n, n), q_definite)
            assert passes or not certain, (lo, q_definite)
            if abs(lo) >= 1e-3:
                assert certain == (lo > 0), (lo, q_definite)      # far from the threshold it decides


def test_default_substeps_follow_the_probe_band():
    A, B = random_stable_matrices(3, 1, 2)
    fast = SumOfSines.random(1, n_sines=10, band=(1.0, 500.0), seed=0)
    traj = simulate(LinearSystem(A, B), torch.ones(3, dtype=T), dt=0.01, n_samples=5, probe=fast)
    assert traj.rel_error < 1e-10
    ten = simulate(LinearSystem(A, B), torch.ones(3, dtype=T), dt=0.01, n_samples=5, probe=fast, substeps=10)
    assert ten.rel_error > 1e-6        # omega h = 0.5: the estimate says the data are poor


def test_condition_estimate_matches_numpy():
    from arrl_torch.learn import _cond_estimate
    g = np.random.default_rng(0)
    for scale in (1.0, 1e-6, 1e-11):
        M = g.standard_normal((12, 12)) @ np.diag(np.logspace(0, np.log10(scale), 12)) @ g.standard_normal((12, 12))
        Rt = torch.linalg.qr(torch.tensor(M), mode="r")[1]
        est, ref = float(_cond_estimate(Rt)), np.linalg.cond(M)
        assert ref / 3 <= est <= ref * (1 + 1e-3)       # a lower bound (to rounding) within a factor of three


def test_first_order_estimate_agrees_with_refactored_and_bounds():
    import sys
    L = sys.modules["arrl_torch.learn"]
    A, B = random_stable_matrices(3, 1, 2)
    data = small_data(A, B)
    K_ref, _, _ = control.lqr(A, B, np.eye(3), np.eye(1))
    est = {}
    for fo in (True, False):
        old, L._FIRST_ORDER = L._FIRST_ORDER, fo
        try:
            res = learn(data, torch.eye(3, dtype=T), torch.eye(1, dtype=T), None)
        finally:
            L._FIRST_ORDER = old
        est[fo] = float(res.K_error_estimate)
        assert est[fo] >= rel(res.K, K_ref)
    assert 1e-2 < est[True] / est[False] < 1e2


def test_interval_data_batch_element():
    A, B = random_stable_matrices(3, 1, 2)
    probe = SumOfSines.random(1, n_sines=5, band=(0.1, 5.0), seed=0, batch_shape=(2,))
    traj = simulate(LinearSystem(A, B), torch.ones(2, 3, dtype=T), dt=0.05, n_samples=10, probe=probe, substeps=10)
    data = interval_data(traj)
    one = data.batch_element(1)
    assert one.batch_shape == () and torch.equal(one.Ixx, data.Ixx[1]) and one.rel_error == data.rel_error
    with pytest.raises(ParameterError, match="index"):
        data.batch_element((0, 1))


def test_kundur_damping_override_is_validated():
    from arrl_torch import NonFiniteError
    from arrl_torch.systems.kundur import KundurGrid
    with pytest.raises(NonFiniteError, match="damping"):
        KundurGrid(damping=float("nan"))
    with pytest.raises(ParameterError, match="damping"):
        KundurGrid(damping=-1.0)


def test_max_iter_must_be_an_integer_count():
    A, B = random_stable_matrices(3, 1, 1)
    data = small_data(A, B)
    for bad in (2.5, True, "3"):
        with pytest.raises(ParameterError, match="max_iter"):
            learn(data, torch.eye(3, dtype=T), torch.eye(1, dtype=T), max_iter=bad)
    assert learn(data, torch.eye(3, dtype=T), torch.eye(1, dtype=T), max_iter=np.int64(20)).converged


def test_every_learn_entry_point_checks_the_data():
    from dataclasses import replace
    from arrl_torch import NonFiniteError, learn_alg1, learn_arrl, learn_unfactored
    A, B = random_stable_matrices(3, 1, 1)
    data = small_data(A, B)
    bad_Ix = data.Ix.clone()
    bad_Ix[4, 1] = float("nan")
    bad = replace(data, Ix=bad_Ix)
    K0 = torch.zeros(1, 3, dtype=T)
    for fn in (lambda: learn(bad, torch.eye(3, dtype=T), torch.eye(1, dtype=T)),
               lambda: learn_alg1(bad, torch.eye(3, dtype=T), torch.eye(1, dtype=T)),
               lambda: learn_arrl(bad, torch.eye(3, dtype=T), torch.eye(1, dtype=T)),
               lambda: learn_unfactored(bad, torch.eye(3, dtype=T), torch.eye(1, dtype=T), K0),
               lambda: model_stability(bad, K0)):
        with pytest.raises(NonFiniteError, match="data.Ix"):
            fn()
