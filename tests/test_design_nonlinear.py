"""The designs on a nonlinear plant (arrl_torch.design.nonlinear) against independent references: control.lqr for
the learned gain, scipy's solve_ivp for a piece of the nonlinear Kundur grid's trajectory, hand-built ISS cases."""
import math

import control
import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from arrl_torch import ISSBoundError, LinearSystem, ParameterError, ShapeError, StabilityError
from arrl_torch.design import ConstantCamouflage, DesignProblem
from arrl_torch.design.nonlinear import ScaledPlant, antithetic_data, assess_nonlinear, iss_ratio, iss_state_bound
from arrl_torch.signals import FunctionCamouflage, ScalarCamouflage, SumOfSines, paper_f, paper_gamma

pytestmark = pytest.mark.filterwarnings("ignore::arrl_torch.errors.AccuracyWarning")
DT = dict(dtype=torch.float64)
A = torch.tensor([[0.0, 1.0], [-2.0, -0.5]], **DT)
B = torch.tensor([[0.0, 0.3], [1.0, 0.0]], **DT)
C2 = 0.5                                                 # strength of the quadratic terms


class QuadraticPlant:
    """``z' = A z + B v + C2 [z1 z2, z1^2]``: a nonlinear plant whose linearisation at 0 is ``(A, B)``."""

    n, m, dtype, device = 2, 2, torch.float64, None

    def f(self, t, z, v=None):
        q = torch.stack([z[..., 0] * z[..., 1], z[..., 0] ** 2], -1)
        dz = z @ A.T + C2 * q
        return dz if v is None else dz + v @ B.T

    def linearize(self):
        return A.clone(), B.clone()


def toy_problem(amplitude=1e-2, n_samples=150, x0=None):
    K0 = torch.tensor([[0.5, 0.5], [0.2, 0.3]], **DT)
    probe = SumOfSines.random(2, n_sines=6, band=(0.5, 20.0), amplitude=amplitude, seed=3, **DT)
    x0 = torch.zeros(2, **DT) if x0 is None else x0
    return DesignProblem(system=LinearSystem(A, B), x0=x0, probe=probe, Q=torch.eye(2, **DT),
                         R=torch.eye(2, **DT), K0=K0, K_explore=K0, dt=0.02, n_samples=n_samples, gamma=paper_gamma(),
                         T_window=2.0, n_harmonics=2, eps=1e-2, substeps=2, substeps_eval=4, attack_dt=0.02,
                         attack_dt_eval=0.02)


@pytest.fixture(scope="module")
def toy():
    P = toy_problem()
    designs = {"none": None, "constant": ConstantCamouflage(-torch.eye(2, **DT)[None], P.gamma, exact=True),
               "paper": ScalarCamouflage(paper_f, torch.eye(2, **DT))}
    out = assess_nonlinear(QuadraticPlant(), P, designs, substeps=2, attack_dt=0.04, attack_horizon=1.0)
    return P, designs, out


def test_learned_gain_against_control_lqr(toy):
    P, designs, out = toy
    K_ref = torch.as_tensor(control.lqr(A.numpy(), B.numpy(), np.eye(2), np.eye(2))[0], **DT)
    for name in designs:
        K = out["_objects"]["K"][name]
        err = float(torch.linalg.matrix_norm(K - K_ref) / torch.linalg.matrix_norm(K_ref))
        assert err == pytest.approx(out["designs"][name]["reduced_arrl_K_error"], rel=1e-6)
        single = out["designs"][name]["reduced_arrl_K_error_single"]
        # the pair cancels the leading bias of the quadratic terms: far below one exploration's error
        assert err < 1e-3 and err < 0.05 * single, (name, err, single)


def test_antithetic_pair_error_is_second_order():
    """Halving the probe amplitude divides the pair's gain error by about 4 (one exploration's by about 2)."""
    K_ref = torch.as_tensor(control.lqr(A.numpy(), B.numpy(), np.eye(2), np.eye(2))[0], **DT)
    errs, singles = [], []
    for a in (2e-2, 1e-2):
        P = toy_problem(a, n_samples=120)
        o = assess_nonlinear(QuadraticPlant(), P, {"none": None}, substeps=2, attack_dt=0.04, K_reference=K_ref,
                             attack_horizon=0.2)
        errs.append(o["designs"]["none"]["reduced_arrl_K_error"])
        singles.append(o["designs"]["none"]["reduced_arrl_K_error_single"])
    assert 3.0 < errs[0] / errs[1] < 5.0, errs
    assert 1.5 < singles[0] / singles[1] < 2.5, singles


def test_eavesdropper_sees_the_constant(toy):
    """A constant camouflage F0 is read as A + B F0 by the least-squares eavesdropper (docs/theory.md, section 7)."""
    P, designs, out = toy
    F0 = designs["constant"](torch.tensor(0.0, **DT)).reshape(2, 2)
    mod = out["_objects"]["models"]["constant"]
    assert float(torch.linalg.matrix_norm(mod.A - (A + B @ F0)) / torch.linalg.matrix_norm(A)) < 1e-3
    assert out["designs"]["none"]["eavesdropper_error"] < 1e-3
    assert out["designs"]["constant"]["eavesdropper_error"] == pytest.approx(
        float(torch.linalg.matrix_norm(B @ F0) / torch.linalg.matrix_norm(A)), rel=1e-2)


def test_attack_entries_and_iss(toy):
    P, designs, out = toy
    for name, r in out["designs"].items():
        assert r["attack_detected"] in (True, False)
        assert r["residual_energy"] >= 0 and r["attack_damage"] > 0
        assert r["iss_respected"] and -1e-12 <= r["iss_margin"] <= 1
        assert r["sup_norm_F"] <= P.gamma * (1 + 1e-9)
    assert out["designs"]["none"]["iss_margin"] == 1.0
    # a constant -gamma I: ||psi|| = gamma ||z|| at every stage, the margin is zero
    assert out["designs"]["constant"]["iss_margin"] == pytest.approx(0.0, abs=1e-9)
    # the nominal design's attack is nearly covert (the eavesdropper's model is nearly exact), the constant's is not
    assert out["designs"]["none"]["residual_energy"] < 1e-3 * out["designs"]["constant"]["residual_energy"]


def test_iss_violation_raises_and_flags():
    P = toy_problem(n_samples=30)
    bad = {"too_large": FunctionCamouflage(lambda t: 1.5 * P.gamma * torch.eye(2, **DT), 2, 2)}
    with pytest.raises(ISSBoundError, match="too_large"):
        assess_nonlinear(QuadraticPlant(), P, bad, substeps=2, attack_horizon=0.2)
    out = assess_nonlinear(QuadraticPlant(), P, bad, substeps=2, attack_horizon=0.2, on_violation="flag", single=False)
    r = out["designs"]["too_large"]
    assert not r["iss_respected"]
    assert r["iss_ratio"] == pytest.approx(1.5, rel=1e-9) and r["iss_margin"] == pytest.approx(-0.5, rel=1e-9)


def test_iss_ratio_by_hand():
    t = torch.arange(3, **DT)
    x = torch.tensor([[0.0, 0.0], [3.0, 4.0], [1.0, 0.0]], **DT)
    psi = torch.tensor([[0.0, 0.0], [0.5, 0.0], [0.0, 0.2]], **DT)
    assert float(iss_ratio(t, x, psi, 0.25)) == pytest.approx(0.8)         # max(0.5 / (0.25 * 5), 0.2 / 0.25)
    with pytest.raises(ParameterError):
        iss_ratio(t, x, psi, 0.0)


def test_state_bound_scalar():
    """x' = (-a + b F) x + b u: kappa = 1, the best lambda is the largest candidate, bound b u / (lambda - b gamma)."""
    a, b, g, u = 2.0, 0.5, 1.0, 3.0
    sb = iss_state_bound(torch.tensor([[-a]], **DT), torch.tensor([[b]], **DT), g, u, n_lambda=19)
    lam = a * 19 / 20
    assert sb["kappa"] == pytest.approx(1.0) and sb["lambda"] == pytest.approx(lam)
    assert sb["bound"] == pytest.approx(b * u / (lam - b * g), rel=1e-12)
    # from ||x(0)|| = x0: kappa x0 more (kappa = 1 for a scalar)
    sb0 = iss_state_bound(torch.tensor([[-a]], **DT), torch.tensor([[b]], **DT), g, u, n_lambda=19, x0_norm=0.7)
    assert sb0["bound"] == pytest.approx(0.7 + b * u / (lam - b * g), rel=1e-12)
    sb = iss_state_bound(torch.tensor([[-a]], **DT), torch.tensor([[b]], **DT), 10.0, u)
    assert sb["bound"] is None and sb["small_gain_ratio"] > 1
    with pytest.raises(StabilityError):
        iss_state_bound(torch.tensor([[0.1]], **DT), torch.tensor([[b]], **DT), g, u)


def test_antithetic_data_parity(toy):
    from arrl_torch import interval_data, simulate
    P = toy_problem(n_samples=20)
    tr = simulate(QuadraticPlant(), torch.zeros(2, **DT), dt=P.dt, n_samples=20, substeps=2, probe=P.probe, K=P.K0)
    d = interval_data(tr)
    pair = antithetic_data(d, d)
    assert torch.equal(pair.Ixx, 2 * d.Ixx) and torch.equal(pair.Ix, torch.zeros_like(d.Ix))
    with pytest.raises(ShapeError):
        antithetic_data(d, d.select(slice(0, 10)))


def test_errors():
    P = toy_problem(n_samples=30)
    with pytest.raises(ParameterError, match="designs"):
        assess_nonlinear(QuadraticPlant(), P, {})
    with pytest.raises(ParameterError, match="on_violation"):
        assess_nonlinear(QuadraticPlant(), P, {"none": None}, on_violation="warn")
    with pytest.raises(ParameterError, match="attack_horizon"):
        assess_nonlinear(QuadraticPlant(), P, {"none": None}, attack_horizon=5.0)

    class Other(QuadraticPlant):
        def linearize(self):
            return 2 * A, B.clone()
    with pytest.raises(ParameterError, match="linearisation"):
        assess_nonlinear(Other(), P, {"none": None})


def test_kundur_trajectory_against_solve_ivp():
    """A piece of the camouflaged exploration on the nonlinear Kundur grid against scipy's solve_ivp."""
    from arrl_torch.systems.kundur import KundurGrid, kundur_design_problem
    grid = KundurGrid()
    P = kundur_design_problem(grid, n_samples=20, substeps=2, substeps_eval=2)
    cam = ScalarCamouflage(paper_f, P.K_explore)
    out = assess_nonlinear(grid, P, {"paper": cam}, n_samples=20, substeps=8, attack_horizon=0.1, attack_dt=0.05,
                           single=False)
    z = out["_objects"]["z_plus"][0].numpy()                         # (21, 15), 0.2 s
    plant = grid.reduced_plant()
    K0 = P.K_explore

    def rhs(t, y):
        tt = torch.tensor(t, **DT)
        zz = torch.as_tensor(y, **DT)
        v = P.probe(tt) - K0 @ zz + cam(tt) @ zz
        return plant.f(tt, zz, v).numpy()
    sol = solve_ivp(rhs, (0.0, 0.2), np.zeros(15), t_eval=np.linspace(0.0, 0.2, 21), rtol=1e-11, atol=1e-14,
                    method="DOP853")
    scale = np.abs(sol.y.T).max(0)
    assert np.abs(z - sol.y.T).max() < 1e-6 * np.abs(sol.y).max()
    assert scale.max() > 0 and math.isfinite(out["designs"]["paper"]["iss_ratio"])
    assert out["designs"]["paper"]["iss_ratio"] <= 1.0


def test_antithetic_pair_flips_the_initial_state():
    """From x0 != 0 the -u0 run starts from -x0: the pair's eavesdropper keeps its second-order bias (far below
    one run's, whose x0-probe cross terms are first order); a pair from the same +x0 would not cancel them."""
    x0 = torch.tensor([0.02, -0.015], **DT)
    P = toy_problem(n_samples=120, x0=x0)
    o = assess_nonlinear(QuadraticPlant(), P, {"none": None}, substeps=2, attack_dt=0.04, attack_horizon=0.2)
    r = o["designs"]["none"]
    assert r["eavesdropper_error"] < 0.05 * r["eavesdropper_error_single"], r
    assert o["_objects"]["z_plus"][0, 0].tolist() == x0.tolist()
    # the state bound counts the initial state: kappa ||x0|| is part of it when the small-gain condition holds
    if o["state_bound"]["bound"] is not None:
        assert o["state_bound"]["bound"] >= o["state_bound"]["kappa"] * float(torch.linalg.vector_norm(x0))


def test_scaled_plant_against_central_differences():
    """ScaledPlant's linearisation (S A S^-1, S B) against central differences of its own f."""
    s = torch.tensor([3.0, 0.25], **DT)
    sp = ScaledPlant(QuadraticPlant(), s)
    As, Bs = sp.linearize()
    h = 1e-6
    E = torch.eye(2, **DT) * h
    z0, v0 = torch.zeros(2, **DT), torch.zeros(2, **DT)
    A_fd = torch.stack([(sp.f(0.0, z0 + E[j], v0) - sp.f(0.0, z0 - E[j], v0)) / (2 * h) for j in range(2)], 1)
    B_fd = torch.stack([(sp.f(0.0, z0, v0 + E[j]) - sp.f(0.0, z0, v0 - E[j])) / (2 * h) for j in range(2)], 1)
    assert torch.allclose(As, A_fd, atol=1e-8) and torch.allclose(Bs, B_fd, atol=1e-8)
    with pytest.raises(ShapeError, match="scale"):
        ScaledPlant(QuadraticPlant(), torch.ones(3, **DT))
    with pytest.raises(ParameterError, match="scale"):
        ScaledPlant(QuadraticPlant(), torch.tensor([1.0, -1.0], **DT))


@pytest.fixture(scope="module")
def ne39_small():
    """A small assessment on the nonlinear 39-bus grid in scaled coordinates: 1.5 s explorations from a random
    initial state, no learning (too few intervals for its 1,083 unknowns), the attack under the LQR gain."""
    import scipy.linalg
    from arrl_torch.systems.grid import FluxDecayGrid
    grid = FluxDecayGrid("ne39")
    red = grid.reduced()
    n, m = red.A.shape[-1], red.B.shape[-1]
    g = torch.Generator().manual_seed(2)
    S = 10.0 ** (2.0 * torch.rand(n, generator=g, **DT))             # any positive scale: the coordinates y = S z
    Sm, Si = torch.diag(S), torch.diag(1.0 / S)
    K0 = grid.stabilizing_gain(k_stab=20.0) @ Si
    probe = SumOfSines.random(m, n_sines=40, band=(1.0, 100.0), amplitude=1e-4, seed=4, **DT)
    P = DesignProblem(system=LinearSystem(Sm @ red.A @ Si, Sm @ red.B), x0=1e-4 * torch.randn(n, generator=g, **DT),
                      probe=probe, Q=torch.eye(n, **DT), R=1e2 * torch.eye(m, **DT), K0=K0, K_explore=K0, dt=0.01,
                      n_samples=150, substeps=1, substeps_eval=1, gamma=0.05, eps=1.0, T_window=1.0,
                      n_harmonics=1, attack_dt=0.05, attack_dt_eval=0.05)
    X = scipy.linalg.solve_continuous_are(*(M.numpy() for M in (P.A, P.B, P.Q, P.R)))
    K_ref = torch.as_tensor(np.linalg.solve(P.R.numpy(), P.B.numpy().T @ X), **DT)
    F0 = -P.gamma * K0 / torch.linalg.matrix_norm(K0, ord=2)
    designs = {"none": None, "constant": ConstantCamouflage(F0[None], P.gamma, exact=True)}
    plant = ScaledPlant(grid.reduced_plant(), S)
    out = assess_nonlinear(plant, P, designs, substeps=8, attack_dt=0.05, attack_horizon=0.2, single=True,
                           K_reference=K_ref, learn_gain=False, n_t_bound=200)
    return grid, S, P, F0, designs, out


def test_ne39_trajectory_against_solve_ivp(ne39_small):
    """The +u0 camouflaged exploration on the nonlinear 39-bus grid (scaled coordinates, from x0) against scipy's
    solve_ivp on the unscaled reduced grid."""
    grid, S, P, F0, _, out = ne39_small
    y = out["_objects"]["z_plus"][1, :21].numpy()                    # design 'constant', 0.2 s
    plant = grid.reduced_plant()
    s = S.numpy()

    def rhs(t, z):
        tt = torch.tensor(t, **DT)
        yy = torch.as_tensor(z * s, **DT)
        v = P.probe(tt) - P.K_explore @ yy + F0 @ yy
        return plant.f(tt, torch.as_tensor(z, **DT), v).numpy()
    sol = solve_ivp(rhs, (0.0, 0.2), P.x0.numpy() / s, t_eval=np.linspace(0.0, 0.2, 21), rtol=1e-11, atol=1e-16,
                    method="DOP853")
    assert sol.success
    ref = sol.y.T * s
    assert np.abs(y - ref).max() < 1e-6 * np.abs(ref).max()


def test_ne39_iss_and_eavesdropper(ne39_small):
    grid, S, P, F0, designs, out = ne39_small
    assert out["setup"]["linearisation_error"] < 1e-6 and out["setup"]["gain_learned"] is False
    r = out["designs"]["constant"]
    # ISS ratio by hand at the samples of the +u0 run: psi = F0 y, a lower bound of the stage maximum reported
    y = out["_objects"]["z_plus"][1]
    by_hand = float((torch.linalg.vector_norm(y @ F0.T, dim=-1) / (P.gamma * torch.linalg.vector_norm(y, dim=-1))).max())
    assert 0.05 < by_hand <= r["iss_ratio"] * (1 + 1e-12) and r["iss_ratio"] <= 1 + 1e-9 and r["iss_respected"]
    assert r["iss_margin"] == pytest.approx(1 - r["iss_ratio"], abs=1e-15)
    assert out["designs"]["none"]["iss_ratio"] == 0.0
    # no gain learned: the reduced-ARRL entries are empty, and the attack ran under K_reference for both designs
    assert r["reduced_arrl_K_error"] is None and r["reduced_arrl_failure"] is None
    assert r["attack_detected"] in (True, False) and r["residual_energy"] >= 0
    # the least-squares eavesdropper of the pair reads the constant as A + B F0 (the quadratic bias cancels)
    mod = out["_objects"]["models"]["constant"]
    assert float(torch.linalg.matrix_norm(mod.A - (P.A + P.B @ F0)) / torch.linalg.matrix_norm(P.A)) < 1e-3
    assert out["designs"]["none"]["eavesdropper_error"] < 1e-3
