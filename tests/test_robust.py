"""The cumulative-regression estimator: exact on noise-free data (python-control / a Gamma built from A, B
by hand), unbiased under measurement noise where the answer is closed-form, repeatable with a seed."""
import math

import control
import numpy as np
import pytest
import torch

from arrl_torch import LinearSystem, SumOfSines, consensus_network, interval_data, learn, paper_camouflage, simulate
from arrl_torch.noise import measure
from arrl_torch.robust import denoise, integral_regression, learn_robust, product_rule_mask

# Noise-free: RK4 with h = 1 ms gives ~1e-9 relative K error (API notes); 1e-7 leaves room.
EXACT_RTOL = 1e-7
# Noise-free Gamma vs the hand-built one: the fit inherits the RK4 integral accuracy (~1e-9 relative).
GAMMA_RTOL = 1e-6
# Mean of N draws within 5 standard errors of the closed form (false alarm ~ 6e-7).
Z_SE = 5.0


def _gamma_from_model(A, B):
    """Gamma with d/dt q(x) = Gamma' [q-products; x v] built entry by entry from the product rule."""
    n, m = B.shape
    a_idx, b_idx = np.triu_indices(n)
    pos = {(int(i), int(j)): k for k, (i, j) in enumerate(zip(a_idx, b_idx))}
    p = len(a_idx)
    G = np.zeros((p + n * m, p))
    for col, (a, b) in enumerate(zip(a_idx, b_idx)):
        for c in range(n):                       # (A x)_a x_b + x_a (A x)_b
            G[pos[tuple(sorted((c, b)))], col] += A[a, c]
            G[pos[tuple(sorted((a, c)))], col] += A[b, c]
        for e in range(m):                       # (B v)_a x_b + x_a (B v)_b
            G[p + b * m + e, col] += B[a, e]
            G[p + a * m + e, col] += B[b, e]
    return G


@pytest.fixture(scope="module")
def consensus():
    system, st = consensus_network("printed")
    probe = SumOfSines.random(6, n_sines=20, band=(1.0, 100.0), seed=0)
    traj = simulate(system, st["x0"], dt=1e-3, n_samples=3000, substeps=1, probe=probe,
                    camouflage=paper_camouflage(6))
    K_ref = control.lqr(system.A.numpy(), system.B.numpy(), st["Q"].numpy(), st["R"].numpy())[0]
    return system, st, traj, K_ref


@pytest.mark.parametrize("structure", ["product_rule", "full"])
def test_noise_free_gamma_matches_product_rule(consensus, structure):
    system, _, traj, _ = consensus
    G = integral_regression(traj, structure=structure).numpy()
    G_ref = _gamma_from_model(system.A.numpy(), system.B.numpy())
    np.testing.assert_allclose(G, G_ref, atol=GAMMA_RTOL * np.abs(G_ref).max())


@pytest.mark.parametrize("total_input", [True, False])
def test_integrals_batched_beyond_the_states_broadcast(consensus, total_input):
    # Interval integrals with a batch dimension that the state record lacks: every batch element is the
    # unbatched fit to rounding (the regression matrix is written by broadcasting; writing into its slices with
    # out= left columns unwritten: errors of order one).
    import dataclasses
    _, _, traj, _ = consensus
    short = dataclasses.replace(traj, x=traj.x[:400], t=traj.t[:400], Ixx=traj.Ixx[:399], Ixu=traj.Ixu[:399],
                                Ixpsi=traj.Ixpsi[:399])
    G0 = integral_regression(short, total_input=total_input)
    ex = lambda z: z.expand(2, *z.shape)
    batched = dataclasses.replace(short, Ixx=ex(short.Ixx), Ixu=ex(short.Ixu), Ixpsi=ex(short.Ixpsi))
    G = integral_regression(batched, total_input=total_input)
    assert G.shape == (2, *G0.shape)
    for g in G:                                   # (batched products round differently per element: ~1e-12)
        torch.testing.assert_close(g, G0, rtol=0, atol=1e-10 * float(G0.abs().max()))


def test_mask_contains_the_model_structure():
    g = np.random.default_rng(0)
    A, B = g.standard_normal((4, 4)), g.standard_normal((4, 2))
    nz = np.abs(_gamma_from_model(A, B)) > 0
    mask = product_rule_mask(4, 2).numpy()
    assert not (nz & ~mask).any()
    assert mask.sum() == nz.sum()                # generic A, B fill the allowed pattern


@pytest.mark.parametrize("algorithm", ["alg1", "reduced", "alg2"])
def test_noise_free_answer_is_exact(consensus, algorithm):
    _, st, traj, K_ref = consensus
    data_traj = traj
    if algorithm == "alg1":
        system, _ = consensus_network("printed")
        data_traj = simulate(system, st["x0"], dt=1e-3, n_samples=3000, substeps=1,
                             probe=SumOfSines.random(6, n_sines=20, band=(1.0, 100.0), seed=0))
    res = learn_robust(data_traj, st["Q"], st["R"], st["K0"], samples_per_interval=10, algorithm=algorithm)
    np.testing.assert_allclose(res.K.numpy(), K_ref, atol=EXACT_RTOL * np.abs(K_ref).max())


def test_fitted_dxx_equals_measured_when_noise_free(consensus):
    _, _, traj, _ = consensus
    plain = interval_data(traj, samples_per_interval=10)
    fitted = denoise(traj, samples_per_interval=10)
    np.testing.assert_allclose(fitted.dxx.numpy(), plain.dxx.numpy(), atol=GAMMA_RTOL * plain.dxx.abs().max().item())


def test_unbiased_scalar_closed_form():
    # x' = a x + b u: d/dt x^2 = 2a x^2 + 2b x u, so Gamma = (2a, 2b) exactly; K = (a + sqrt(a^2 + b^2 q/r)) / b.
    a, b, q, r = -1.0, 2.0, 3.0, 1.0
    draws = 400
    system = LinearSystem(torch.tensor([[a]], dtype=torch.float64), torch.tensor([[b]], dtype=torch.float64))
    probe = SumOfSines.random(1, n_sines=10, band=(0.5, 20.0), seed=3)
    traj = simulate(system, torch.tensor([1.0], dtype=torch.float64), dt=1e-3, n_samples=3000, substeps=1,
                    probe=probe)
    meas = measure(traj, sigma_rel=2e-2, draws=draws, seed=7)
    G = integral_regression(meas)[..., 0].numpy()                # (draws, 2)
    se = G.std(0) / math.sqrt(draws)
    np.testing.assert_array_less(np.abs(G.mean(0) - np.array([2 * a, 2 * b])), Z_SE * se)
    # the plain least-squares policy iteration on the same data is biased (shown, not required)
    K_cf = (a + math.sqrt(a * a + b * b * q / r)) * r / b
    Q, R = torch.tensor([[q]], dtype=torch.float64), torch.tensor([[r]], dtype=torch.float64)
    K0 = torch.ones(draws, 1, 1, dtype=torch.float64)
    K_rob = learn_robust(meas, Q, R, K0, samples_per_interval=10, algorithm="alg1",
                         check_stability=False).K.squeeze().numpy()
    K_ls = learn(interval_data(meas, samples_per_interval=10), Q, R, K0, algorithm="alg1",
                 check_stability=False).K.squeeze().numpy()
    # K is a smooth function of Gamma: its mean is within the sampling error plus a second-order term.
    assert abs(K_rob.mean() - K_cf) < Z_SE * K_rob.std() / math.sqrt(draws) + K_rob.var()
    assert abs(np.median(K_ls) - K_cf) > 10 * abs(np.median(K_rob) - K_cf)


def test_seed_repeatable(consensus):
    _, st, traj, _ = consensus
    m1 = measure(traj, sigma_rel=1e-3, draws=2, seed=4, camouflage=paper_camouflage(6))
    m2 = measure(traj, sigma_rel=1e-3, draws=2, seed=4, camouflage=paper_camouflage(6))
    assert torch.equal(m1.x, m2.x) and torch.equal(m1.Ixx, m2.Ixx)
    r1 = learn_robust(m1, st["Q"], st["R"], st["K0"], check_stability=False)
    r2 = learn_robust(m2, st["Q"], st["R"], st["K0"], check_stability=False)
    # same data, same bits: no call of a driver that is not reproducible (LAPACK gelsy differs from call to
    # call in the last bits), so a sweep's cell does not depend on what its process computed before
    assert torch.equal(integral_regression(m1), integral_regression(m1))
    assert torch.equal(r1.K, r2.K)


def test_rejects_unknown_structure(consensus):
    with pytest.raises(ValueError, match="structure"):
        integral_regression(consensus[2], structure="dense")
