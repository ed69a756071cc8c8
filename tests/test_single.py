"""One float64 problem on the CPU (arrl_torch._single): against control.lqr, the paper's re-formed iteration and
numpy's eigenvalues; and against the general (torch) path on the same data, including every refusal."""
import importlib
import math
import warnings

import control
import numpy as np
import pytest
import torch

from arrl_torch import (LinearSystem, StabilityError, SumOfSines, consensus_network, interval_data, learn,
                        learn_unfactored, paper_camouflage, paper_gamma, simulate)
from arrl_torch import _single

from conftest import random_stable_system, random_unstable_system

L = importlib.import_module("arrl_torch.learn")
T = torch.float64
RANDOM_RTOL = 1e-6      # as tests/test_learn.py: RK4 data error times cond(Theta_k)
COND_EPS = 1e-15


def rel(K, K_ref):
    return float(np.linalg.norm(np.asarray(K) - K_ref) / np.linalg.norm(K_ref))


@pytest.fixture
def spy(monkeypatch):
    """Records what each call of learn_single returned (a result, or None: the general path took over)."""
    seen = []
    real = _single.learn_single

    def wrapped(*args, **kw):
        out = real(*args, **kw)
        seen.append(out)
        return out

    monkeypatch.setattr(_single, "learn_single", wrapped)
    return seen


def _general(monkeypatch, *args, **kw):
    monkeypatch.setattr(L, "SINGLE", False)
    try:
        return learn(*args, **kw)
    finally:
        monkeypatch.setattr(L, "SINGLE", True)


def _random_data(n, m, seed, substeps=20):
    A, B = random_stable_system(n, m, seed)
    p = n * (n + 1) // 2
    L_ = 2 * (p + n * m)
    probe = SumOfSines.random(m, n_sines=max(20, 2 * n), band=(0.1, 10.0), seed=seed)
    x0 = torch.tensor(np.random.default_rng(seed).standard_normal(n))
    data = interval_data(simulate(LinearSystem(A, B), x0, dt=0.05, n_samples=2 * L_, substeps=substeps, probe=probe),
                         samples_per_interval=2)
    return A, B, data


def _same(a, b, cond):
    """The single-problem and the general path on the same data: equal to rounding amplified by the conditioning."""
    tol = max(1e-10, 1e-15 * cond)
    assert a.iterations == b.iterations and a.converged == b.converged and a.rank == b.rank
    for name in ("K", "P", "K_history", "P_history"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape and x.dtype == y.dtype
        assert float((x - y).norm() / y.norm()) <= tol, name
    assert abs(a.cond - b.cond) <= 1e-9 * b.cond
    torch.testing.assert_close(a.residual, b.residual, rtol=1e-5, atol=1e-15)
    torch.testing.assert_close(a.K_error_estimate, b.K_error_estimate, rtol=1e-5, atol=0)
    assert bool(a.ok) == bool(b.ok) and bool(a.element_converged) == bool(b.element_converged)


@pytest.mark.parametrize("n, m, seed", [(2, 1, 0), (4, 2, 1), (6, 3, 2), (10, 2, 4), (16, 4, 6), (12, 6, 5)])
def test_random_plants_against_lqr_and_the_general_path(n, m, seed, spy, monkeypatch):
    A, B, data = _random_data(n, m, seed)
    K_ref, _, _ = control.lqr(A, B, np.eye(n), np.eye(m))
    Q, R = torch.eye(n, dtype=T), torch.eye(m, dtype=T)
    res = learn(data, Q, R, algorithm="alg1")
    assert len(spy) == 1 and spy[0] is not None                 # solved on the single-problem path
    assert rel(res.K, K_ref) < max(RANDOM_RTOL, COND_EPS * res.cond)
    _same(res, _general(monkeypatch, data, Q, R, algorithm="alg1"), res.cond)


def test_reduced_arrl_under_camouflage_and_unstable_plant(spy, monkeypatch):
    system, s = consensus_network()
    K_ref, _, _ = control.lqr(system.A.numpy(), system.B.numpy(), s["Q"].numpy(), s["R"].numpy())
    probe = SumOfSines.random(6, n_sines=20, band=(1.0, 100.0), seed=0)
    camo = interval_data(simulate(system, s["x0"], dt=s["dt"], n_samples=s["n_samples"], substeps=40, probe=probe,
                                  camouflage=paper_camouflage(6), gamma=paper_gamma()))
    res = learn(camo, s["Q"], s["R"], s["K0"], algorithm="reduced")
    assert spy[-1] is not None and rel(res.K, K_ref) < 1e-8
    _same(res, _general(monkeypatch, camo, s["Q"], s["R"], s["K0"], algorithm="reduced"), res.cond)
    # An unstable plant from a designer's stabiliser (20 % wrong model), non-identity weights.
    A, B = random_unstable_system(6, 2, 11)
    Qw, Rw = np.diag(np.arange(1.0, 7.0)), np.array([[2.0, 0.3], [0.3, 1.0]])
    K_ref, _, _ = control.lqr(A, B, Qw, Rw)
    K0 = torch.tensor(control.lqr(1.2 * A, 0.8 * B, np.eye(6), np.eye(2))[0])
    data = interval_data(simulate(LinearSystem(A, B), torch.ones(6, dtype=T), dt=0.05, n_samples=200, substeps=10,
                                  probe=SumOfSines.random(2, n_sines=20, band=(0.1, 20.0), seed=1), K=K0,
                                  camouflage=paper_camouflage(6, 2)))
    res = learn(data, torch.tensor(Qw), torch.tensor(Rw), K0, algorithm="reduced")
    assert spy[-1] is not None and rel(res.K, K_ref) < RANDOM_RTOL
    _same(res, _general(monkeypatch, data, torch.tensor(Qw), torch.tensor(Rw), K0, algorithm="reduced"), res.cond)


def test_one_iteration_equals_the_papers_reformed_least_squares():
    # The K-problem's constant rows factored once and the changing rows by the triangular-pentagonal QR: the same
    # least-squares solution as Theta_k formed with its Kronecker products and numpy's lstsq (learn_unfactored).
    A, B, data = _random_data(6, 3, 2)
    Q, R = torch.eye(6, dtype=T), torch.tensor([[1.5, 0.2, 0.0], [0.2, 1.0, 0.1], [0.0, 0.1, 0.7]], dtype=T)
    K0 = torch.tensor(np.random.default_rng(0).standard_normal((3, 6)) * 0.1)
    sol = _single.Single(data, R, "alg1")
    _, K1 = sol.step(K0.numpy().copy(), Q.numpy())
    K_ref = learn_unfactored(data, Q, R, K0, algorithm="alg1", iterations=1)
    assert rel(K1, K_ref.numpy()) < 1e-9


def test_definiteness_certificate_agrees_with_eigenvalues():
    g = np.random.default_rng(7)
    rtol = L.PD_RTOL
    for strict in (True, False):
        for c in (0.5, 0.999, 1.001, 2.0, -0.5, -0.999, -1.001, -2.0, 0.0):
            Qm, _ = np.linalg.qr(g.standard_normal((5, 8, 8)))
            ev = np.sort(g.uniform(1.0, 10.0, (5, 8)), -1)
            ev[:, 0] = c * rtol * ev[:, -1]
            P = Qm @ (ev[..., None] * np.swapaxes(Qm, -1, -2))
            P = 0.5 * (P + np.swapaxes(P, -1, -2))
            e = np.linalg.eigvalsh(P)
            lo, hi = e[:, 0], np.abs(e[:, -1])
            expected = not bool(((lo <= rtol * hi) if strict else (lo < -rtol * hi)).any())
            assert _single._definite(P, strict, rtol) == expected, (strict, c)


def test_fast_validation_certificates_decide_as_the_eigenvalues():
    """The fast validation's Cholesky certificates of Q and R (with their fallback to the eigenvalues) accept,
    refuse and report ``Q > 0`` exactly as the eigenvalue tests do, around each threshold."""
    from arrl_torch._checks import DEFINITENESS_RTOL as rt
    n, m = 3, 2
    _, _, data = _random_data(n, m, seed=3)
    g = np.random.default_rng(11)
    V, _ = np.linalg.qr(g.standard_normal((n, n)))
    U, _ = np.linalg.qr(g.standard_normal((m, m)))
    q_eigs = [(1.0, 2.0, 3.0), (0.0, 1.0, 2.0), (-1e-9, 1.0, 2.0), (-1e-16, 1.0, 2.0), (1e-15, 1.0, 2.0),
              (1e-14, 1.0, 2.0), (1e-12, 1.0, 1.0)]
    r_eigs = [(1.0, 2.0), (1e-13, 1.0), (0.9e-12, 1.0), (1.1e-12, 1.0), (1.5e-12, 1.0), (2.5e-12, 1.0),
              (5e-12, 1.0), (-1.0, 1.0)]
    for qe in q_eigs:
        for re in r_eigs:
            Q = V @ np.diag(qe) @ V.T
            R = U @ np.diag(re) @ U.T
            Q, R = 0.5 * (Q + Q.T), 0.5 * (R + R.T)
            eq, er = np.linalg.eigvalsh(Q), np.linalg.eigvalsh(R)
            r_ok = er[0] > rt * max(abs(er[0]), abs(er[-1]))
            q_ok = not (eq[0] < -rt * max(abs(eq[0]), abs(eq[-1])) * 1e3)
            out = L._validate_fast(data, torch.tensor(Q), torch.tensor(R), None, "alg1")
            assert (out is not None) == (r_ok and q_ok), (qe, re)
            if out is not None:
                assert out[3] == bool(eq[0] > 0), (qe, re)
    # Symmetric only to the symmetry tolerance (1e-10): the eigenvalue tests read the lower triangle, and so must
    # the certificates (the upper triangle of this R is positive definite, its lower one is not).
    c, s_ = math.cos(math.pi / 4), math.sin(math.pi / 4)
    U2 = np.array([[c, -s_], [s_, c]])
    for shift in (6e-11, -6e-11):
        R = U2 @ np.diag([1.0, 4e-11]) @ U2.T
        R[1, 0] += shift
        er = np.linalg.eigvalsh(R)
        r_ok = er[0] > rt * max(abs(er[0]), abs(er[-1]))
        out = L._validate_fast(data, torch.eye(n, dtype=torch.float64), torch.tensor(R), None, "alg1")
        assert (out is not None) == r_ok, shift
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                L._validate(data, torch.eye(n, dtype=torch.float64), torch.tensor(R), None, "alg1")
                general_ok = True
            except Exception:
                general_ok = False
        assert general_ok == r_ok, shift
        Q = V @ np.diag([1.0, 2.0, 4e-11]) @ V.T
        Q[2, 0] += shift
        eq = np.linalg.eigvalsh(Q)
        out = L._validate_fast(data, torch.tensor(Q), torch.eye(m, dtype=torch.float64), None, "alg1")
        if out is not None:
            assert out[3] == bool(eq[0] > 0), shift


def _errors(fn):
    try:
        fn()
    except Exception as exc:                                     # noqa: BLE001 (compared as type and text)
        return type(exc), str(exc)
    return None


def test_refusals_are_the_general_paths(monkeypatch, spy):
    # Every finding the single-problem path does not diagnose is handed to the general path: the same error.
    system, s = consensus_network()
    probe = SumOfSines.random(6, n_sines=20, band=(1.0, 100.0), seed=0)
    nominal = interval_data(simulate(system, s["x0"], dt=s["dt"], n_samples=s["n_samples"], substeps=40,
                                     probe=probe))
    bad = nominal.select(slice(None))
    bad.Ixu = bad.Ixu.clone()
    bad.Ixu[5, 1, 2] = float("inf")
    cases = [
        (nominal.select(slice(0, 40)), s["K0"]),                 # too few intervals: RankConditionError
        (bad, s["K0"]),                                          # non-finite data (checked on the data matrix)
        (nominal, torch.zeros(6, 6, dtype=T)),                   # marginal K0: StabilityError
    ]
    for data, K0 in cases:
        got = _errors(lambda: learn(data, s["Q"], s["R"], K0, algorithm="alg1"))
        ref = _errors(lambda: _general(monkeypatch, data, s["Q"], s["R"], K0, algorithm="alg1"))
        assert got is not None and got == ref
    # Non-finite data and a bad parameter: the data error is reported first, on both paths; a bad algorithm
    # (even an unhashable one) is a ParameterError.
    for kw in (dict(max_iter=0), dict(rank_rtol=2.0), dict(accuracy_tol=-1.0), dict(grad_steps=-1),
               dict(algorithm=["alg1"])):
        kw = {"algorithm": "alg1", **kw}
        got = _errors(lambda: learn(bad, s["Q"], s["R"], s["K0"], **kw))
        ref = _errors(lambda: _general(monkeypatch, bad, s["Q"], s["R"], s["K0"], **kw))
        assert got is not None and got == ref, kw
    assert spy and all(out is None for out in spy)
    A, B = random_unstable_system(4, 2, 3)
    K0 = torch.tensor(control.lqr(A, B, np.eye(4), np.eye(2))[0])
    data = interval_data(simulate(LinearSystem(A, B), torch.ones(4, dtype=T), dt=0.05, n_samples=80,
                                  probe=SumOfSines.random(2, n_sines=10, band=(0.1, 20.0), seed=3), K=K0))
    with pytest.raises(StabilityError, match="K0 does not stabilise"):
        learn(data, torch.eye(4, dtype=T), torch.eye(2, dtype=T), torch.zeros(2, 4, dtype=T), algorithm="alg1")


def test_warnings_and_flags_are_the_general_paths(monkeypatch, spy):
    # Coarse data (RK4 with few sub-steps) on a 16-state plant: the error estimate exceeds accuracy_tol.
    _, _, data = _random_data(16, 4, 16, substeps=10)
    Q, R = torch.eye(16, dtype=T), torch.eye(4, dtype=T)
    out = []
    for general in (False, True):
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            res = _general(monkeypatch, data, Q, R, algorithm="alg1") if general else learn(data, Q, R,
                                                                                              algorithm="alg1")
        out.append((res, [(x.category, str(x.message)) for x in w]))
    assert spy[0] is not None
    (a, wa), (b, wb) = out
    assert wa == wb and len(wa) == 1 and not bool(a.ok)
    _same(a, b, a.cond)
    # max_iter reached, flagged (check_stability=False) rather than raised
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        r1 = learn(data, Q, R, algorithm="alg1", max_iter=2, check_stability=False)
        r2 = _general(monkeypatch, data, Q, R, algorithm="alg1", max_iter=2, check_stability=False)
    assert not r1.converged and not r2.converged and bool(r1.ok) == bool(r2.ok) is False
    assert len(w) == 2 and str(w[0].message) == str(w[1].message) and "not valid" in str(w[0].message)


def test_not_taken_for_batches_grad_and_float32(spy):
    system, s = consensus_network()
    probe = SumOfSines.random(6, n_sines=20, band=(1.0, 100.0), seed=0)
    data = interval_data(simulate(system, s["x0"], dt=s["dt"], n_samples=s["n_samples"], substeps=10, probe=probe))
    learn(data, s["Q"], s["R"], s["K0"].expand(2, 6, 6), algorithm="alg1")               # a batch of gains
    learn(data, s["Q"], s["R"], s["K0"].clone().requires_grad_(True), algorithm="alg1")  # differentiable
    assert not spy
