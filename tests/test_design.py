"""Camouflage families, the ISS bound by construction, the adversaries, the gradients of the objectives, and
the design problem (constraints, the case-study builders, argument checks).

References are independent: numpy's SVD for spectral norms, scipy's solve_ivp for integrals and attack
responses, scipy's SLSQP for the constrained covert-damage problem, finite differences for gradients.
"""
import math

import numpy as np
import pytest
import scipy.integrate as si
import scipy.optimize as so
import torch

from arrl_torch import (FunctionCamouflage, LinearSystem, ParameterError, SumOfSines, camouflage_sup_norm,
                        interval_data, paper_camouflage, paper_gamma, simulate)
from arrl_torch.attacks import attack_gramians, covert_damage, train_stealthy_attack
from arrl_torch.detect import ResidualEnergyDetector
from arrl_torch.identify import AwareIdentifier, identify_ls
from arrl_torch.metrics import detection_time, relative_error
from arrl_torch.design import (ConstantCamouflage, DesignProblem, FourierCamouflage, MLPCamouflage,
                               PiecewiseLinearCamouflage, exploration_grid, mlp_init, optimize, schatten_norm)
from arrl_torch.design.assess import _sup_norm
from arrl_torch.systems import KundurGrid, consensus_design_problem, kundur_design_problem

DT = dict(dtype=torch.float64)
# The exact normalisation reaches gamma up to rounding of the SVD.
EXACT_RTOL = 1e-12
# The smooth normaliser is conservative by at most rank^(1/128) * (near-max grid points)^(1/512); a random
# smooth design keeps at least this fraction of gamma (measured 0.98-0.995).
SMOOTH_MIN_FRACTION = 0.95
# RK4 (h = 1e-3) and solve_ivp (rtol 1e-11) agree on the integrals to about this relative error.
INTEGRAL_RTOL = 1e-7
# Central differences with step 1e-5 on smooth float64 objectives: truncation ~1e-10, rounding ~1e-11.
FD_RTOL = 1e-5
# The covert damage carries ~1e-8 relative noise (least squares with ~84 regressors, attack-window RK4,
# dual bisection), so its difference step is 3e-4; the truncation error is then ~1e-4 (measured 8e-5).
FD_STEP_DAMAGE, FD_RTOL_DAMAGE = 3e-4, 5e-4
# SLSQP's constrained optimum from many starts matches the dual solution to its own tolerance.
QCQP_RTOL = 1e-6


def _families(batch=(), seed=0, m=2, n=3):
    g = torch.Generator().manual_seed(seed)
    t_grid = exploration_grid(0.0, 0.01, 50, 2)
    gamma = 0.7
    kw = dict(t0=0.0, T_window=0.5)
    return t_grid, gamma, {
        "constant": lambda exact=False: ConstantCamouflage(torch.randn(*batch, m, n, generator=g, **DT), gamma,
                                                           exact=exact),
        "fourier": lambda exact=False: FourierCamouflage(torch.randn(*batch, m, n, 7, generator=g, **DT), gamma,
                                                         t_grid, exact=exact, **kw),
        "piecewise": lambda exact=False: PiecewiseLinearCamouflage(torch.randn(*batch, 5, m, n, generator=g, **DT),
                                                                   gamma, t_grid, exact=exact, **kw),
        "mlp": lambda exact=False: MLPCamouflage(mlp_init(m, n, seed=seed, batch_shape=batch), m, n, gamma, t_grid,
                                                 exact=exact, **kw),
    }


def _spectral_sup(cam, t_grid):
    vals = [np.linalg.norm(np.atleast_3d(cam(t).detach().numpy()).reshape(-1, cam.m, cam.n), ord=2, axis=(1, 2))
            for t in t_grid]
    return np.max(np.stack(vals), 0)


@pytest.mark.parametrize("family", ["constant", "fourier", "piecewise", "mlp"])
@pytest.mark.parametrize("batch", [(), (3,)])
def test_family_shapes(family, batch):
    t_grid, _, fams = _families(batch)
    cam = fams[family]()
    assert cam(torch.tensor(0.1, **DT)).shape == (*batch, 2, 3)
    G = cam.grid_values(t_grid)
    assert G.shape[-2:] == (2, 3) and G.shape[:len(batch)] == batch


@pytest.mark.parametrize("family", ["constant", "fourier", "piecewise", "mlp"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_iss_bound_by_construction(family, seed):
    t_grid, gamma, fams = _families((2,), seed)
    sup = _spectral_sup(fams[family](), t_grid)
    assert np.all(sup <= gamma * (1 + 1e-12))
    assert np.all(sup >= SMOOTH_MIN_FRACTION * gamma)
    t_grid, gamma, fams = _families((2,), seed)
    np.testing.assert_allclose(_spectral_sup(fams[family](exact=True), t_grid), gamma, rtol=EXACT_RTOL)


def test_iss_bound_holds_inside_simulate():
    """simulate's own ISS check (every RK4 stage time) passes for a design normalised on the exploration grid."""
    g = torch.Generator().manual_seed(0)
    A = torch.tensor([[0.0, 1.0], [-2.0, -1.0]], **DT)
    system = LinearSystem(A, torch.tensor([[0.0], [1.0]], **DT))
    grid = exploration_grid(0.0, 0.01, 40, 3)
    cam = FourierCamouflage(10 * torch.randn(1, 2, 9, generator=g, **DT), 0.5, grid, t0=0.0, T_window=0.4)
    simulate(system, torch.ones(2, **DT), n_samples=40, substeps=3, camouflage=cam, gamma=0.5)


def test_schatten_bounds_spectral_norm():
    g = torch.Generator().manual_seed(3)
    G = torch.randn(50, 4, 6, generator=g, **DT)
    s = schatten_norm(G).numpy()
    ref = np.linalg.norm(G.numpy(), ord=2, axis=(1, 2))
    assert np.all(s >= ref * (1 - 1e-14)) and np.all(s <= ref * 4 ** (1 / 128) * (1 + 1e-14))


def _small_problem(n_samples=30, substeps=2):
    A = torch.tensor([[-1.0, 2.0], [-2.0, -0.5]], **DT)
    B = torch.tensor([[0.0], [1.0]], **DT)
    probe = SumOfSines.random(1, n_sines=5, band=(1.0, 30.0), seed=1)
    return LinearSystem(A, B), probe


def test_gradcheck_pipeline_small_case():
    """simulate -> interval_data -> LS eavesdropper -> id error, differentiated w.r.t. Fourier coefficients."""
    system, probe = _small_problem()
    grid = exploration_grid(0.0, 0.01, 30, 2)
    x0 = torch.tensor([1.0, -0.5], **DT)

    def f(coef):
        cam = FourierCamouflage(coef, 0.8, grid, t0=0.0, T_window=0.3)
        traj = simulate(system, x0, n_samples=30, substeps=2, probe=probe, camouflage=cam)
        mod = identify_ls(interval_data(traj).without_camouflage_record())
        return relative_error(mod.A, system.A)
    coef = torch.randn(1, 2, 3, generator=torch.Generator().manual_seed(0), **DT).requires_grad_(True)
    assert torch.autograd.gradcheck(f, (coef,), eps=1e-6, atol=1e-7, rtol=1e-4)


def test_gradcheck_covert_damage():
    g = torch.Generator().manual_seed(0)
    X = torch.randn(7, 7, generator=g, **DT)
    Y = torch.randn(7, 7, generator=g, **DT)
    Hd = (X @ X.T).requires_grad_(True)
    Hr = (0.1 * Y @ Y.T + 1e-3 * torch.eye(7, **DT)).requires_grad_(True)
    cd = covert_damage(Hd.detach(), Hr.detach(), 0.05)
    assert float(cd.mu) > 0                                     # the constraint is active in this case
    sym = lambda H: 0.5 * (H + H.T)                              # noqa: E731
    assert torch.autograd.gradcheck(lambda a, b: covert_damage(sym(a), sym(b), 0.05).value, (Hd, Hr),
                                    eps=1e-6, atol=1e-6, rtol=1e-4)


def test_covert_damage_matches_slsqp_and_lemma1():
    rng = np.random.default_rng(0)
    X, Y = rng.standard_normal((6, 6)), rng.standard_normal((6, 6))
    Hd, Hr, eps = X @ X.T, 0.2 * Y @ Y.T + 1e-3 * np.eye(6), 0.1
    best = -np.inf
    for _ in range(40):
        r = so.minimize(lambda c: -c @ Hd @ c, rng.standard_normal(6), method="SLSQP", options=dict(ftol=1e-14),
                        constraints=[dict(type="eq", fun=lambda c: c @ c - 1),
                                     dict(type="ineq", fun=lambda c: eps - c @ Hr @ c)])
        if r.success and r.x @ Hr @ r.x <= eps * (1 + 1e-8):
            best = max(best, -r.fun)
    cd = covert_damage(torch.tensor(Hd), torch.tensor(Hr), eps)
    np.testing.assert_allclose(float(cd.value), best, rtol=QCQP_RTOL)
    lemma1 = covert_damage(torch.tensor(Hd), torch.zeros(6, 6, **DT), eps)
    np.testing.assert_allclose(float(lemma1.value), np.linalg.eigvalsh(Hd)[-1], rtol=1e-12)


def test_attack_gramians_match_solve_ivp():
    """c'H_D c and c'H_r c against an independent integration of the attack-window ODE with quadratures."""
    A = np.array([[-1.0, 2.0], [-2.0, -0.5]])
    B = np.array([[0.0], [1.0]])
    K = np.array([[0.3, 0.8]])
    Ah, Bh = A - 0.3 * np.eye(2), 1.1 * B
    Q = np.diag([2.0, 1.0])
    T, Kh = 2.0, 2
    G = attack_gramians(*[torch.tensor(z) for z in (A, B, K, Ah, Bh)], torch.tensor(Q), T_window=T,
                        n_harmonics=Kh, dt=0.002)
    c = np.random.default_rng(1).standard_normal(2 * Kh + 1)

    def zeta(t):
        ks = np.arange(1, Kh + 1)
        w = 2 * np.pi * ks / T
        basis = np.concatenate([[1 / np.sqrt(T)], np.stack([np.sqrt(2 / T) * np.cos(w * t),
                                                            np.sqrt(2 / T) * np.sin(w * t)], -1).ravel()])
        return np.array([c @ basis])

    def rhs(t, y):
        x, xt = y[:2], y[2:4]
        z = zeta(t)
        r = x - xt
        return np.concatenate([A @ x + B @ (-K @ r + z), Ah @ xt + Bh @ z, [x @ Q @ x, r @ r]])
    sol = si.solve_ivp(rhs, (0, T), np.zeros(6), rtol=1e-11, atol=1e-13)
    ct = torch.tensor(c)
    np.testing.assert_allclose(float(ct @ G.H_D @ ct), sol.y[4, -1], rtol=INTEGRAL_RTOL)
    np.testing.assert_allclose(float(ct @ G.H_r @ ct), sol.y[5, -1], rtol=INTEGRAL_RTOL)


def test_stage_record_integrals_match_solve_ivp():
    """int t x(t) over each sample from the stage record vs an augmented solve_ivp; g = 1 reproduces Ix."""
    system, probe = _small_problem()
    x0 = torch.tensor([1.0, -0.5], **DT)
    traj = simulate(system, x0, n_samples=20, substeps=10, probe=probe, record_stages=True)
    rec = traj.stages
    Ig = rec.integrate(torch.stack([torch.ones_like(rec.t), rec.t]))          # (S, 2, n)
    np.testing.assert_allclose(Ig[:, 0].numpy(), traj.Ix.numpy(), rtol=1e-13, atol=1e-16)
    A, B = system.A.numpy(), system.B.numpy()
    amp, fr, ph = (z.numpy() for z in (probe.amplitude, probe.freq, probe.phase))

    def rhs(t, y):
        u = (amp * np.sin(fr * t + ph)).sum(-1)
        return np.concatenate([A @ y[:2] + B @ u, t * y[:2]])
    sol = si.solve_ivp(rhs, (0, 0.2), np.concatenate([x0.numpy(), [0, 0]]), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(Ig[:, 1].sum(0).numpy(), sol.y[2:, -1], rtol=INTEGRAL_RTOL)


def test_ls_eavesdropper_sees_a_plus_bf_for_constant_camouflage():
    P = consensus_design_problem(substeps=5)
    F = ConstantCamouflage(-torch.eye(6, **DT), P.gamma, exact=True)
    out = P.metrics(F)
    np.testing.assert_allclose(out["model_ls"].A.numpy(), (P.A - P.gamma * torch.eye(6, **DT)).numpy(), atol=1e-9)


def test_aware_identifier_undoes_camouflage_in_its_span():
    """F(t) = Fbar + sin(w tau) G1 + cos(w tau) G2 with w in the identifier's basis: A~ = A + B Fbar."""
    P = consensus_design_problem(substeps=5)
    g = torch.Generator().manual_seed(0)
    Fbar, G1, G2 = (0.1 * torch.randn(6, 6, generator=g, **DT) for _ in range(3))
    w = math.pi / P.T_explore
    cam = lambda t: Fbar + torch.sin(w * t) * G1 + torch.cos(w * t) * G2  # noqa: E731
    ident = AwareIdentifier(P.t0, P.T_explore, n_legendre=0, n_sines=2)     # sin(w tau), cos(w tau)
    with torch.no_grad():
        out = P.metrics(cam, identifier=ident)
    assert float(out["model_aware"].residual) < 1e-8
    np.testing.assert_allclose(out["model_aware"].A.numpy(), (P.A + P.B @ Fbar).numpy(), atol=1e-7)
    assert float(out["id_ls"]) > float(relative_error(P.A + P.B @ Fbar, P.A)) * 1.01


def _directional_fd(f, x, d, h=1e-5):
    with torch.no_grad():
        return (f(x + h * d) - f(x - h * d)) / (2 * h)


@pytest.mark.parametrize("objective", ["id_ls", "damage_ls", "damage_aware", "energy_ratio", "cond_ratio"])
def test_objective_gradients_match_finite_differences(objective):
    """Each objective's gradient on the consensus case (Fourier family, K = 2) along a random direction."""
    P = consensus_design_problem(substeps=2)
    grid = P.t_grid()
    # The exact span of the K = 2 family (sine/cosine pairs at pi k / T, k = 1, 2): condition ~1e5, so the
    # value is smooth to ~1e-11 (the default 12-sine basis, condition 1e10, leaves ~1e-6 noise in it).
    ident = AwareIdentifier(P.t0, P.T_explore, n_legendre=0, n_sines=4)
    g = torch.Generator().manual_seed(5)
    coef = torch.randn(1, 6, 6, 5, generator=g, **DT)
    coef[..., 0] -= torch.eye(6, **DT)
    d = torch.randn(coef.shape, generator=g, **DT)

    def f(c):
        cam = FourierCamouflage(c, P.gamma, grid, t0=P.t0, T_window=P.T_explore)
        if objective == "id_ls":
            return P.metrics(cam)["id_ls"].sum()
        if objective.startswith("damage"):
            return P.metrics(cam, attacker=objective.split("_")[1], identifier=ident)["damage"].value.sum()
        return P.metrics(cam)[objective].sum()
    c = coef.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(f(c), c)
    h, rtol = (FD_STEP_DAMAGE, FD_RTOL_DAMAGE) if objective.startswith("damage") else (1e-5, FD_RTOL)
    np.testing.assert_allclose(float((grad * d).sum()), float(_directional_fd(f, coef, d, h)), rtol=rtol)


def test_trained_attack_approaches_exact_optimum():
    g = torch.Generator().manual_seed(2)
    X, Y = torch.randn(9, 9, generator=g, **DT), torch.randn(9, 9, generator=g, **DT)
    Hd, Hr, eps = X @ X.T, 0.05 * Y @ Y.T + 1e-4 * torch.eye(9, **DT), 0.02
    exact = covert_damage(Hd, Hr, eps)
    atk = train_stealthy_attack(Hd, Hr, eps, steps=3000)
    assert float(atk.residual_energy) <= eps
    assert float(atk.damage) >= 0.95 * float(exact.value)
    assert float(atk.damage) <= float(exact.value) * (1 + 1e-9)


def test_detection_time_of_residual_energy():
    tau = torch.linspace(0, 1, 101, **DT)
    r = torch.ones(101, 2, **DT)                                  # ||r||^2 = 2: energy 2 tau
    detector = ResidualEnergyDetector(0.5)
    assert float(detection_time(tau, detector.alarm(tau, r), 0.0)) == pytest.approx(0.26)  # first 2 tau > 0.5
    assert math.isnan(float(detection_time(tau, detector.alarm(tau, r * 0), 0.0)))


# ----------------------------------------------------------------------------------------------
# The design problem: constraints, builders, argument checks
# ----------------------------------------------------------------------------------------------
def _small_design_problem(**kw):
    system, probe = _small_problem()
    kw.setdefault("substeps", 10)
    return DesignProblem(system=system, x0=torch.tensor([1.0, -0.5], **DT), probe=probe, Q=torch.eye(2, **DT),
                         R=torch.eye(1, **DT), K0=torch.zeros(1, 2, **DT), dt=0.01, n_samples=30, gamma=0.5, **kw)


def _energy_solve_ivp(system, probe, x0, F, T):
    """``int_0^T ||x||^2`` of ``x' = A x + B (u0(t) + F x)`` by solve_ivp with a quadrature state."""
    A, B = system.A.numpy(), system.B.numpy()
    amp, fr, ph = (z.numpy() for z in (probe.amplitude, probe.freq, probe.phase))

    def rhs(t, y):
        x = y[:2]
        u = (amp * np.sin(fr * t + ph)).sum(-1) + F @ x
        return np.concatenate([A @ x + B @ u, [x @ x]])
    sol = si.solve_ivp(rhs, (0, T), np.concatenate([x0, [0.0]]), rtol=1e-12, atol=1e-14)
    return sol.y[2, -1]


def test_constraints_energy_and_penalty_match_solve_ivp():
    """Exploration energy (with and without F) against solve_ivp; the energy penalty and feasibility follow
    the documented formula rho relu(E / E_none - energy_factor)^2 (the condition constraint inactive)."""
    P0 = _small_design_problem()
    F = np.array([[0.3, -0.4]])                                  # ||F||_2 = 0.5 = gamma
    cam = ConstantCamouflage(torch.tensor(F, **DT), P0.gamma, exact=True)
    x0 = P0.x0.numpy()
    E_none = _energy_solve_ivp(P0.system, P0.probe, x0, np.zeros((1, 2)), P0.T_explore)
    E = _energy_solve_ivp(P0.system, P0.probe, x0, F, P0.T_explore)
    np.testing.assert_allclose(P0.energy_none, E_none, rtol=INTEGRAL_RTOL)
    factor = 0.5 * E / E_none                                    # below the ratio: the constraint is violated
    P = _small_design_problem(energy_factor=factor, cond_factor=1e12, rho=3.0)
    _, _, data = P.explore(cam)
    c = P.constraints(data)
    np.testing.assert_allclose(float(c.energy), E, rtol=INTEGRAL_RTOL)
    np.testing.assert_allclose(float(c.energy_ratio), E / E_none, rtol=INTEGRAL_RTOL)
    np.testing.assert_allclose(float(c.penalty), 3.0 * (E / E_none - factor) ** 2, rtol=INTEGRAL_RTOL)
    assert not bool(c.feasible)
    relaxed = _small_design_problem(energy_factor=2 * E / E_none, cond_factor=1e12).constraints(data)
    assert bool(relaxed.feasible) and float(relaxed.penalty) == 0.0
    out = P.metrics(cam)
    assert out["constraints"].energy is not None and float(out["penalty"]) == float(c.penalty)


def test_design_problem_argument_errors():
    P = _small_design_problem(substeps=1)
    cam = ConstantCamouflage(torch.tensor([[0.3, -0.4]], **DT), P.gamma)
    with pytest.raises(ParameterError, match="attacker"):
        P.metrics(cam, attacker="lsq")
    with pytest.raises(ParameterError, match="identifier"):
        P.metrics(cam, attacker="aware")
    with pytest.raises(ParameterError, match="objective"):
        optimize(P, lambda ps: cam, [torch.zeros(1, 1, 2, **DT)], "damage")
    with pytest.raises(ParameterError, match="identifier"):
        optimize(P, lambda ps: cam, [torch.zeros(1, 1, 2, **DT)], "damage_aware")


def test_optimize_returns_best_feasible_iterate():
    """Two starts, objective (a): the result is the best feasible LS identification error of the history."""
    P = _small_design_problem(energy_factor=10.0, cond_factor=1e6, substeps=2)
    g = torch.Generator().manual_seed(4)
    G0 = torch.randn(2, 1, 2, generator=g, **DT)
    res = optimize(P, lambda ps: ConstantCamouflage(ps[0], P.gamma), [G0], "id_ls", steps=3, lr=0.1)
    assert len(res.history) == 4
    best = max(v for h in res.history for v, f in zip(h["objective"], h["feasible"]) if f)
    assert res.best_value == pytest.approx(best, rel=1e-12)
    assert res.best_params[0].shape == (1, 1, 2)


def test_sup_norm_of_a_camouflage_not_vectorised_in_t():
    """A camouflage that only takes a 0-dim t is evaluated time by time; reference: numpy's SVD on the grid."""
    g = torch.Generator().manual_seed(6)
    M0, M1 = torch.randn(2, 3, generator=g, **DT), torch.randn(2, 3, generator=g, **DT)
    cam = FunctionCamouflage(lambda t: M0 + math.sin(float(t)) * M1, 2, 3)
    grid = exploration_grid(0.0, 0.05, 20, 2)
    ref = max(np.linalg.norm(M0.numpy() + math.sin(float(t)) * M1.numpy(), ord=2) for t in grid)
    np.testing.assert_allclose(_sup_norm(cam, grid), ref, rtol=1e-13)
    assert _sup_norm(None, grid) == 0.0


def test_consensus_design_problem_and_deprecated_alias():
    P = consensus_design_problem(substeps=2, eps=0.01)
    assert (P.n, P.m, P.name, P.eps) == (6, 6, "consensus-printed", 0.01)
    assert (P.T_attack, P.T_window, P.n_samples, P.dt) == (5.0, 5.0, 200, 0.01)
    with pytest.warns(DeprecationWarning, match="consensus_design_problem"):
        old = DesignProblem.consensus(substeps=2, eps=0.01)
    assert isinstance(old, DesignProblem)
    assert (old.energy_none, old.cond_none, old.name) == (P.energy_none, P.cond_none, P.name)


def test_kundur_design_problem_setup():
    grid = KundurGrid()
    P = kundur_design_problem(grid, n_samples=100, substeps=1)
    K0 = grid.stabilizing_gain().numpy()
    assert (P.n, P.m, P.n_samples, P.name) == (15, 4, 100, "kundur-linearised")
    np.testing.assert_array_equal(P.K_explore.numpy(), K0)
    np.testing.assert_array_equal(P.K0.numpy(), K0)
    np.testing.assert_allclose(P.gamma, paper_gamma() * np.linalg.norm(K0, ord=2), rtol=1e-14)
    np.testing.assert_array_equal(P.R.numpy(), 1e4 * np.eye(4))
    assert (P.T_window, P.T_attack) == (10.0, 15.0)
    assert P.probe.amplitude.shape == (4, 20)
    np.testing.assert_allclose(P.probe.amplitude.numpy(), 1e-3 / math.sqrt(20), rtol=1e-15)
    assert float(P.probe.freq.min()) >= 2.0 and float(P.probe.freq.max()) <= 200.0
    assert kundur_design_problem(grid, n_samples=100, substeps=1, gamma=0.1, T_window=4.0).gamma == 0.1


@pytest.mark.parametrize("family", ["constant", "fourier", "piecewise", "mlp"])
def test_sup_norm_on_chunks_equals_per_time_svd(family, monkeypatch):
    """camouflage_sup_norm evaluates a family on chunks of the grid in one call each; with chunks smaller
    than the grid (so the running maximum crosses chunk boundaries) it equals numpy's SVD time by time."""
    import arrl_torch.signals.grid as grid_mod
    monkeypatch.setattr(grid_mod, "SUP_NORM_CHUNK", 7)
    t_grid, _, fams = _families((3,), 1)
    cam = fams[family]()
    sup, t_at = camouflage_sup_norm(cam, t_grid)
    np.testing.assert_allclose(sup.detach().numpy(), _spectral_sup(cam, t_grid), rtol=1e-13)
    at = [np.linalg.norm(cam(t).detach().numpy()[b], ord=2) for b, t in enumerate(t_at)]
    np.testing.assert_allclose(at, sup.detach().numpy(), rtol=1e-13)


def test_sup_norm_of_the_paper_camouflage_on_a_long_grid():
    """The paper's scalar camouflage on a 16 001-point grid: vectorised sup equals the per-time maximum."""
    cam = paper_camouflage(6)
    t = torch.linspace(0.0, 10.0, 16001, **DT)
    ref = max(np.linalg.norm(cam(ti).numpy(), ord=2) for ti in t[::1])
    np.testing.assert_allclose(float(camouflage_sup_norm(cam, t)[0]), ref, rtol=1e-13)
