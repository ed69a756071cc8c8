"""The Stackelberg game over the defender's secret and its admissible supports (docs/theory.md, section 14).

Independent references: numpy/scipy eigenvalues for the support abscissa, scipy's SLSQP for the min-norm
subgradient problem, central differences of the re-solved best response for the envelope gradient.
"""
import math

import numpy as np
import pytest
import scipy.optimize as so
import torch

from arrl_torch import LinearSystem
from arrl_torch.design import DesignProblem
from arrl_torch.design.certified import (SUPPORT_GROWTH, abscissa_cap, certified_damage, shrink_support, sign_secret,
                                         support_abscissa)
from arrl_torch.design.stackelberg import (ARMIJO_C, _bundle_direction, _min_norm_subgradient, _simplex_qp,
                                           _support_normal, play_stackelberg, secret_builder)
from arrl_torch.errors import InfeasibleDesignError, ParameterError
from arrl_torch.signals import SumOfSines
from arrl_torch.systems.random import random_stable_matrices, random_unstable_matrices

DT64 = dict(dtype=torch.float64)
STEPS = 60     # ascent steps of the best response in the envelope check (converged: the offset barely moves)


def _problem(seed: int, unstable: bool = False) -> DesignProblem:
    mk = random_unstable_matrices if unstable else random_stable_matrices
    A, B = mk(3, 2, seed, 0.1) if unstable else mk(3, 2, seed, margin=0.3)
    sys_ = LinearSystem(torch.tensor(A, **DT64), torch.tensor(B, **DT64))
    probe = SumOfSines.random(2, n_sines=6, band=(1.0, 30.0), seed=seed)
    return DesignProblem(system=sys_, x0=torch.ones(3, **DT64), probe=probe, Q=torch.eye(3, **DT64),
                         R=torch.eye(2, **DT64), K0=torch.zeros(2, 3, **DT64), dt=0.01, n_samples=150, substeps=2,
                         substeps_eval=2, gamma=0.5, eps=1e-3, T_window=3.0, n_harmonics=2, attack_dt=0.02)


def _start(P, seed, scale=1.0):
    g = torch.Generator().manual_seed(seed)
    C = scale * torch.randn(1, P.m, P.n, generator=g, **DT64)
    H = 0.1 * torch.randn(P.m, P.n, 4, generator=g, **DT64)
    return [torch.cat([C, -C]), H]


@pytest.mark.parametrize("seed", range(3))
def test_support_abscissa_against_numpy(seed):
    P = _problem(seed)
    E = torch.randn(3, 2, 3, generator=torch.Generator().manual_seed(seed), **DT64)
    A, B, En = P.A.numpy(), P.B.numpy(), E.numpy()
    ref = max(np.linalg.eigvals(A + B @ (En[i] - En[j])).real.max() for i in range(3) for j in range(3) if i != j)
    assert float(support_abscissa(P, E)) == pytest.approx(ref, rel=1e-12, abs=1e-12)
    assert float(support_abscissa(P, E[:1])) == -math.inf               # one draw: no alternative plant


def test_abscissa_cap_formula():
    P = _problem(0, unstable=True)
    a0 = np.linalg.eigvals(P.A.numpy()).real.max()
    assert a0 > 0
    assert abscissa_cap(P) == pytest.approx(a0 + math.log(SUPPORT_GROWTH) / (2 * P.T_window), rel=1e-12)
    assert abscissa_cap(_problem(0)) == pytest.approx(math.log(SUPPORT_GROWTH) / (2 * 3.0), rel=1e-12)
    with pytest.raises(ParameterError):
        abscissa_cap(P, growth=0.5)


def test_shrink_support_projects_on_the_cap():
    """An inadmissible sign secret is shrunk to the boundary of the cap; an admissible one is left alone."""
    P = _problem(1)
    cam = lambda t: torch.full((2, 3), 2.0, **DT64) + 0.2 * torch.sin(t) * torch.ones(2, 3, **DT64)
    D = torch.full((2, 3), 2.0, **DT64)
    tg = P.t_grid()
    cap = abscissa_cap(P)
    make = lambda r: sign_secret(cam, D, 20.0, tg, shrink=r)        # a large budget: A - 2 B D unstable
    assert float(support_abscissa(P, make(1.0).secrets)) > cap
    sec, rho, a = shrink_support(P, make, cap=cap)
    assert 0 < rho < 1 and a <= cap
    assert float(support_abscissa(P, sec.secrets)) == pytest.approx(a, rel=1e-12)
    assert float(support_abscissa(P, make(rho + 1e-6).secrets)) > cap - 1e-4     # at the boundary
    sec1, rho1, _ = shrink_support(P, make, cap=float(support_abscissa(P, make(1.0).secrets)) + 1e-9)
    assert rho1 == 1.0
    with pytest.raises(InfeasibleDesignError):
        shrink_support(P, make, cap=-10.0)                 # the real plant itself is above that cap


@pytest.mark.parametrize("seed", range(3))
def test_simplex_qp_against_slsqp(seed):
    g = np.random.default_rng(seed)
    A = g.standard_normal((5, 7))
    b = g.standard_normal(7)
    groups = [[0, 1, 2], [3, 4]]
    lam = _simplex_qp(torch.tensor(A @ A.T), torch.tensor(A @ b), groups, iters=5000).numpy()
    cons = [{"type": "eq", "fun": (lambda x, gi=gi: x[gi].sum() - 1)} for gi in groups]
    ref = so.minimize(lambda x: np.sum((x @ A + b) ** 2), np.full(5, 0.4), bounds=[(0, 1)] * 5, constraints=cons,
                      method="SLSQP", options=dict(ftol=1e-14, maxiter=500))
    assert np.sum((lam @ A + b) ** 2) == pytest.approx(ref.fun, rel=1e-6, abs=1e-10)
    for gi in groups:
        assert lam[gi].sum() == pytest.approx(1.0, abs=1e-12) and (lam[gi] >= 0).all()


@pytest.mark.parametrize("seed", range(3))
def test_simplex_qp_with_a_cone_against_slsqp(seed):
    """A simplex and a non-negative multiplier (the bundle with the support's outward normal)."""
    g = np.random.default_rng(seed)
    A = g.standard_normal((4, 6))
    lam = _simplex_qp(torch.tensor(A @ A.T), torch.zeros(4, **DT64), [[0, 1, 2]], iters=20000, cone=(3,)).numpy()
    cons = [{"type": "eq", "fun": lambda x: x[:3].sum() - 1}]
    ref = so.minimize(lambda x: np.sum((x @ A) ** 2), np.array([0.3, 0.3, 0.4, 0.5]), bounds=[(0, 1)] * 3 + [(0, None)],
                      constraints=cons, method="SLSQP", options=dict(ftol=1e-15, maxiter=1000))
    assert np.sum((lam @ A) ** 2) == pytest.approx(ref.fun, rel=1e-6, abs=1e-12)
    assert lam[:3].sum() == pytest.approx(1.0, abs=1e-12) and (lam >= 0).all()


def test_bundle_direction_at_a_kink_and_on_the_cap():
    """Hand-computed min-norm elements: |x_1| + 0.1 x_2 sampled on both sides of its kink gives (0, 0.1); a
    gradient (1, -1) against the outward normal (0, 1) of an active constraint gives (1, 0) (the tangent part)."""
    t = lambda *v: torch.tensor(v, **DT64)
    d = _bundle_direction([t(1.0, 0.1), t(-1.0, 0.1)], None)
    assert torch.allclose(d, t(0.0, 0.1), atol=1e-10)
    d = _bundle_direction([t(1.0, -1.0)], t(0.0, 1.0))
    assert torch.allclose(d, t(1.0, 0.0), atol=1e-10)
    d = _bundle_direction([t(1.0, 1.0)], t(0.0, 1.0))          # pointing inward already: the normal is not used
    assert torch.allclose(d, t(1.0, 1.0), atol=1e-10)


def test_support_normal_against_central_differences():
    """The gradient of the support abscissa in the designer's parameters, against central differences of numpy's
    eigenvalues of the alternative plants."""
    P = _problem(1)
    build = secret_builder(P)
    ps = _start(P, 2)
    a, g = _support_normal(P, build, ps)
    A, B = P.A.numpy(), P.B.numpy()

    def absc(q):
        E = build(q).secrets.detach().numpy()
        return max(np.linalg.eigvals(A + B @ (E[i] - E[j])).real.max() for i in range(2) for j in range(2) if i != j)
    assert a == pytest.approx(absc(ps), rel=1e-10, abs=1e-12)
    gen = torch.Generator().manual_seed(3)
    v = [torch.randn(p.shape, generator=gen, **DT64) for p in ps]
    h = 1e-6
    fd = (absc([p + h * w for p, w in zip(ps, v)]) - absc([p - h * w for p, w in zip(ps, v)])) / (2 * h)
    an = float(g @ torch.cat([w.reshape(-1) for w in v]))
    assert an == pytest.approx(fd, rel=1e-4, abs=1e-8)


def test_envelope_gradient_matches_the_best_response_derivative():
    """With one active piece per record the designer's direction is the gradient of log V* (envelope theorem):
    its derivative along a random direction matches central differences of the re-solved best response."""
    P = _problem(2)
    build = secret_builder(P)
    ps = _start(P, 5)
    br = certified_damage(P, build(ps).secrets, steps=STEPS, model_free=False)
    d, n_active = _min_norm_subgradient(P, build, ps, br, 1e-9, None)
    assert n_active == 2
    gen = torch.Generator().manual_seed(9)
    v = [torch.randn(p.shape, generator=gen, **DT64) for p in ps]
    h = 1e-4

    def logV(sign):
        q = [p + sign * h * w for p, w in zip(ps, v)]
        return math.log(certified_damage(P, build(q).secrets, steps=STEPS, init=br.guess, model_free=False).value)
    fd = (logV(1) - logV(-1)) / (2 * h)
    pen = 0.0      # the start is feasible: no constraint penalty in the derivative
    an = sum(float((a * w).sum()) for a, w in zip(d, v)) + pen
    assert an == pytest.approx(fd, rel=2e-2, abs=1e-3)


def test_stackelberg_descends_monotonically_and_respects_the_cap():
    """Armijo on the designer's true objective ``log V* + penalty``: it never rises, nor does the best-response
    damage while the penalty is zero; every iterate's support meets the cap; the stopping rule holds."""
    P = _problem(0, unstable=True)
    build = secret_builder(P)
    res = play_stackelberg(P, build, _start(P, 3, scale=3.0), rounds=4, br_steps=0, lr=0.05)
    cap = abscissa_cap(P)
    dmg = res.damage_history
    assert len(res.log) >= 3
    for a, b in zip(res.log, res.log[1:]):                # the damage falls wherever the penalty does not move
        if a["penalty"] == b["penalty"] == 0:
            assert b["damage"] <= a["damage"] * (1 + 1e-12)
    assert all(r["support_abscissa"] <= cap for r in res.log)
    assert res.log[0]["shrink"] < 1.0                       # the start was inadmissible and was projected
    for a, b in zip(res.log, res.log[1:]):                # every accepted step met the sufficient decrease
        assert b["objective"] <= a["objective"]
    assert 0 < ARMIJO_C < 1
    if res.settled:
        assert res.gap_history[-1] <= 0.01 * dmg[-1]
    for r in res.log:                                      # the bundle contains the point's own element
        if r.get("stationarity_point") is not None:
            assert r["stationarity"] <= r["stationarity_point"] * (1 + 1e-6) + 1e-12
            assert r["bundle"] >= 1


def test_policy_keeps_the_bet_and_the_offset():
    """The attacker in play is its previous best response as a policy: the same bet (a draw, 0 or the mean) with
    the same offset against the new published distribution."""
    from arrl_torch.design.stackelberg import _policy
    g = torch.Generator().manual_seed(4)
    E = torch.randn(3, 2, 3, generator=g, **DT64)
    d = 1e-3 * torch.randn(3, 2, 3, generator=g, **DT64)
    G = torch.stack([E[2] + d[0], E.mean(0) + d[1], d[2]])            # bets: draw 2, the mean, 0
    pol = _policy(G, E)
    assert torch.allclose(pol(E), G, rtol=0, atol=1e-15)
    E2 = torch.randn(3, 2, 3, generator=g, **DT64)
    ref = torch.stack([E2[2] + d[0], E2.mean(0) + d[1], d[2]])
    assert torch.allclose(pol(E2), ref, rtol=0, atol=1e-15)


def test_design_grid_values_match_the_pointwise_design():
    """The vectorised grid values of a fixed design (used by the sign secrets) equal ``F(t)`` time by time."""
    from arrl_torch import ScalarCamouflage
    from arrl_torch.design import ConstantCamouflage, FourierCamouflage
    from arrl_torch.design.certified import design_grid_values
    from arrl_torch.signals import FunctionCamouflage, paper_f
    P = _problem(0)
    tg = P.t_grid()
    g = torch.Generator().manual_seed(1)
    cams = [FourierCamouflage(torch.randn(1, 2, 3, 5, generator=g, **DT64), P.gamma, tg, t0=P.t0,
                              T_window=P.T_explore, exact=True),
            ConstantCamouflage(torch.randn(1, 2, 3, generator=g, **DT64), P.gamma, exact=True),
            ScalarCamouflage(paper_f, torch.randn(2, 3, generator=g, **DT64)),
            FunctionCamouflage(lambda t: torch.cos(3 * t) * torch.ones(2, 3, **DT64), 2, 3)]
    for cam in cams:
        ref = torch.stack([cam(t).reshape(2, 3) for t in tg])
        assert torch.allclose(design_grid_values(cam, tg, (2, 3)), ref, rtol=1e-13, atol=1e-15), type(cam).__name__
