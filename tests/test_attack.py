"""The attacker: eavesdropper identification, attack signals, covert attack simulation, the case-study
pipeline, and the deprecated module paths.

References: the true plant matrices, scipy.linalg.lstsq, scipy.integrate.solve_ivp, scipy.linalg.expm.
"""
import math
import subprocess
import sys
import warnings

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg
import torch

from arrl_torch import (LinearSystem, RankConditionError, ShapeError, SumOfSines, consensus_network, interval_data,
                        paper_camouflage, simulate)
from arrl_torch.attacks import simulate_covert_attack
from arrl_torch.errors import AttackConfigError, ParameterError
from arrl_torch.identify import IdentifiedModel, identify_ls, worst_case_model
from arrl_torch.metrics import attacker_id_error, hidden_energy, residual_energy
from arrl_torch.pipeline import AttackOptions, EavesdropOptions, ExploreOptions, LearnOptions, run_timeline
from arrl_torch.signals import AttackSignal, FourierAttack, attack_basis

# Exact interval integrals (RK4 on the augmented ODE) make dx = A Ix + B Iu hold to rounding; the LS
# fit then recovers the model to a few hundred ulps of the conditioning of [Ix Iu].
LS_EXACT_RTOL = 1e-9
# Camouflage of the paper (|F| ~ 0.3) biases A~ by a few tenths relative: anything above this is "far off".
CAMOUFLAGE_BIAS_MIN = 0.05
# RK4 with 0.01 s / 4 substeps vs solve_ivp(DOP853, rtol 1e-11) on a smooth attacked loop.
RK4_VS_SOLVE_IVP_ATOL = 1e-8
# Lemma 1 in the discrete simulator: RK4 is linear, so the measured state equals the attack-free one to rounding.
LEMMA1_ATOL = 1e-12
# One RK4 step per 0.01 s sample (the old window simulation) against expm: global error ~ (h ||A||)^4; measured 4e-10.
RK4_ONE_STEP_ATOL = 2e-9
# Parseval on the attack window: sum of squares of the coefficients vs a fine trapezoid of ||zeta||^2.
PARSEVAL_RTOL = 1e-8


def random_system(n, m, seed):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, n))
    A = A - (np.max(np.linalg.eigvals(A).real) + 1.0) * np.eye(n)     # Hurwitz
    B = rng.standard_normal((n, m))
    return A, B


def explore(A, B, *, camouflage=None, seed=0, n_samples=60):
    system = LinearSystem(torch.tensor(A), torch.tensor(B))
    probe = SumOfSines.random(B.shape[1], n_sines=8, band=(1.0, 30.0), seed=seed)
    x0 = torch.linspace(0.5, -0.5, A.shape[0], dtype=torch.float64)
    traj = simulate(system, x0, n_samples=n_samples, substeps=4, probe=probe, camouflage=camouflage)
    return system, traj, interval_data(traj)


# ------------------------------------------------------------------------------------------------ identify_ls
@pytest.mark.parametrize("n, m", [(2, 1), (4, 2), (6, 6)])
def test_identify_ls_recovers_the_true_model_without_camouflage(n, m):
    A, B = random_system(n, m, seed=n)
    _, _, data = explore(A, B)
    model = identify_ls(data)
    np.testing.assert_allclose(model.A.numpy(), A, rtol=0, atol=LS_EXACT_RTOL * np.abs(A).max())
    np.testing.assert_allclose(model.B.numpy(), B, rtol=0, atol=LS_EXACT_RTOL * np.abs(A).max())


def test_identify_ls_matches_scipy_lstsq():
    A, B = random_system(3, 2, seed=1)
    cam = paper_camouflage(3, 2)
    _, _, data = explore(A, B, camouflage=cam)
    Z = np.hstack([data.Ix.numpy(), data.Iu.numpy()])
    theta = scipy.linalg.lstsq(Z, data.dx.numpy())[0]
    model = identify_ls(data)
    np.testing.assert_allclose(model.A.numpy(), theta[:3].T, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(model.B.numpy(), theta[3:].T, rtol=1e-10, atol=1e-12)


def test_camouflage_biases_the_eavesdropper_but_not_the_designer():
    system, setup = consensus_network("table")
    probe = SumOfSines.random(6, n_sines=20, band=(1.0, 100.0), seed=0)
    traj = simulate(system, setup["x0"], probe=probe, camouflage=paper_camouflage(6), substeps=4)
    data = interval_data(traj)
    eaves = identify_ls(data, input="recorded")
    designer = identify_ls(data, input="total")
    assert float(attacker_id_error(eaves.A, system.A)) > CAMOUFLAGE_BIAS_MIN
    assert float(attacker_id_error(designer.A, system.A)) < LS_EXACT_RTOL


def test_identify_ls_batched_equals_loop():
    mats = [random_system(3, 1, seed=s) for s in range(3)]
    A = torch.tensor(np.stack([a for a, _ in mats]))
    B = torch.tensor(np.stack([b for _, b in mats]))
    system = LinearSystem(A, B)
    probe = SumOfSines.random(1, n_sines=6, band=(1.0, 20.0), seed=3)
    traj = simulate(system, torch.ones(3), n_samples=40, substeps=2, probe=probe, camouflage=paper_camouflage(3, 1))
    batched = identify_ls(interval_data(traj))
    for i in range(3):
        single = simulate(LinearSystem(A[i], B[i]), torch.ones(3), n_samples=40, substeps=2, probe=probe,
                          camouflage=paper_camouflage(3, 1))
        one = identify_ls(interval_data(single))
        np.testing.assert_allclose(batched.A[i].numpy(), one.A.numpy(), rtol=1e-10, atol=1e-12)


def test_identify_ls_gradcheck():
    g = torch.Generator().manual_seed(0)
    from arrl_torch.data import IntervalData
    L, n, m = 8, 2, 1
    dx = torch.randn(L, n, generator=g, dtype=torch.float64, requires_grad=True)
    Ix = torch.randn(L, n, generator=g, dtype=torch.float64, requires_grad=True)
    Iu = torch.randn(L, m, generator=g, dtype=torch.float64, requires_grad=True)
    p = n * (n + 1) // 2

    def f(dx, Ix, Iu):
        d = IntervalData(torch.zeros(L, p), torch.zeros(L, p), torch.zeros(L, n, m), None, dx, Ix, Iu, None, 0.01)
        mdl = identify_ls(d)
        return mdl.A, mdl.B

    assert torch.autograd.gradcheck(f, (dx, Ix, Iu))


def test_identify_ls_too_few_intervals():
    A, B = random_system(4, 2, seed=0)
    _, _, data = explore(A, B, n_samples=5)
    with pytest.raises(RankConditionError, match="more intervals"):
        identify_ls(data)


def test_identify_ls_rejects_unknown_input_option():
    A, B = random_system(2, 1, seed=0)
    _, _, data = explore(A, B, n_samples=10)
    with pytest.raises(ValueError, match="input"):
        identify_ls(data, input="psi")


def test_worst_case_model_is_the_papers():
    system, _ = consensus_network("printed")
    model = worst_case_model(system.A, system.B, paper_camouflage(6), eps_sc=2.0)
    expected = system.A.numpy() - 2 * 0.3 * 1.02 * np.eye(6)   # the paper's worst case, f(0) = 0.3 (0 + 1 + 0.02)
    np.testing.assert_allclose(model.A.numpy(), expected, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(model.B.numpy(), np.eye(6))
    exact = worst_case_model(system.A, system.B, None)
    np.testing.assert_array_equal(exact.A.numpy(), system.A.numpy())


# ------------------------------------------------------------------------------------------------ signals
def test_attack_signal_step_and_ramp_values():
    step = AttackSignal("step", 3, amplitude=2.0, start=1.0, seed=4)
    ramp = AttackSignal("ramp", 3, amplitude=2.0, start=1.0, seed=4)
    t = torch.tensor(1.5, dtype=torch.float64)
    assert torch.all(step(torch.tensor(0.99, dtype=torch.float64)) == 0)
    np.testing.assert_allclose(step(t).abs().numpy(), [2.0, 2.0, 2.0])
    np.testing.assert_allclose(ramp(t).numpy(), step(t).numpy() * 0.5)


def test_attack_signal_sines_rms():
    sig = AttackSignal("sines", 2, amplitude=3.0, start=0.0, seed=1, n_sines=4, band=(20.0, 40.0))
    t = torch.linspace(0, 200, 200001, dtype=torch.float64)
    z = torch.stack([sig(ti) for ti in t[::10]])
    rms = z.pow(2).mean(0).sqrt()
    # amplitude / sqrt(2) per channel (independent sines), up to the beat of 4 close frequencies over 200 s
    np.testing.assert_allclose(rms.numpy(), 3.0 / math.sqrt(2), rtol=0.05)


def test_attack_signal_unknown_kind():
    with pytest.raises(AttackConfigError, match="sines"):
        AttackSignal("pulse", 2)


def test_attack_signal_amplitude_shape_mismatch():
    with pytest.raises(ShapeError, match="amplitude"):
        AttackSignal("step", 3, amplitude=torch.ones(2))


# ------------------------------------------------------------------------------------------------ covert attack
def attacked_reference(A, B, K, At, Bt, x_start, amp, sign, t_start, T_a, T_end):
    """solve_ivp of [x, x~] with a step attack, the controller on x - x~."""
    n = A.shape[0]

    def rhs(t, y):
        x, xt = y[:n], y[n:]
        z = amp * sign if t >= T_a else np.zeros(B.shape[1])
        u = -K @ (x - xt)
        return np.concatenate([A @ x + B @ (u + z), (At @ xt + Bt @ z) if t >= T_a else np.zeros(n)])

    pre = scipy.integrate.solve_ivp(rhs, (t_start, T_a), np.concatenate([x_start, np.zeros(n)]), method="DOP853",
                                    rtol=1e-11, atol=1e-13, dense_output=True)
    post = scipy.integrate.solve_ivp(rhs, (T_a, T_end), pre.y[:, -1], method="DOP853", rtol=1e-11, atol=1e-13,
                                     dense_output=True)
    return pre, post


def test_covert_attack_matches_solve_ivp_with_a_wrong_model():
    A, B = random_system(3, 2, seed=5)
    K = np.array([[1.0, 0.2, 0.0], [0.0, 0.5, 1.0]])
    At, Bt = A - 0.4 * np.eye(3), B * 1.1
    x_start = np.array([0.3, -0.2, 0.1])
    att = AttackSignal("step", 2, amplitude=1.5, start=1.0, seed=2)
    system = LinearSystem(torch.tensor(A), torch.tensor(B))
    run = simulate_covert_attack(system, torch.tensor(x_start), torch.tensor(K), torch.tensor(At), torch.tensor(Bt),
                                 att, t_start=0.5, T_end=2.0, dt=0.01, substeps=4)
    _, post = attacked_reference(A, B, K, At, Bt, x_start, 1.5, att.sign.numpy(), 0.5, 1.0, 2.0)
    t = run.t.numpy()
    sel = t >= 1.0
    y = post.sol(t[sel])
    np.testing.assert_allclose(run.x.numpy()[sel], y[:3].T, atol=RK4_VS_SOLVE_IVP_ATOL)
    np.testing.assert_allclose(run.x_tilde.numpy()[sel], y[3:].T, atol=RK4_VS_SOLVE_IVP_ATOL)
    assert torch.all(run.x_tilde[~torch.as_tensor(sel)] == 0)
    # the attack-free branch is the closed loop x' = (A - BK) x from x_start
    ref = np.stack([scipy.linalg.expm((A - B @ K) * (ti - 0.5)) @ x_start for ti in t])
    np.testing.assert_allclose(run.x_attack_free.numpy(), ref, atol=RK4_VS_SOLVE_IVP_ATOL)


def test_lemma1_exact_model_makes_the_attack_invisible():
    system, setup = consensus_network("table")
    K = 0.5 * torch.eye(6, dtype=torch.float64)
    att = AttackSignal("sines", 6, amplitude=5.0, start=3.0, seed=0)
    run = simulate_covert_attack(system, setup["x0"], K, system.A, system.B, att, t_start=2.0, T_end=5.0)
    torch.testing.assert_close(run.xbar, run.x_attack_free, rtol=0, atol=LEMMA1_ATOL)
    w = (3.0, 5.0)
    he = hidden_energy(run.t, run.x_tilde, w)
    assert he > 1.0
    assert residual_energy(run.t, run.xbar, run.x_attack_free, w) / he < 1e-20


def test_hidden_energy_gradient_wrt_amplitude():
    system, setup = consensus_network("table")
    a = torch.tensor(2.0, dtype=torch.float64, requires_grad=True)
    att = AttackSignal("sines", 6, amplitude=a, start=3.0, seed=0)
    At = system.A - 0.3 * torch.eye(6, dtype=torch.float64)
    run = simulate_covert_attack(system, setup["x0"], 0.5 * torch.eye(6, dtype=torch.float64), At, system.B, att,
                                 t_start=2.0, T_end=4.0)
    he = hidden_energy(run.t, run.x_tilde, (3.0, 4.0))
    re = residual_energy(run.t, run.xbar, run.x_attack_free, (3.0, 4.0))
    ga = torch.autograd.grad(he, a, retain_graph=True)[0]
    # x~ and xbar - xbar_attack_free are linear in the amplitude: both energies are a^2 times a constant.
    torch.testing.assert_close(ga, 2 * he.detach() / a.detach(), rtol=1e-10, atol=0)
    gr = torch.autograd.grad(re, a)[0]
    torch.testing.assert_close(gr, 2 * re.detach() / a.detach(), rtol=1e-10, atol=0)


def test_attack_before_exploration_end_is_rejected():
    system, setup = consensus_network("table")
    att = AttackSignal("step", 6, start=1.0)
    probe = SumOfSines.random(6, seed=0)
    with pytest.raises(AttackConfigError, match="before the end of exploration"):
        run_timeline(system, setup["x0"], ExploreOptions(probe), LearnOptions(setup["Q"], setup["R"], setup["K0"]),
                     attack=att)
    with pytest.raises(AttackConfigError, match="before the end of exploration"):
        simulate_covert_attack(system, setup["x0"], setup["K0"], system.A, system.B, att, t_start=2.0, T_end=3.0)


def test_attack_start_off_grid_or_after_end():
    system, setup = consensus_network("table")
    args = (system, setup["x0"], setup["K0"], system.A, system.B)
    with pytest.raises(AttackConfigError, match="grid"):
        simulate_covert_attack(*args, AttackSignal("step", 6, start=2.005), t_start=2.0, T_end=3.0, dt=0.01)
    with pytest.raises(AttackConfigError, match="T_end"):
        simulate_covert_attack(*args, AttackSignal("step", 6, start=3.0), t_start=2.0, T_end=3.0)


def test_unknown_attacker_model():
    with pytest.raises(AttackConfigError, match="worst_case"):
        EavesdropOptions("oracle")


@pytest.mark.parametrize("what", ["K", "A_tilde", "B_tilde", "x_start", "attack"])
def test_mismatched_shapes(what):
    system, setup = consensus_network("table")
    kw = dict(x_start=setup["x0"], K=setup["K0"], A_tilde=system.A, B_tilde=system.B,
              attack=AttackSignal("step", 6, start=3.0))
    bad = {"K": torch.zeros(6, 5), "A_tilde": torch.zeros(5, 5), "B_tilde": torch.zeros(6, 2),
           "x_start": torch.zeros(5), "attack": AttackSignal("step", 4, start=3.0)}
    kw[what] = bad[what]
    with pytest.raises(ShapeError, match="x_start|K|A_tilde|B_tilde|channels"):
        simulate_covert_attack(system, kw["x_start"], kw["K"], kw["A_tilde"], kw["B_tilde"], kw["attack"],
                               t_start=2.0, T_end=4.0)


def test_covert_attack_batched_equals_loop_and_attack_at_feedback_start():
    system, setup = consensus_network("table")
    K = torch.stack([0.5 * torch.eye(6, dtype=torch.float64), 1.5 * torch.eye(6, dtype=torch.float64)])
    At = system.A - 0.3 * torch.eye(6, dtype=torch.float64)
    att = AttackSignal("ramp", 6, amplitude=1.0, start=2.0, seed=3)      # starts with the feedback
    batched = simulate_covert_attack(system, setup["x0"], K, At, system.B, att, t_start=2.0, T_end=2.5)
    for i in range(2):
        one = simulate_covert_attack(system, setup["x0"], K[i], At, system.B, att, t_start=2.0, T_end=2.5)
        torch.testing.assert_close(batched.xbar[i], one.xbar, rtol=1e-13, atol=1e-15)
        torch.testing.assert_close(batched.x_tilde[i], one.x_tilde, rtol=1e-13, atol=1e-15)


def test_timeline_residual_energy_is_differentiable_in_the_camouflage_scale():
    """d residual_energy / d c through exploration, learning (Alg. 2), LS eavesdropping and the attack,
    against a central finite difference."""
    from arrl_torch import ScalarCamouflage
    system, setup = consensus_network("table")
    probe = SumOfSines.random(6, n_sines=20, band=(1.0, 100.0), seed=0)
    att = AttackSignal("sines", 6, amplitude=1.0, start=2.5, seed=1)

    def energy(c):
        cam = ScalarCamouflage(lambda t: -0.3 * c * (torch.sin(t) + torch.cos(t) + 0.02),
                               torch.eye(6, dtype=torch.float64))
        tl = run_timeline(system, setup["x0"], ExploreOptions(probe, cam, substeps=2),
                          LearnOptions(setup["Q"], setup["R"], setup["K0"], algorithm="reduced"),
                          attack=AttackOptions(att, T_end=3.0))
        cl = tl.closed_loop
        return residual_energy(cl.t, cl.xbar, cl.x_attack_free, (2.5, 3.0))

    c = torch.tensor(1.0, dtype=torch.float64, requires_grad=True)
    grad = torch.autograd.grad(energy(c), c)[0]
    h = 1e-4
    with torch.no_grad():
        fd = (energy(torch.tensor(1 + h, dtype=torch.float64))
              - energy(torch.tensor(1 - h, dtype=torch.float64))) / (2 * h)
    # central difference error O(h^2 E''') plus the learning's tolerance 1e-12: 1e-5 relative is ample
    torch.testing.assert_close(grad, fd, rtol=1e-5, atol=0)
    assert float(grad) > 0          # a stronger camouflage makes the attack more visible here


# ------------------------------------------------------------------------------------------------ the pipeline
def _small_timeline_args():
    system, setup = consensus_network("table")
    probe = SumOfSines.random(6, n_sines=20, band=(1.0, 100.0), seed=0)
    att = AttackSignal("step", 6, amplitude=0.5, start=1.0, seed=2)
    return system, setup, probe, att


def test_run_timeline_old_keywords_build_the_same_options_and_warn():
    system, setup, probe, att = _small_timeline_args()
    cam = paper_camouflage(6)
    new = run_timeline(system, setup["x0"], ExploreOptions(probe, cam, n_samples=100, substeps=2),
                       LearnOptions(setup["Q"], setup["R"], setup["K0"], algorithm="reduced"),
                       attack=AttackOptions(att, T_end=1.5, substeps=3), eavesdropping=EavesdropOptions("worst_case"))
    with pytest.warns(DeprecationWarning, match="ExploreOptions"):
        old = run_timeline(system, setup["x0"], Q=setup["Q"], R=setup["R"], K0=setup["K0"], probe=probe, attack=att,
                           camouflage=cam, algorithm="reduced", attacker="worst_case", n_samples=100, substeps=2,
                           feedback_substeps=3, T_end=1.5)
    for name in ("x", "xbar", "x_attack_free"):
        torch.testing.assert_close(getattr(old, name), getattr(new, name), rtol=0, atol=0)
    assert old.attacker.kind == new.attacker.kind == "worst_case"
    np.testing.assert_allclose(new.attacker.A.numpy(), system.A.numpy() - 2 * 0.3 * 1.02 * np.eye(6), atol=1e-15)


def test_run_timeline_option_errors():
    system, setup, probe, att = _small_timeline_args()
    learning = LearnOptions(setup["Q"], setup["R"], setup["K0"])
    with pytest.raises(ParameterError, match="exploration"), pytest.warns(DeprecationWarning):
        run_timeline(system, setup["x0"], ExploreOptions(probe), learning, probe=probe)
    with pytest.raises(TypeError, match="exploration"):
        run_timeline(system, setup["x0"], learning=learning)
    with pytest.raises(TypeError, match="unexpected keyword"):
        run_timeline(system, setup["x0"], ExploreOptions(probe), learning, subteps=3)


def test_run_timeline_accepts_a_given_model_and_a_bare_signal():
    system, setup, probe, att = _small_timeline_args()
    exact = IdentifiedModel(system.A, system.B, torch.zeros((), dtype=torch.float64), "exact")
    tl = run_timeline(system, setup["x0"], ExploreOptions(probe, n_samples=100, substeps=2),
                      LearnOptions(setup["Q"], setup["R"], setup["K0"]), attack=att,
                      eavesdropping=EavesdropOptions(exact))
    assert tl.attacker is exact
    assert tl.closed_loop.t[-1] == pytest.approx(10.0)                # AttackOptions' default T_end
    cl = tl.closed_loop
    torch.testing.assert_close(cl.xbar, cl.x_attack_free, rtol=0, atol=LEMMA1_ATOL)   # Lemma 1


class _NoMatrixPlant:
    """A plant without matrices: the worst-case attacker has nothing to perturb."""

    def __init__(self, system):
        self.n, self.m, self._s = system.n, system.m, system

    def f(self, t, x, v):
        return self._s.f(t, x, v)


def test_every_entry_point_checks_the_plant():
    system, setup, probe, att = _small_timeline_args()
    learning = LearnOptions(setup["Q"], setup["R"], setup["K0"])
    with pytest.raises(TypeError, match="system: expected a plant with attributes n, m and a method f"):
        simulate(object(), setup["x0"])
    with pytest.raises(TypeError, match="system: expected a plant"):
        simulate_covert_attack(object(), setup["x0"], setup["K0"], system.A, system.B, None, t_start=0.0, T_end=1.0)
    with pytest.raises(TypeError, match="system: expected a plant"):
        run_timeline(object(), setup["x0"], ExploreOptions(probe), learning)
    bad = _NoMatrixPlant(system)
    bad.m = 0
    with pytest.raises(ShapeError, match="system.m: expected a positive integer"):
        simulate(bad, setup["x0"])
    plant = _NoMatrixPlant(system)
    with pytest.raises(AttackConfigError, match="matrices A and B"):
        run_timeline(plant, setup["x0"], ExploreOptions(probe, n_samples=100, substeps=2), learning,
                     eavesdropping=EavesdropOptions("worst_case"))


# ------------------------------------------------------------------------------------------------ Fourier attack
def test_fourier_attack_energy_is_the_coefficient_norm():
    """int_{T_a}^{T_a + T} ||zeta||^2 = ||c||^2 (orthonormal basis), zero before T_a."""
    g = torch.Generator().manual_seed(0)
    c = torch.randn(2 * 7, generator=g, dtype=torch.float64)
    atk = FourierAttack(c, 2, T_window=2.0, n_harmonics=3, start=1.0)
    t = torch.linspace(1.0, 3.0, 20001, dtype=torch.float64)
    z = torch.stack([atk(ti) for ti in t])
    np.testing.assert_allclose(np.trapezoid((z.numpy() ** 2).sum(-1), t.numpy()), float(c @ c), rtol=PARSEVAL_RTOL)
    assert torch.all(atk(torch.tensor(0.99, dtype=torch.float64)) == 0)
    phi = attack_basis(torch.tensor(0.25, dtype=torch.float64), 2.0, 3)
    np.testing.assert_allclose(atk(torch.tensor(1.25, dtype=torch.float64)).numpy(),
                               c.reshape(2, 7).numpy() @ phi.numpy(), rtol=1e-14)
    with pytest.raises(ShapeError, match="coefficients"):
        FourierAttack(c[:-1], 2, T_window=2.0, n_harmonics=3)


def test_fourier_attack_on_a_grid_matches_the_explicit_series():
    """FourierAttack.on_grid: the series sum_l c_il phi_l(t - T_a) written out with numpy, zero before T_a, batched."""
    c = np.random.default_rng(3).standard_normal((2, 2 * 5))
    atk = FourierAttack(torch.tensor(c), 2, T_window=2.0, n_harmonics=2, start=1.0)
    t = np.linspace(0.0, 3.0, 301)
    tau = t - 1.0
    w = 2 * math.pi * np.arange(1, 3) / 2.0
    phi = np.concatenate([np.full((301, 1), 1 / math.sqrt(2.0)),
                          math.sqrt(2 / 2.0) * np.stack([np.cos(np.outer(tau, w)), np.sin(np.outer(tau, w))],
                                                        -1).reshape(301, 4)], -1)      # (T, 2K+1)
    ref = np.einsum("bil,tl->bti", c.reshape(2, 2, 5), phi) * (t >= 1.0 - 1e-12)[None, :, None]
    z = atk.on_grid(torch.tensor(t))
    assert z.shape == (2, 301, 2)
    np.testing.assert_allclose(z.numpy(), ref, rtol=0, atol=1e-14)


def test_covert_attack_with_a_fourier_attack_matches_solve_ivp():
    A, B = random_system(3, 2, seed=7)
    K = np.array([[0.5, 0.0, 0.2], [0.1, 0.8, 0.0]])
    At, Bt = A + 0.2 * np.eye(3), B
    c = np.random.default_rng(1).standard_normal(2 * 3)
    atk = FourierAttack(torch.tensor(c), 2, T_window=1.0, n_harmonics=1, start=0.5)
    x_start = np.array([0.2, 0.0, -0.1])
    run = simulate_covert_attack(LinearSystem(torch.tensor(A), torch.tensor(B)), torch.tensor(x_start),
                                 torch.tensor(K), torch.tensor(At), torch.tensor(Bt), atk, t_start=0.5, T_end=1.5,
                                 dt=0.01, substeps=4)
    C = c.reshape(2, 3)

    def rhs(t, y):
        tau = t - 0.5
        phi = np.array([1.0, math.sqrt(2) * math.cos(2 * math.pi * tau), math.sqrt(2) * math.sin(2 * math.pi * tau)])
        z = C @ phi
        x, xt, xf = y[:3], y[3:6], y[6:]
        return np.concatenate([A @ x + B @ (z - K @ (x - xt)), At @ xt + Bt @ z, (A - B @ K) @ xf])
    sol = scipy.integrate.solve_ivp(rhs, (0.5, 1.5), np.concatenate([x_start, np.zeros(3), x_start]),
                                    t_eval=run.t.numpy(), method="DOP853", rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(run.x.numpy(), sol.y[:3].T, atol=RK4_VS_SOLVE_IVP_ATOL)
    np.testing.assert_allclose(run.residual.numpy(), (sol.y[:3] - sol.y[3:6] - sol.y[6:]).T,
                               atol=RK4_VS_SOLVE_IVP_ATOL)


# ------------------------------------------------------------------------------------------------ old module paths
def test_old_module_paths_still_work_and_warn():
    import arrl_torch.adversary as adversary
    import arrl_torch.attack as attack
    from arrl_torch import attacks, identify, metrics, pipeline, signals
    from arrl_torch.simulate import StageRecord
    for old, name, new in ((attack, "identify_ls", identify.identify_ls),
                           (attack, "run_timeline", pipeline.run_timeline),
                           (attack, "AttackSignal", signals.AttackSignal),
                           (attack, "simulate_covert_attack", attacks.simulate_covert_attack),
                           (adversary, "IdentifiedModel", identify.IdentifiedModel),
                           (adversary, "covert_damage", attacks.covert_damage),
                           (adversary, "relative_error", metrics.relative_error),
                           (adversary, "StageRecord", StageRecord)):
        with pytest.warns(DeprecationWarning, match=f"{old.__name__}.{name} is deprecated"):
            obj = getattr(old, name)
        assert obj is new
    with pytest.warns(DeprecationWarning):
        from arrl_torch.adversary import simulate_recorded
    with pytest.raises(AttributeError):
        attack.no_such_name                                            # noqa: B018
    system, setup = consensus_network("table")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        traj, rec = simulate_recorded(system, setup["x0"], n_samples=3, substeps=2)
    assert isinstance(rec, StageRecord) and rec.x.shape == (3, 2, 4, 6)


def test_old_simulate_attack_and_detection_time_keep_their_behaviour():
    """adversary.simulate_attack over the window (one RK4 step per sample) against expm of the linear
    closed loop; adversary.detection_time is the first sample where the cumulative energy passes eps."""
    import arrl_torch.adversary as adversary
    A, B = random_system(2, 1, seed=3)
    K = np.array([[0.4, 0.3]])
    c = np.array([0.0, 0.0, 0.0])                      # no attack: x follows the attack-free loop, r = 0
    x_start = np.array([0.3, -0.2])
    with pytest.warns(DeprecationWarning):
        out = adversary.simulate_attack(torch.tensor(A), torch.tensor(B), torch.tensor(K), torch.tensor(A),
                                        torch.tensor(B), torch.tensor(c), T_window=1.0, n_harmonics=1, dt=0.01,
                                        x_start=torch.tensor(x_start))
    ref = np.stack([scipy.linalg.expm((A - B @ K) * t) @ x_start for t in out["tau"].numpy()])
    np.testing.assert_allclose(out["x"].numpy(), ref, atol=RK4_ONE_STEP_ATOL)
    assert set(out) == {"tau", "zeta", "x", "x_tilde", "xbar", "r", "x_free"}
    tau = out["tau"]
    r = torch.ones(tau.shape[0], 2, dtype=torch.float64)          # ||r||^2 = 2: energy 2 tau
    with pytest.warns(DeprecationWarning):
        detection_time = adversary.detection_time
    assert detection_time(r, tau, 0.5) == pytest.approx(0.26)
    assert detection_time(r * 0, tau, 0.5) is None


def test_import_arrl_torch_is_warning_free():
    code = "import arrl_torch, arrl_torch.attack, arrl_torch.adversary"
    proc = subprocess.run([sys.executable, "-W", "error::DeprecationWarning", "-c", code], capture_output=True,
                          text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]
