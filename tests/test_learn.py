"""Learned gains against control.lqr; data identities; batching; gradients; bad input."""
import warnings

import control
import numpy as np
import pytest
import torch

from arrl_torch import (FunctionCamouflage, IntervalData, LinearSystem, RankConditionError, ShapeError, StabilityError,
                        SumOfSines, consensus_network, interval_data, learn, learn_unfactored, paper_camouflage,
                        paper_gamma, rank_report, simulate)
from arrl_torch.linalg import full_to_sym, sym_weights

from conftest import random_stable_system, random_unstable_system

T = torch.float64
CONSENSUS_RTOL = 1e-8    # noise-free data, exact (RK4, 40 sub-steps) integrals (docs/theory.md, section 4)
RANDOM_RTOL = 1e-6       # random systems: RK4 integral error times cond(Theta_k) (conditioning reported per case)
COND_EPS = 1e-15         # relative accuracy of the RK4 interval data; tolerance = max(RANDOM_RTOL, cond * this)


def rel(K, K_ref):
    return float(np.linalg.norm(np.asarray(K) - K_ref) / np.linalg.norm(K_ref))


@pytest.fixture(scope="module")
def consensus():
    system, s = consensus_network()
    K_ref, _, _ = control.lqr(system.A.numpy(), system.B.numpy(), s["Q"].numpy(), s["R"].numpy())
    probe = SumOfSines.random(6, n_sines=20, band=(1.0, 100.0), seed=0)
    kw = dict(dt=s["dt"], n_samples=s["n_samples"], substeps=40, probe=probe)
    nominal = interval_data(simulate(system, s["x0"], **kw))
    camo = interval_data(simulate(system, s["x0"], camouflage=paper_camouflage(6), gamma=paper_gamma(), **kw))
    return system, s, K_ref, probe, nominal, camo


def test_consensus_alg1_nominal(consensus):
    _, s, K_ref, _, nominal, _ = consensus
    res = learn(nominal, s["Q"], s["R"], s["K0"], algorithm="alg1")
    assert res.converged and rel(res.K, K_ref) < CONSENSUS_RTOL
    assert res.K_history.shape == (res.iterations + 1, 6, 6)


@pytest.mark.parametrize("algorithm", ["alg2", "reduced"])
def test_consensus_arrl_paper_camouflage(consensus, algorithm):
    _, s, K_ref, _, _, camo = consensus
    res = learn(camo, s["Q"], s["R"], s["K0"], algorithm=algorithm)
    assert res.converged and rel(res.K, K_ref) < CONSENSUS_RTOL


def test_alg1_ignoring_camouflage_is_far_off(consensus):
    _, s, K_ref, _, _, camo = consensus
    res = learn(camo, s["Q"], s["R"], s["K0"], algorithm="alg1", check_stability=False)
    assert rel(res.K, K_ref) > 0.1


def test_alg2_rank_deficiency_of_paper_camouflage_is_reported(consensus):
    """F = c(t) I repeats columns of Ixpsi: rank <= 21 + 36 + 21 = 78 < 93 (docs/theory.md, section 3), not refused."""
    rep = rank_report(consensus[5])
    assert rep["blocks"]["Ixpsi"]["rank"] == 21 and rep["alg2"]["rank"] == 78 and rep["alg2"]["required"] == 93
    assert rep["alg1"]["rank"] == rep["alg1"]["required"] == 57


def test_consensus_generic_full_camouflage(consensus):
    system, s, K_ref, probe, _, _ = consensus
    g = torch.Generator().manual_seed(5)
    G1, G2 = torch.randn(6, 6, generator=g, dtype=T) * 0.05, torch.randn(6, 6, generator=g, dtype=T) * 0.05
    cam = FunctionCamouflage(lambda t: torch.sin(3 * t) * G1 + torch.cos(7 * t) * G2, 6, 6)
    data = interval_data(simulate(system, s["x0"], dt=0.01, n_samples=300, substeps=40, probe=probe, camouflage=cam))
    for algorithm in ("alg2", "reduced"):
        assert rel(learn(data, s["Q"], s["R"], s["K0"], algorithm=algorithm).K, K_ref) < CONSENSUS_RTOL


def test_data_matrices_satisfy_the_hand_derived_identity(consensus):
    """d/dt x'Px = x'(A'P + PA)x + 2 v'B'Px for any symmetric P, v = u + psi, integrated per interval."""
    system, _, _, _, _, camo = consensus
    g = torch.Generator().manual_seed(1)
    M = torch.randn(6, 6, generator=g, dtype=T); P = M + M.T
    A, B = system.A, system.B
    w = sym_weights(6)
    lhs = camo.dxx @ (w * full_to_sym(P))
    rhs = camo.Ixx @ (w * full_to_sym(A.T @ P + P @ A)) \
        + 2 * torch.einsum("lij,ji->l", camo.Ixu + camo.Ixpsi, B.T @ P)
    torch.testing.assert_close(lhs, rhs, rtol=0, atol=1e-11 * float(lhs.abs().max()))
    # and the eavesdropper's identity: x(t+T) - x(t) = A int x + B int (u + psi)
    torch.testing.assert_close(camo.dx, camo.Ix @ A.T + (camo.Iu + camo.Ipsi) @ B.T, rtol=0, atol=1e-12)


def test_factored_equals_paper_formulation(consensus):
    _, s, _, _, nominal, _ = consensus
    K_paper = learn_unfactored(nominal, s["Q"], s["R"], s["K0"], iterations=12)
    K_fact = learn(nominal, s["Q"], s["R"], s["K0"], algorithm="alg1").K
    torch.testing.assert_close(K_fact, K_paper, rtol=1e-9, atol=1e-9)


def _numpy_iteration(data, Q, R, K):
    """One iteration as printed (Theta_k with Kronecker products, numpy's SVD-based lstsq): K_{k+1}."""
    n, m = data.n, data.m
    a, b = np.triu_indices(n)
    Ixx = data.Ixx.numpy()
    X = np.zeros((Ixx.shape[0], n, n))
    X[:, a, b] = Ixx
    X[:, b, a] = Ixx
    Mxx = X.transpose(0, 2, 1).reshape(-1, n * n)                    # column-stacking vec
    Mxu = data.Ixu.numpy().reshape(-1, n * m)                          # vec(U') = row-major flatten of U
    K, Q, R = np.asarray(K), np.asarray(Q), np.asarray(R)
    w = np.where(a == b, 1.0, 2.0)
    Theta = np.hstack([data.dxx.numpy() * w, -2 * Mxx @ np.kron(np.eye(n), K.T @ R) - 2 * Mxu @ np.kron(np.eye(n), R)])
    Phi = -Mxx @ (Q + K.T @ R @ K).T.reshape(-1)
    sol = np.linalg.lstsq(Theta, Phi, rcond=None)[0]
    p = n * (n + 1) // 2
    return sol[p:p + n * m].reshape(n, m).T


def test_kept_factorisation_follows_the_gain(consensus):
    # The solver keeps the matrices and the QR of the last K (for the residual and the error estimate): an
    # in-place change of K, or another K, must give that K's iteration (numpy lstsq of the re-formed Theta_k).
    import importlib
    L = importlib.import_module("arrl_torch.learn")
    _, s, K_ref, _, nominal, _ = consensus
    Q, R, K0 = L._validate(nominal, s["Q"], s["R"], s["K0"], "alg1")
    fac = L._Factored(nominal, R, "alg1")
    fac.rank_check(K0, Q)
    K = K0.clone()
    for K_in in (K0.numpy(), 0.5 * (K0.numpy() + K_ref), K_ref):
        K.copy_(torch.tensor(K_in))
        _, K_next, _, _ = fac.step(K, Q)
        ref = _numpy_iteration(nominal, Q, R, K_in)
        assert np.linalg.norm(K_next.numpy() - ref) <= 1e-9 * np.linalg.norm(ref)


def test_start_at_the_optimum(consensus):
    # From K0 = K*, the first change is already below 1e-7 (but not below tol = 1e-15): the contraction stop
    # needs a second change, and the result is python-control's gain.
    _, s, K_ref, _, nominal, _ = consensus
    res = learn(nominal, s["Q"], s["R"], torch.tensor(K_ref), algorithm="alg1", tol=1e-15)
    assert res.converged and res.iterations >= 3 and rel(res.K, K_ref) < CONSENSUS_RTOL


CASES = [(2, 1, 0), (3, 1, 8), (4, 2, 1), (6, 3, 2), (8, 8, 3), (10, 2, 4), (12, 6, 5), (16, 4, 6), (16, 16, 7)]


@pytest.mark.parametrize("n, m, seed", CASES)
def test_random_systems_match_python_control(n, m, seed):
    A, B = random_stable_system(n, m, seed)
    K_ref, _, _ = control.lqr(A, B, np.eye(n), np.eye(m))
    p = n * (n + 1) // 2
    # Twice the rank requirement of intervals (Remark 2), intervals of 0.1 s (two 0.05 s samples) and a
    # 0.1-10 rad/s probe: a 16-state plant driven by 4 inputs needs the long window to be conditioned
    # (with 0.05 s intervals, cond(Theta_0) ~ 1e10 and the error 3e-6).
    L = 2 * (p + n * m)
    probe = SumOfSines.random(m, n_sines=max(20, 2 * n), band=(0.1, 10.0), seed=seed)
    x0 = torch.tensor(np.random.default_rng(seed).standard_normal(n))
    data = interval_data(simulate(LinearSystem(A, B), x0, dt=0.05, n_samples=2 * L, substeps=20, probe=probe),
                         samples_per_interval=2)
    res = learn(data, torch.eye(n, dtype=T), torch.eye(m, dtype=T), algorithm="alg1")
    err = rel(res.K, K_ref)
    print(f"n={n} m={m}: rel error {err:.2e}, cond(Theta_0) {res.cond:.2e}")
    # Forward error <= cond x data error; the RK4 data are accurate to ~1e-15 relative.
    assert err < max(RANDOM_RTOL, COND_EPS * res.cond)


def test_unstable_plant_with_stabilising_k0_and_camouflage():
    A, B = random_unstable_system(6, 2, 11)
    K_ref, _, _ = control.lqr(A, B, np.eye(6), np.eye(2))
    # A designer's stabiliser from a 20 % wrong model.
    K0, _, _ = control.lqr(1.2 * A, 0.8 * B, np.eye(6), np.eye(2))
    K0 = torch.tensor(K0)
    probe = SumOfSines.random(2, n_sines=20, band=(0.1, 20.0), seed=1)
    cam = paper_camouflage(6, 2)
    data = interval_data(simulate(LinearSystem(A, B), torch.ones(6, dtype=T), dt=0.05, n_samples=200, substeps=10,
                                  probe=probe, K=K0, camouflage=cam))
    for algorithm in ("alg2", "reduced"):
        res = learn(data, torch.eye(6, dtype=T), torch.eye(2, dtype=T), K0, algorithm=algorithm)
        assert rel(res.K, K_ref) < RANDOM_RTOL


def test_batched_learning_equals_loop():
    mats = [random_stable_system(4, 2, s) for s in range(5)]
    A = torch.tensor(np.stack([a for a, _ in mats])); B = torch.tensor(np.stack([b for _, b in mats]))
    probe = SumOfSines.random(2, n_sines=10, band=(0.1, 20.0), seed=2)
    data = interval_data(simulate(LinearSystem(A, B), torch.ones(4, dtype=T), dt=0.05, n_samples=60, probe=probe,
                                  camouflage=paper_camouflage(4, 2)))
    Q, R = torch.eye(4, dtype=T), torch.eye(2, dtype=T)
    batched = learn(data, Q, R, algorithm="reduced", max_iter=8, tol=0.0)
    for i in range(5):
        one = IntervalData(**{k: (v[i] if isinstance(v, torch.Tensor) else v) for k, v in vars(data).items()})
        single = learn(one, Q, R, algorithm="reduced", max_iter=8, tol=0.0)
        torch.testing.assert_close(batched.K[i], single.K, rtol=1e-12, atol=1e-12)


@pytest.fixture(scope="module")
def consensus_batch(consensus):
    """40 explorations of the consensus network (paper camouflage), batch shape (5, 8)."""
    system, s, K_ref, _, _, _ = consensus
    probe = SumOfSines.random(6, n_sines=20, band=(1.0, 100.0), seed=3, batch_shape=(5, 8))
    data = interval_data(simulate(system, s["x0"], dt=s["dt"], n_samples=s["n_samples"], substeps=40, probe=probe,
                                  camouflage=paper_camouflage(6)))
    return s, K_ref, data


@pytest.mark.parametrize("algorithm", ["reduced", "alg1", "alg2"])
def test_chunked_batch_equals_unchunked(consensus_batch, monkeypatch, algorithm):
    # A large batch is solved chunk by chunk (_Chunked): with every chunk on the same least-squares path the
    # result is the unchunked one bit for bit (the error estimate's draw and the condition estimate's start are
    # drawn for the whole batch); Algorithm 2's per-chunk fall-back to Householder QR moves it at rounding level.
    import importlib
    L = importlib.import_module("arrl_torch.learn")
    s, K_ref, data = consensus_batch
    monkeypatch.setattr(L, "CHUNK_BYTES", 1)            # chunks of NORMAL_MIN_BATCH = 16: 40 -> 20 + 20
    assert isinstance(L._factor(data, s["R"], algorithm, data.batch_shape, L.RANK_RTOL), L._Chunked)
    kw = dict(algorithm=algorithm, check_stability=algorithm != "alg1")
    chunked = learn(data, s["Q"], s["R"], s["K0"], **kw)
    monkeypatch.setattr(L, "CHUNKING", False)
    whole = learn(data, s["Q"], s["R"], s["K0"], **kw)
    assert chunked.iterations == whole.iterations and chunked.rank == whole.rank and chunked.cond == whole.cond
    for name in ("K", "P", "K_history", "P_history", "residual", "K_error_estimate", "ok"):
        a, b = getattr(chunked, name), getattr(whole, name)
        assert a.shape == b.shape and a.shape[:2] == (5, 8)
        if algorithm == "alg2":
            # (the relative residual is itself at rounding level, ~1e-14: compared absolutely; the error estimate
            # is here the difference of K and two Newton steps on perturbed data, ~1e-6 of K: a rounding-level
            # move of K moves it by ~1e-7 relative)
            atol = 1e-15 if name == "residual" else 1e-10 * float(b.double().abs().max())
            torch.testing.assert_close(a, b, rtol=1e-5 if name == "K_error_estimate" else 1e-10, atol=atol)
        else:
            assert torch.equal(a, b), name
    if algorithm != "alg1":
        # and against the independent reference
        for K in chunked.K.reshape(-1, 6, 6):
            assert rel(K, K_ref) < CONSENSUS_RTOL


@pytest.mark.parametrize("tol, max_iter, horizon", [(1e-10, 50, None), (1e-6, 50, None), (1e-15, 50, None),
                                                     (1e-10, 1, None), (1e-10, 2, None), (1e-10, 4, None),
                                                     (1e-10, 50, 1), (1e-10, 50, 5), (1e-10, 50, 30), (1e-10, 6, 3)])
def test_chunk_major_iteration_equals_batch_wide(consensus_batch, monkeypatch, tol, max_iter, horizon):
    # A chunked batch iterates chunk by chunk up to a horizon (_Chunked.iterate) and applies the batch-wide stopping
    # test afterwards: iterates, stopping iteration, flags and the error estimate are those of the batch-wide
    # loop (every chunk once per iteration), bit for bit: with the first chunk's own stop as the horizon, with a
    # horizon before the stop (extended iteration by iteration) and after it (the chunks cut back to the stop, their
    # kept K-problems at the last iterate recomputed), and for an iteration cut off by max_iter (not converged).
    import importlib
    L = importlib.import_module("arrl_torch.learn")
    s, K_ref, data = consensus_batch
    monkeypatch.setattr(L, "CHUNK_BYTES", 1)            # chunks of NORMAL_MIN_BATCH = 16: 40 -> 20 + 20
    monkeypatch.setattr(L, "CHUNK_HORIZON", horizon)
    kw = dict(algorithm="reduced", tol=tol, max_iter=max_iter, check_stability=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        major = learn(data, s["Q"], s["R"], s["K0"], **kw)
        monkeypatch.setattr(L, "CHUNK_MAJOR", False)
        wide = learn(data, s["Q"], s["R"], s["K0"], **kw)
    assert (major.iterations, major.converged) == (wide.iterations, wide.converged)
    assert wide.converged == (max_iter > 6)
    for name in ("K", "P", "K_history", "P_history", "residual", "K_error_estimate", "ok", "element_converged"):
        assert torch.equal(getattr(major, name), getattr(wide, name)), name


def test_chunked_batch_keeps_float32_and_grad(consensus_batch, monkeypatch):
    import importlib
    L = importlib.import_module("arrl_torch.learn")
    s, K_ref, data = consensus_batch
    monkeypatch.setattr(L, "CHUNK_BYTES", 1)
    d32 = IntervalData(**{k: (v.float() if isinstance(v, torch.Tensor) else v) for k, v in vars(data).items()})
    res = learn(d32, s["Q"].float(), s["R"].float(), s["K0"].float(), check_stability=False)
    assert res.K.dtype == res.P.dtype == res.K_error_estimate.dtype == torch.float32
    grads = []
    for chunking in (True, False):
        monkeypatch.setattr(L, "CHUNKING", chunking)
        Ixx = data.Ixx.clone().requires_grad_()
        dg = IntervalData(**{**vars(data), "Ixx": Ixx})
        K = learn(dg, s["Q"], s["R"], s["K0"]).K
        grads.append(torch.autograd.grad((K * K).sum(), Ixx)[0])
    assert torch.equal(grads[0], grads[1])


def test_gradcheck_through_simulate_and_learn():
    A = torch.tensor([[-1.0, 0.5], [0.2, -2.0]], dtype=T, requires_grad=True)
    B = torch.tensor([[1.0], [0.5]], dtype=T)
    Q, R = torch.eye(2, dtype=T), torch.eye(1, dtype=T)
    probe = SumOfSines.random(1, n_sines=6, band=(1.0, 20.0), seed=1)

    def K_of(A, c):
        cam = FunctionCamouflage(lambda t: (c[0] * torch.sin(t) + c[1]) * torch.ones(1, 2, dtype=T), 1, 2)
        tr = simulate(LinearSystem(A, B), torch.tensor([1.0, -0.5], dtype=T), dt=0.05, n_samples=30, substeps=4,
                      probe=probe, camouflage=cam)
        return learn(interval_data(tr), Q, R, algorithm="reduced").K

    c = torch.tensor([0.3, 0.1], dtype=T, requires_grad=True)
    assert torch.autograd.gradcheck(K_of, (A, c))


def test_rank_error_says_how_many_intervals_are_missing(consensus):
    _, s, _, _, nominal, _ = consensus
    with pytest.raises(RankConditionError, match=r"shape \(40, 57\) has rank (\d+), 57 is needed") as info:
        learn(nominal.select(slice(0, 40)), s["Q"], s["R"], s["K0"], algorithm="alg1")
    import re
    rank = int(re.search(r"has rank (\d+)", str(info.value)).group(1))
    assert rank <= 40 and f"collect at least {57 - rank} more independent intervals" in str(info.value)


def test_non_stabilising_k0_is_detected_from_data():
    A, B = random_unstable_system(4, 2, 3)
    probe = SumOfSines.random(2, n_sines=10, band=(0.1, 20.0), seed=3)
    K0, _, _ = control.lqr(A, B, np.eye(4), np.eye(2))
    data = interval_data(simulate(LinearSystem(A, B), torch.ones(4, dtype=T), dt=0.05, n_samples=80,
                                  probe=probe, K=torch.tensor(K0)))
    with pytest.raises(StabilityError, match="K0 does not stabilise"):
        learn(data, torch.eye(4, dtype=T), torch.eye(2, dtype=T), torch.zeros(2, 4, dtype=T), algorithm="alg1")


def test_marginal_k0_on_consensus_is_detected(consensus):
    """A has an eigenvalue at 0: K0 = 0 makes the policy evaluation singular (docs/theory.md, section 1)."""
    _, s, _, _, nominal, _ = consensus
    with pytest.raises(StabilityError, match="K0 does not stabilise"):
        learn(nominal, s["Q"], s["R"], torch.zeros(6, 6, dtype=T), algorithm="alg1")


def test_bad_input(consensus):
    _, s, _, _, nominal, camo = consensus
    with pytest.raises(ValueError, match="algorithm: expected one of"):
        learn(nominal, s["Q"], s["R"], s["K0"], algorithm="alg3")
    with pytest.raises(ValueError, match="needs the camouflage record"):
        learn(nominal, s["Q"], s["R"], s["K0"], algorithm="alg2")
    with pytest.raises(ShapeError, match=r"K0: expected shape \(\*batch, 6, 6\)"):
        learn(nominal, s["Q"], s["R"], torch.zeros(6, 5, dtype=T))
    with pytest.raises(ValueError, match="R: expected a positive definite"):
        learn(nominal, s["Q"], torch.zeros(6, 6, dtype=T), s["K0"])
    with pytest.raises(ValueError, match="Q: expected a symmetric"):
        learn(nominal, s["Q"] + torch.triu(torch.ones(6, 6, dtype=T), 1), s["R"], s["K0"])
    bad = nominal.select(slice(None))
    bad.Ixx = bad.Ixx.clone(); bad.Ixx[3, 2] = float("nan")
    with pytest.raises(ValueError, match=r"data.Ixx: 1 of .* NaN"):
        learn(bad, s["Q"], s["R"], s["K0"])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu(consensus):
    system, s, K_ref, probe, _, _ = consensus
    dev = torch.device("cuda")
    sys_gpu = LinearSystem(system.A.to(dev), system.B.to(dev))
    probe_gpu = SumOfSines(probe.amplitude.to(dev), probe.freq.to(dev), probe.phase.to(dev))
    data = interval_data(simulate(sys_gpu, s["x0"].to(dev), dt=0.01, n_samples=200, substeps=40, probe=probe_gpu,
                                  camouflage=paper_camouflage(6, device=dev)))
    res = learn(data, s["Q"].to(dev), s["R"].to(dev), s["K0"].to(dev), algorithm="reduced")
    assert res.K.device.type == "cuda" and rel(res.K.cpu(), K_ref) < CONSENSUS_RTOL


def test_batched_normal_equations_match_numpy_lstsq():
    # The batched least-squares path (normal equations, one refinement step) against numpy's SVD-based lstsq,
    # and its fall-back to Householder QR when the problem is too ill-conditioned for it.
    import importlib
    L = importlib.import_module("arrl_torch.learn")
    g = np.random.default_rng(3)
    fac = object.__new__(L._Factored)
    fac.normal_ok = True
    for scale in (1.0, 1e-9):
        A = g.standard_normal((32, 57, 36)) @ np.diag(np.logspace(0, np.log10(scale), 36))
        r = g.standard_normal((32, 57, 2))
        x = fac._lstsq(torch.tensor(A), torch.tensor(r)).numpy()
        for i in range(32):
            ref = np.linalg.lstsq(A[i], r[i], rcond=None)[0]
            assert np.linalg.norm(x[i] - ref) <= 1e-12 * np.linalg.cond(A[i]) * np.linalg.norm(ref)


@pytest.mark.parametrize("algorithm", ["alg1", "reduced", "alg2"])
def test_unbatched_fast_path_equals_batched_path(consensus, algorithm):
    # One unbatched problem runs a dedicated no-grad path (Algorithm 1 and the reduced ARRL: the single-problem CPU
    # solver, arrl_torch._single; Algorithm 2: _step_flat, one-sync convergence test); the same problem as a batch
    # of one runs the general path. They must agree to rounding.
    _, s, _, _, nominal, camo = consensus
    data = nominal if algorithm == "alg1" else camo
    one = IntervalData(**{k: (v.unsqueeze(0) if isinstance(v, torch.Tensor) else v) for k, v in vars(data).items()})
    flat = learn(data, s["Q"], s["R"], s["K0"], algorithm=algorithm)
    batched = learn(one, s["Q"], s["R"], s["K0"], algorithm=algorithm)
    assert flat.iterations == batched.iterations
    for name in ("K", "P", "P_history", "K_history"):
        torch.testing.assert_close(getattr(flat, name), getattr(batched, name)[0], rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(flat.residual, batched.residual[0], rtol=1e-6, atol=1e-15)
    torch.testing.assert_close(flat.K_error_estimate, batched.K_error_estimate[0], rtol=1e-6, atol=0)
    assert abs(flat.cond - batched.cond) <= 1e-9 * batched.cond
    assert bool(flat.ok) == bool(batched.ok[0]) and bool(flat.element_converged) == bool(batched.element_converged[0])


def test_learn_under_inference_mode(consensus):
    # Inference tensors have no version counter (the cache key of the kept factorisation reads it): learn must
    # work under torch.inference_mode and give the same gain.
    _, s, K_ref, _, nominal, _ = consensus
    ref = learn(nominal, s["Q"], s["R"], s["K0"], algorithm="alg1")
    with torch.inference_mode():
        got = learn(nominal, s["Q"], s["R"], s["K0"], algorithm="alg1")
        data_inf = IntervalData(**{k: (v.clone() if isinstance(v, torch.Tensor) else v) for k, v in vars(nominal).items()})
        got2 = learn(data_inf, s["Q"].clone(), s["R"].clone(), s["K0"].clone(), algorithm="reduced")
    torch.testing.assert_close(got.K, ref.K, rtol=1e-12, atol=1e-12)
    assert rel(got2.K, K_ref) < 1e-6
    assert got.iterations == ref.iterations
