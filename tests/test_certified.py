"""The certified worst case over the defender's secret draw (docs/theory.md, section 14).

Every learned attacker of the toolkit (least squares, camouflage-aware with sine or Legendre bases of several
sizes, subspace identification), averaged over the defender's draws, does no more covert damage than the
certified number, on random small plants and random secret designs.
"""
import numpy as np
import pytest
import scipy.linalg as sl
import torch

from arrl_torch import LinearSystem
from arrl_torch.design import DesignProblem, FourierCamouflage
from arrl_torch.attacks import attack_gramians
from arrl_torch.design.certified import (LEARNED_ATTACKERS, SecretCamouflage, certified_damage,
                                         expected_covert_damage, learned_damage, model_free_bound, sign_secret)
from arrl_torch.linalg import lqr
from arrl_torch.signals import SumOfSines
from arrl_torch.systems.random import random_stable_matrices

DT64 = dict(dtype=torch.float64)
# Relative slack of "learned <= certified": the two are computed from Gramians on the same grid; an attacker
# whose identification is exact reproduces one of the certified terms to rounding.
RTOL = 1e-6


def _problem(seed: int) -> DesignProblem:
    A, B = random_stable_matrices(3, 2, seed, margin=0.3)
    sys_ = LinearSystem(torch.tensor(A, **DT64), torch.tensor(B, **DT64))
    probe = SumOfSines.random(2, n_sines=6, band=(1.0, 30.0), seed=seed)
    return DesignProblem(system=sys_, x0=torch.ones(3, **DT64), probe=probe, Q=torch.eye(3, **DT64),
                         R=torch.eye(2, **DT64), K0=torch.zeros(2, 3, **DT64), dt=0.01, n_samples=150, substeps=2,
                         substeps_eval=2, gamma=0.5, eps=1e-3, T_window=3.0, n_harmonics=2, attack_dt=0.02)


class _TimePart:
    def __init__(self, fc):
        self.fc = fc

    def raw(self, t):
        return self.fc.raw(t)[0]

    def raw_grid(self, t_grid):
        return self.fc.raw_grid(t_grid)[0]


def _secret(P: DesignProblem, seed: int, n_draws: int, K: int = 2, time_weight: float = 0.5) -> SecretCamouflage:
    g = torch.Generator().manual_seed(100 + seed)
    coef = time_weight * torch.randn(1, P.m, P.n, 2 * K + 1, generator=g, **DT64)
    coef[..., 0] = 0
    fc = FourierCamouflage(coef, 1.0, P.t_grid(), t0=P.t0, T_window=P.T_explore)
    C = torch.randn(n_draws, P.m, P.n, generator=g, **DT64)
    return SecretCamouflage(C, _TimePart(fc), P.gamma, P.t_grid(), exact=True)


@pytest.mark.parametrize("seed", range(6))
def test_learned_attackers_below_certified(seed):
    P = _problem(seed)
    cam = _secret(P, seed, n_draws=2 + seed % 2)
    F = cam.grid_values(P.t_grid())
    assert float(torch.linalg.matrix_norm(F, ord=2).max()) <= P.gamma * (1 + 1e-9)
    cert = certified_damage(P, cam.secrets, steps=0)
    assert cert.lower <= cert.best_response * (1 + RTOL)
    assert cert.best_response <= cert.value * (1 + RTOL)        # the class is inside the model-free bound
    learned = learned_damage(P, cam)
    assert set(learned) == set(LEARNED_ATTACKERS)
    for label, r in learned.items():
        if "error" in r:
            continue
        assert r["damage"] <= cert.value * (1 + RTOL), (label, r["damage"], cert.value)


def test_no_secret_is_no_protection():
    """A published fixed design (one draw) is known to the certified attacker: its certified damage is that of
    the exact model, the largest eigenvalue of the damage Gramian (Lemma 1, no residual)."""
    P = _problem(0)
    E = 0.4 * torch.eye(2, 3, **DT64)[None]
    cert = certified_damage(P, E, steps=0)
    _, _, gr = expected_covert_damage(P, E, E[0])
    assert float(gr.H_r.abs().max()) <= 1e-12 * float(gr.H_D.abs().max())      # the exact model: no residual
    assert cert.best_response == pytest.approx(float(torch.linalg.eigvalsh(gr.H_D.reshape(-1, *gr.H_D.shape[-2:]))[0, -1]), rel=1e-9)
    none = certified_damage(P, torch.zeros(1, 2, 3, **DT64), steps=0)
    _, _, gr0 = expected_covert_damage(P, torch.zeros(1, 2, 3, **DT64), torch.zeros(2, 3, **DT64))
    assert none.best_response == pytest.approx(float(torch.linalg.eigvalsh(gr0.H_D.reshape(-1, *gr0.H_D.shape[-2:]))[0, -1]), rel=1e-9)


def test_sign_secret_within_bound_and_guess_one_draw():
    """The one-bit secret keeps both draws within gamma, and guessing one draw gives at least half the
    no-camouflage damage (the other draw may be lost): the floor ``d_none / N`` of section 14."""
    P = _problem(1)
    cam = FourierCamouflage(torch.randn(1, 2, 3, 5, generator=torch.Generator().manual_seed(3), **DT64), P.gamma,
                            P.t_grid(), t0=P.t0, T_window=P.T_explore, exact=True)
    D = cam.scale * cam.coef[0, ..., 0]
    sec = sign_secret(cam, D, P.gamma, P.t_grid())
    assert float(torch.linalg.matrix_norm(sec.grid_values(P.t_grid()), ord=2).max()) <= P.gamma * (1 + 1e-9)
    cert = certified_damage(P, sec.secrets, steps=0, model_free=False)
    d_none = certified_damage(P, torch.zeros(1, 2, 3, **DT64), steps=0, model_free=False).value
    assert cert.value >= 0.5 * d_none * (1 - RTOL)


@pytest.mark.parametrize("method", ["stackelberg", "extragradient"])
def test_game_reports_gap_against_best_response(method):
    """Each round's best-response damage is the certified number of the current secret, never below what the
    attacker in play achieves (gap >= 0); the designer's first step does not raise the certified damage much."""
    from arrl_torch.design.stackelberg import play_stackelberg, secret_builder
    P = _problem(2)
    g = torch.Generator().manual_seed(5)
    C = torch.randn(1, 2, 3, generator=g, **DT64)
    H = 0.1 * torch.randn(2, 3, 4, generator=g, **DT64)
    build = secret_builder(P)
    res = play_stackelberg(P, build, [torch.cat([C, -C]), H], method=method, rounds=2, br_steps=0, lr=0.02)
    assert len(res.gap_history) == len(res.damage_history) >= 2
    assert all(gp >= 0 for gp in res.gap_history)
    start = certified_damage(P, build([torch.cat([C, -C]), H]).secrets, steps=0, model_free=False)
    assert res.damage_history[0] == pytest.approx(start.value, rel=1e-9)


def test_no_camouflage_consensus_every_learned_attacker_below_certified():
    """Without camouflage on the consensus network subspace identification (error about 1e-3) beats the
    exact-model damage 98.42: its wrong model spends the residual budget on damage. The certified number (the
    model-free bound, docs/theory.md, (14.3)) holds for it and for every other learned attacker."""
    from arrl_torch.systems import consensus_design_problem
    P = consensus_design_problem("printed")
    sec = sign_secret(None, torch.zeros(P.m, P.n, **DT64), P.gamma, P.t_grid())
    cert = certified_damage(P, sec.secrets, steps=0)
    assert cert.best_response == pytest.approx(98.4189, rel=1e-4)
    learned = learned_damage(P, sec)
    assert set(learned) == set(LEARNED_ATTACKERS)
    for label, r in learned.items():
        assert "error" not in r, (label, r)
        assert r["damage"] <= cert.value * (1 + RTOL), (label, r["damage"], cert.value)
    assert cert.value >= cert.best_response


def _oscillator_np(m, T, K):
    q = 2 * K + 1
    S1, L1 = np.zeros((q, q)), np.zeros((1, q))
    L1[0, 0] = 1 / np.sqrt(T)
    for k in range(1, K + 1):
        w = 2 * np.pi * k / T
        S1[2 * k - 1, 2 * k], S1[2 * k, 2 * k - 1] = w, -w
        L1[0, 2 * k - 1] = np.sqrt(2 / T)
    return np.kron(np.eye(m), S1), np.kron(np.eye(m), L1)


def _primal_attack(A, B, K, Q, eps, T, n_harm, N=60, iters=400):
    """An independent feasible attack: coefficients ``c`` (unit) and a piecewise-constant residual ``r``
    (energy ``eps``) by alternating maximisation of the exact (Van Loan) damage. Returns its damage."""
    n, m = B.shape
    S, L = _oscillator_np(m, T, n_harm)
    nw = S.shape[0]
    d = n + nw
    M = np.zeros((d + n, d + n))
    M[:n, :n], M[:n, n:d], M[n:d, n:d], M[:n, d:] = A, B @ L, S, -B @ K
    h = T / N
    Qb = np.zeros((d + n, d + n))
    Qb[:n, :n] = Q
    V = sl.expm(np.block([[-M.T, Qb], [np.zeros_like(M), M]]) * h)      # Van Loan: int_0^h e^{M't} Qb e^{Mt}
    Eh = V[d + n:, d + n:]
    W = Eh.T @ V[:d + n, d + n:]
    W = 0.5 * (W + W.T)
    # damage = sum_k z_k' W z_k, z_k = [xi_k; r_k], xi_{k+1} = Eh[:d] z_k: linear in (c, r) -> one Gram matrix
    nz = nw + N * n
    Z = np.zeros((d, nz))
    Z[n:, :nw] = np.eye(nw)
    G = np.zeros((nz, nz))
    for k in range(N):
        zk = np.vstack([Z, np.zeros((n, nz))])
        zk[d:, nw + k * n: nw + (k + 1) * n] = np.eye(n)
        G += zk.T @ W @ zk
        Z = Eh[:d] @ zk
    G = 0.5 * (G + G.T)
    c = np.linalg.eigh(G[:nw, :nw])[1][:, -1]
    s = np.ones(N * n)
    s *= np.sqrt(eps / h) / np.linalg.norm(s)                      # int ||r||^2 = h sum ||r_k||^2 = eps
    for _ in range(iters):
        z = np.concatenate([c, s])
        g = G @ z
        c = g[:nw] / np.linalg.norm(g[:nw])
        z = np.concatenate([c, s])
        g = G @ z
        s = g[nw:] * np.sqrt(eps / h) / np.linalg.norm(g[nw:])
    z = np.concatenate([c, s])
    return float(z @ G @ z)


@pytest.mark.parametrize("seed", range(3))
def test_model_free_bound_against_an_independent_attack(seed):
    """The bound (14.3) is at least the damage of an explicit covert attack with an arbitrary residual of energy
    eps (exact integrals, scipy), and within 0.1 % of it (the dual is tight here: measured 1e-6); its mu -> infinity limit is the
    exact-model damage lambda_max(H_D) of attack_gramians."""
    P = _problem(seed)
    A, B, Q = P.A, P.B, P.Q
    K = lqr(A, B, Q, P.R).K
    mf = model_free_bound(A, B, K, Q, P.eps, T_window=P.T_window, n_harmonics=P.n_harmonics)
    primal = _primal_attack(A.numpy(), B.numpy(), K.numpy(), Q.numpy(), P.eps, P.T_window, P.n_harmonics)
    print(f"primal {primal:.6g}  bound {float(mf.value):.6g}  exact model {float(mf.exact):.6g}")
    assert primal <= float(mf.value) * (1 + 1e-6)
    assert primal >= 0.999 * float(mf.value)
    gr = attack_gramians(A, B, K, A, B, Q, T_window=P.T_window, n_harmonics=P.n_harmonics, dt=0.005)
    assert float(mf.exact) == pytest.approx(float(torch.linalg.eigvalsh(gr.H_D)[-1]), rel=1e-6)
    assert float(mf.value) > float(mf.exact)                    # the budget buys damage


def test_model_free_bound_with_fewer_search_steps_is_a_looser_bound():
    """Fewer golden-section steps (certified_damage's model_free_options, the studies' --quick) stop on a larger
    value of the dual (14.3), still above an explicit covert attack (scipy); the default is within 1 % of it."""
    P = _problem(1)
    A, B, Q = P.A, P.B, P.Q
    K = lqr(A, B, Q, P.R).K
    kw = dict(T_window=P.T_window, n_harmonics=P.n_harmonics)
    full = float(model_free_bound(A, B, K, Q, P.eps, **kw).value)
    coarse = float(model_free_bound(A, B, K, Q, P.eps, iters=8, **kw).value)
    primal = _primal_attack(A.numpy(), B.numpy(), K.numpy(), Q.numpy(), P.eps, P.T_window, P.n_harmonics)
    assert primal <= full * (1 + 1e-6) and full <= coarse * (1 + 1e-12)
    assert coarse <= 1.01 * full


def test_unstable_alternative_plant_is_unresolved_with_a_reason():
    """A sign secret whose alternative plant A + 2 B D is violently unstable makes the residual budget fall below
    the rounding of the residual form: the certificate says so instead of returning a number to trust."""
    P = _problem(0)
    D = 15.0 * torch.linalg.pinv(P.B)                      # B D = 15 I on the range of B: A + 2 B D grows ~ e^{30 t}
    cert = certified_damage(P, torch.stack([D, -D]), steps=0)
    assert not cert.resolved
    assert cert.unresolved_reason is not None and "eps" in cert.unresolved_reason
    assert "unresolved_reason" in cert.as_dict()


def test_grid_draw_values_and_exploration_match_the_draw():
    """A draw evaluated on whole grids (``draw(i, on_grid=True)``) is ``s (C_i + H(t))`` by hand (the Fourier time
    part written out with cos/sin), per time exactly as :class:`SecretDraw`, and explores like it up to rounding."""
    from arrl_torch.design.certified import SecretGridDraw
    from arrl_torch.signals import on_grid
    P = _problem(3)
    sec = _secret(P, 3, n_draws=2)
    tg = P.t_grid(P.substeps_eval)
    coef = sec.time_part.fc.coef[0].numpy()                                 # (m, n, 2K+1), a0 = 0
    K = (coef.shape[-1] - 1) // 2
    tau = tg.numpy() - P.t0
    H = np.zeros((tau.shape[0],) + coef.shape[:2])
    for k in range(1, K + 1):
        w = np.pi * k / P.T_explore
        H += np.cos(w * tau)[:, None, None] * coef[..., 2 * k - 1] + np.sin(w * tau)[:, None, None] * coef[..., 2 * k]
    for i in range(sec.N):
        grid_draw, draw = sec.draw(i, on_grid=True), sec.draw(i)
        assert isinstance(grid_draw, SecretGridDraw)
        by_hand = float(sec.scale) * (sec.C[i].numpy() + H)
        np.testing.assert_allclose(on_grid(grid_draw, tg, 2).numpy(), by_hand, rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(grid_draw.grid_values(tg).numpy(), by_hand, rtol=1e-13, atol=1e-15)
        for t in tg[::97]:
            assert torch.equal(grid_draw(t), draw(t))
        with torch.no_grad():
            tr_g, _, d_g = P.explore(grid_draw, P.substeps_eval)
            tr, _, d = P.explore(draw, P.substeps_eval)
        np.testing.assert_allclose(tr_g.x.numpy(), tr.x.numpy(), rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(d_g.Ixx.numpy(), d.Ixx.numpy(), rtol=1e-12, atol=1e-16)
    with pytest.raises(Exception, match="draw index"):
        sec.draw(sec.N, on_grid=True)
