"""Noise generators: statistics against their stated distributions, the SDE discretisation against the
continuous Lyapunov equation (scipy), the measured-integral models against numpy quadrature, seeds."""
import numpy as np
import pytest
import scipy.linalg
import torch

from arrl_torch import LinearSystem, SumOfSines, consensus_network, interval_data, paper_camouflage, simulate
from arrl_torch.noise import head, measure, noise_scale, white_process_noise

# Sample statistics of N independent draws: a mean is within 5 standard errors (false alarm ~ 6e-7 per entry).
Z_SE = 5.0
# Sample covariance of N Gaussian draws: entry (i, j) has standard error sqrt((S_ii S_jj + S_ij^2) / N).
# Stationary variance of the discretised SDE: statistical error of 4000 draws (~2.2 %) plus the O(h) bias
# of the step-held noise (h |a| = 1e-2 here): 8 % covers both.
SDE_VAR_RTOL = 0.08
# Noise-free "exact_plus_noise" integrals equal the simulator's to round-off.
EXACT_ATOL = 1e-15
# numpy.trapezoid against the trapezoid model: the same sums, different order of operations.
TRAP_RTOL = 1e-12


def _cov_se(S, N):
    d = np.diag(S)
    return np.sqrt((np.outer(d, d) + S ** 2) / N)


def test_process_noise_step_statistics():
    G = torch.tensor([[1.0, 0.0], [0.5, 2.0], [0.0, -1.0]], dtype=torch.float64)
    W = torch.tensor([[2.0, 0.3], [0.3, 0.5]], dtype=torch.float64)
    dt, substeps = 0.01, 4
    h = dt / substeps
    w = white_process_noise(G, W, dt=dt, n_samples=50, substeps=substeps, draws=400, seed=3)
    assert w.shape == (400, 200, 3)
    z = w.reshape(-1, 3).numpy()
    N = z.shape[0]
    S_ref = (G @ W @ G.T).numpy() / h
    np.testing.assert_array_less(np.abs(z.mean(0)), Z_SE * np.sqrt(np.diag(S_ref) / N))
    S = np.cov(z.T)
    np.testing.assert_array_less(np.abs(S - S_ref), Z_SE * _cov_se(S_ref, N))
    # independence across steps: lag-1 correlation of one channel is zero
    c = (z.reshape(400, 200, 3)[:, 1:, 0] * z.reshape(400, 200, 3)[:, :-1, 0]).mean()
    assert abs(c) < Z_SE * S_ref[0, 0] / np.sqrt(N)


def test_process_noise_stationary_covariance_matches_lyapunov():
    A = np.array([[-1.0, 0.5], [-0.5, -2.0]])
    G = np.array([[1.0], [0.5]])
    W = np.array([[0.8]])
    dt, substeps, S = 0.05, 5, 100                                   # 5 s >> the slowest time constant 1 s
    draws = 4000
    w = white_process_noise(torch.tensor(G), torch.tensor(W), dt=dt, n_samples=S, substeps=substeps,
                            draws=draws, seed=11)
    system = LinearSystem(torch.tensor(A).expand(draws, 2, 2), torch.zeros(draws, 2, 1, dtype=torch.float64))
    x0 = torch.zeros(draws, 2, dtype=torch.float64)
    traj = simulate(system, x0, dt=dt, n_samples=S, substeps=substeps, process_noise=w, integrals=False)
    X = traj.x[:, -1, :].numpy()
    Sigma_ref = scipy.linalg.solve_continuous_lyapunov(A, -G @ W @ G.T)
    Sigma_ref_T = Sigma_ref - scipy.linalg.expm(A * dt * S) @ Sigma_ref @ scipy.linalg.expm(A * dt * S).T
    np.testing.assert_allclose(np.cov(X.T), Sigma_ref_T, rtol=SDE_VAR_RTOL, atol=SDE_VAR_RTOL * Sigma_ref_T.max())


def test_process_noise_rejects_bad_intensity():
    G = torch.eye(2, dtype=torch.float64)
    with pytest.raises(ValueError, match="W"):
        white_process_noise(G, -torch.eye(2, dtype=torch.float64), dt=0.01, n_samples=3)
    with pytest.raises(ValueError, match="W"):
        white_process_noise(G, torch.eye(3, dtype=torch.float64), dt=0.01, n_samples=3)


@pytest.fixture(scope="module")
def consensus_traj():
    system, st = consensus_network("printed")
    probe = SumOfSines.random(6, n_sines=8, band=(1.0, 30.0), seed=0)
    return simulate(system, st["x0"], dt=1e-3, n_samples=400, substeps=1, probe=probe)


def test_measurement_noise_mean_and_std(consensus_traj):
    sigma_rel = 1e-2
    meas = measure(consensus_traj, sigma_rel=sigma_rel, draws=200, seed=5)
    e = (meas.x - consensus_traj.x).numpy()                          # (200, S+1, 6)
    s_ref = sigma_rel * np.sqrt((consensus_traj.x.numpy() ** 2).mean(0))
    N = e.shape[0] * e.shape[1]
    z = e / s_ref
    np.testing.assert_array_less(np.abs(z.reshape(-1, 6).mean(0)), Z_SE / np.sqrt(N))
    np.testing.assert_allclose(np.cov(z.reshape(-1, 6).T), np.eye(6), atol=Z_SE * np.sqrt(2.0 / N))
    np.testing.assert_allclose(noise_scale(consensus_traj.x, sigma_rel).squeeze().numpy(), s_ref, rtol=1e-12)


def test_noise_free_measurement_is_exact(consensus_traj):
    meas = measure(consensus_traj, sigma_rel=0.0, draws=2, seed=0)
    for name in ("x", "Ixx", "Ixu", "Ix", "Iu"):
        np.testing.assert_allclose(getattr(meas, name)[1].numpy(), getattr(consensus_traj, name).numpy(),
                                   rtol=0, atol=EXACT_ATOL)


def test_integral_noise_bias_is_h_sigma_squared(consensus_traj):
    # E[trap(y y') - trap(x x')] = h Sigma per sample interval on the diagonal products.
    sigma = torch.full((6,), 0.05, dtype=torch.float64)
    draws = 2000
    meas = measure(consensus_traj, sigma=sigma, draws=draws, seed=9)
    d = (meas.Ixx - consensus_traj.Ixx).sum(-2).numpy()               # (draws, p): summed over the record
    T = consensus_traj.dt * consensus_traj.Ixx.shape[-2]
    a, b = np.triu_indices(6)
    ref = np.where(a == b, T * 0.05 ** 2, 0.0)
    se = d.std(0) / np.sqrt(draws)
    np.testing.assert_array_less(np.abs(d.mean(0) - ref), Z_SE * se)


def test_trapezoid_model_matches_numpy(consensus_traj):
    meas = measure(consensus_traj, sigma_rel=1e-3, draws=1, seed=2, integrals="trapezoid")
    y = meas.x[0].numpy()
    a, b = np.triu_indices(6)
    q = y[:, a] * y[:, b]
    ref = np.trapezoid(q, dx=consensus_traj.dt, axis=0)
    np.testing.assert_allclose(meas.Ixx[0].sum(0).numpy(), ref, rtol=TRAP_RTOL)


def test_seeds_repeat_and_differ(consensus_traj):
    a = measure(consensus_traj, sigma_rel=1e-3, draws=3, seed=1)
    b = measure(consensus_traj, sigma_rel=1e-3, draws=3, seed=1)
    c = measure(consensus_traj, sigma_rel=1e-3, draws=3, seed=2)
    assert torch.equal(a.x, b.x) and torch.equal(a.Ixx, b.Ixx)
    assert not torch.equal(a.x, c.x)
    assert not torch.equal(a.x[0], a.x[1])                            # draws are independent
    G = torch.eye(2, dtype=torch.float64)
    w1 = white_process_noise(G, G, dt=0.01, n_samples=5, seed=4)
    w2 = white_process_noise(G, G, dt=0.01, n_samples=5, seed=4)
    assert torch.equal(w1, w2)


def test_input_noise_and_camouflage_record(consensus_traj):
    system, st = consensus_network("printed")
    F = paper_camouflage(6)
    traj = simulate(system, st["x0"], dt=1e-3, n_samples=50, substeps=1,
                    probe=SumOfSines.random(6, n_sines=4, seed=1), camouflage=F)
    with pytest.raises(ValueError, match="camouflage"):
        measure(traj, sigma_rel=1e-3)
    meas = measure(traj, sigma_rel=1e-3, input_sigma_rel=1e-2, draws=2, seed=0, camouflage=F)
    e = meas.x - traj.x
    Ft = torch.stack([F(t) for t in traj.t])
    np.testing.assert_allclose((meas.psi - traj.psi).numpy(), (Ft @ e.unsqueeze(-1)).squeeze(-1).numpy(),
                               atol=1e-15)
    assert not torch.equal(meas.u[0], traj.u)
    data = interval_data(head(meas, 40), samples_per_interval=10)
    assert data.L == 4 and data.batch_shape == (2,)


@pytest.mark.parametrize("chunk", [1, 4400, 1 << 30])
def test_a_draw_does_not_depend_on_the_others(monkeypatch, chunk):
    """With one seed per draw, draw i's record is that of measuring it alone, whatever the draws beside it and
    however many draws measure() forms at a time (its temporaries: a few draws at a time)."""
    import arrl_torch.noise as noise
    system, st = consensus_network("printed")
    F = paper_camouflage(6)
    traj = simulate(system, st["x0"], dt=1e-3, n_samples=60, substeps=1,
                    probe=SumOfSines.random(6, n_sines=4, seed=1), camouflage=F)
    seeds = [11, 12, 13, 14, 15]
    monkeypatch.setattr(noise, "_CHUNK_ELEMENTS", chunk)       # 1: a draw at a time; 4400: 2 (61 x 36 a draw)
    both = measure(traj, sigma_rel=1e-3, input_sigma_rel=1e-3, seed=seeds, camouflage=F)
    for i, s in enumerate(seeds):
        one = measure(traj, sigma_rel=1e-3, input_sigma_rel=1e-3, seed=[s], camouflage=F)
        for name in ("x", "u", "psi", "Ixx", "Ixu", "Ixpsi", "Ix", "Iu", "Ipsi"):
            assert torch.equal(getattr(both, name)[i], getattr(one, name)[0]), (name, i)


def test_measure_rejects_unknown_model(consensus_traj):
    with pytest.raises(ValueError, match="integrals"):
        measure(consensus_traj, sigma_rel=1e-3, integrals="simpson")
