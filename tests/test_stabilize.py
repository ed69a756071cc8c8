"""Learning without a stabilising gain: the data operator and certificate against numpy/python-control,
learn()'s refusal of a non-stabilising K0, value iteration from zero on the consensus, a random unstable
plants and the Kundur linearisation, all against control.lqr."""
import control
import numpy as np
import pytest
import torch
from conftest import random_unstable_system

from arrl_torch import (LinearSystem, RankConditionError, StabilityError, SumOfSines, consensus_network,
                        interval_data, learn, paper_camouflage, simulate)
from arrl_torch.stabilize import certify_stabilizing, data_operator, learn_from_scratch, learn_value_iteration

# Noise-free learning without a stabiliser ends in policy iteration, exact to the RK4 integral error
# amplified by the conditioning (docs/theory.md, sections 4 and 11).
GAIN_RTOL = 1e-6
# Data operator vs A'P + PA, PB: the least-squares fit inherits the RK4 integral error (~1e-8 relative).
OPERATOR_RTOL = 1e-6


def rel(K, K_ref):
    return np.linalg.norm(np.asarray(K) - K_ref) / np.linalg.norm(K_ref)


@pytest.fixture(scope="module")
def consensus_data():
    system, st = consensus_network("printed")
    traj = simulate(system, st["x0"], dt=0.01, n_samples=200, substeps=20,
                    probe=SumOfSines.random(6, n_sines=20, band=(1.0, 100.0), seed=0), camouflage=paper_camouflage(6))
    K_ref = control.lqr(system.A.numpy(), system.B.numpy(), st["Q"].numpy(), st["R"].numpy())[0]
    return system, st, interval_data(traj), K_ref


def _explore(A, B, seconds=4.0, dt=0.01, substeps=20, seed=0):
    n, m = B.shape
    system = LinearSystem(torch.as_tensor(A), torch.as_tensor(B))
    x0 = torch.randn(n, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    traj = simulate(system, x0, dt=dt, n_samples=int(seconds / dt), substeps=substeps,
                    probe=SumOfSines.random(m, n_sines=20, band=(1.0, 50.0), seed=seed))
    return interval_data(traj)


def test_data_operator_matches_model(consensus_data):
    system, _, data, _ = consensus_data
    op = data_operator(data)
    g = torch.Generator().manual_seed(1)
    P = torch.randn(6, 6, generator=g, dtype=torch.float64)
    P = P + P.T
    A, B = system.A.numpy(), system.B.numpy()
    H_ref = A.T @ P.numpy() + P.numpy() @ A
    np.testing.assert_allclose(op.H(P).numpy(), H_ref, atol=OPERATOR_RTOL * np.abs(H_ref).max())
    np.testing.assert_allclose(op.PB(P).numpy(), P.numpy() @ B, atol=OPERATOR_RTOL * np.abs(P.numpy() @ B).max())


def test_value_iteration_is_reproducible(consensus_data):
    # The same data, the same result bit for bit, call after call (LAPACK's default least squares on the CPU,
    # QR with column pivoting, differed at the rounding level from one call to the next).
    _, st, data, _ = consensus_data
    ops = [data_operator(data) for _ in range(3)]
    assert all(torch.equal(ops[0].Gamma_H, o.Gamma_H) and torch.equal(ops[0].Gamma_B, o.Gamma_B) for o in ops)
    Ks = [learn_value_iteration(data, st["Q"], st["R"], stop_when_stabilizing=True).K for _ in range(2)]
    assert torch.equal(Ks[0], Ks[1])


def test_learn_refuses_zero_gain_on_consensus(consensus_data):
    _, st, data, _ = consensus_data
    with pytest.raises(StabilityError, match="K0"):
        learn(data, st["Q"], st["R"], torch.zeros(6, 6, dtype=torch.float64))


def test_learn_refuses_destabilising_gain():
    A, B = random_unstable_system(5, 2, seed=3)
    data = _explore(A, B)
    with pytest.raises(StabilityError):
        learn(data, np.eye(5), np.eye(2), torch.zeros(2, 5, dtype=torch.float64), algorithm="alg1")


def test_certificate_agrees_with_eigenvalues():
    A, B = random_unstable_system(5, 2, seed=4)
    data = _explore(A, B)
    g = np.random.default_rng(0)
    K_lqr = control.lqr(A, B, np.eye(5), np.eye(2))[0]
    gains = [K_lqr, np.zeros((2, 5)), K_lqr * 0.05] + [K_lqr + 0.5 * g.standard_normal((2, 5)) for _ in range(7)]
    K = torch.tensor(np.stack(gains))
    stable, margin = certify_stabilizing(data, K)
    ref = np.array([np.linalg.eigvals(A - B @ k).real.max() < 0 for k in gains])
    assert ref.any() and (~ref).any()
    np.testing.assert_array_equal(stable.numpy(), ref)


def test_consensus_from_zero_gain(consensus_data):
    _, st, data, K_ref = consensus_data
    res, vi = learn_from_scratch(data, st["Q"], st["R"], algorithm="reduced")
    assert bool(vi.stabilizing.all())
    assert rel(res.K, K_ref) < GAIN_RTOL


def test_pure_value_iteration_converges(consensus_data):
    _, st, data, K_ref = consensus_data
    vi = learn_value_iteration(data, st["Q"], st["R"], tol=1e-10)
    assert vi.converged
    assert rel(vi.K, K_ref) < GAIN_RTOL


@pytest.mark.parametrize("n, m", [(8, 2), (10, 4)])
def test_random_unstable_without_stabiliser(n, m):
    # (A random 16 x 4 plant is too weakly excited by 20 sines a channel for a 1e-6 answer: [Ixx Ixu] has
    # singular values down to 1e-12 of the largest; the Kundur case below is the 15 x 4 test.)
    A, B = random_unstable_system(n, m, seed=5)
    assert np.linalg.eigvals(A).real.max() > 0
    data = _explore(A, B, seconds=6.0)
    K_ref = control.lqr(A, B, np.eye(n), np.eye(m))[0]
    res, _ = learn_from_scratch(data, np.eye(n), np.eye(m), algorithm="alg1")
    assert rel(res.K, K_ref) < GAIN_RTOL


def test_kundur_without_stabiliser():
    kundur = pytest.importorskip("arrl_torch.systems.kundur")
    grid = kundur.KundurGrid()
    red = grid.reduced()
    A, B = red.A, red.B
    Q, R = grid.Q_paper(), torch.eye(4, dtype=torch.float64)
    K_ref = control.lqr(A.numpy(), B.numpy(), Q.numpy(), R.numpy())[0]
    x0 = 0.01 * torch.randn(15, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    traj = simulate(LinearSystem(A, B), x0, dt=0.01, n_samples=500, substeps=20,
                    probe=SumOfSines.random(4, n_sines=20, band=(1.0, 100.0), seed=0, amplitude=0.01))
    res, vi = learn_from_scratch(interval_data(traj), Q, R, algorithm="alg1")
    assert rel(res.K, K_ref) < GAIN_RTOL


def test_rank_deficient_data_is_refused(consensus_data):
    _, st, data, _ = consensus_data
    with pytest.raises(RankConditionError, match="more independent intervals"):
        data_operator(data.select(slice(0, 30)))


def test_bad_safety_is_refused(consensus_data):
    _, st, data, _ = consensus_data
    with pytest.raises(ValueError, match="safety"):
        learn_value_iteration(data, st["Q"], st["R"], safety=2.0)
