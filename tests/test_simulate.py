"""Simulator against scipy.integrate.solve_ivp; RK4 order; batching; the stage record; ISS and shape errors."""
import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from arrl_torch import (ISSBoundError, LinearSystem, ScalarCamouflage, ShapeError, SumOfSines, paper_camouflage,
                        paper_gamma, simulate)
from arrl_torch.linalg import sym_quad
from arrl_torch.simulate import odeint_rk4, rk4_step, stage_times

from conftest import random_stable_system

T = torch.float64
SIM_RTOL = 1e-9          # the required accuracy of states and interval integrals vs solve_ivp(rtol=1e-12)


def _setup(n=3, m=2, seed=0):
    A, B = random_stable_system(n, m, seed)
    probe = SumOfSines.random(m, n_sines=5, band=(1.0, 20.0), seed=seed)
    cam = ScalarCamouflage(lambda t: 0.2 * torch.sin(2 * t) + 0.1, torch.tensor(np.eye(m, n) + 0.3, dtype=T))
    x0 = torch.linspace(0.5, -0.5, n, dtype=T)
    return A, B, probe, cam, x0


def _reference(A, B, probe, cam, x0, dt, S):
    """solve_ivp of the augmented ODE (state + all integrands), integrals reset at every sample."""
    n, m = B.shape
    amp, w, ph = probe.amplitude.numpy(), probe.freq.numpy(), probe.phase.numpy()
    M = cam.M.numpy()

    def inputs(t, x):
        u = (amp * np.sin(w * t + ph)).sum(-1)
        psi = (0.2 * np.sin(2 * t) + 0.1) * M @ x
        return u, psi

    def rhs(t, y):
        x = y[:n]
        u, psi = inputs(t, x)
        iu = np.triu_indices(n)
        g = np.concatenate([np.outer(x, x)[iu], np.outer(x, u).ravel(), x, u, np.outer(x, psi).ravel(), psi])
        return np.concatenate([A @ x + B @ (u + psi), g])

    xs, ints = [x0.numpy()], []
    p = n * (n + 1) // 2
    y = x0.numpy()
    for s in range(S):
        y0 = np.concatenate([y, np.zeros(p + 2 * n * m + n + 2 * m)])
        sol = solve_ivp(rhs, (s * dt, (s + 1) * dt), y0, method="DOP853", rtol=1e-13, atol=1e-15)
        y = sol.y[:n, -1]
        xs.append(y)
        ints.append(sol.y[n:, -1])
    return np.array(xs), np.array(ints)


@pytest.mark.parametrize("generic", [False, True])
def test_states_and_integrals_match_solve_ivp(generic):
    """Both paths of simulate: the linear plant's step maps and any plant's stage loop (``generic``)."""
    A, B, probe, cam, x0 = _setup()
    dt, S = 0.01, 40
    plant = _GenericPlant(LinearSystem(A, B)) if generic else LinearSystem(A, B)
    tr = simulate(plant, x0, dt=dt, n_samples=S, substeps=20, probe=probe, camouflage=cam)
    X_ref, I_ref = _reference(A, B, probe, cam, x0, dt, S)
    np.testing.assert_allclose(tr.x.numpy(), X_ref, rtol=0, atol=SIM_RTOL * np.abs(X_ref).max())
    n, m = B.shape
    p = n * (n + 1) // 2
    ours = np.concatenate([tr.Ixx.numpy(), tr.Ixu.reshape(S, -1).numpy(), tr.Ix.numpy(), tr.Iu.numpy(),
                           tr.Ixpsi.reshape(S, -1).numpy(), tr.Ipsi.numpy()], -1)
    scale = np.abs(I_ref).max(0)
    print(f"states: max rel err {np.abs(tr.x.numpy() - X_ref).max() / np.abs(X_ref).max():.2e}; integrals: "
          f"{(np.abs(ours - I_ref).max(0) / scale).max():.2e}")
    np.testing.assert_array_less(np.abs(ours - I_ref).max(0), SIM_RTOL * scale + 1e-16)
    assert ours.shape[-1] == p + 2 * n * m + n + 2 * m


def test_rk4_order_is_four():
    A, B, probe, cam, x0 = _setup(seed=1)
    system = LinearSystem(A, B)
    dt, S = 0.1, 10
    X_ref, _ = _reference(A, B, probe, cam, x0, dt, S)
    errs = [np.abs(simulate(system, x0, dt=dt, n_samples=S, substeps=k, probe=probe, camouflage=cam,
                            integrals=False).x.numpy() - X_ref).max() for k in (2, 4, 8)]
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    print(f"RK4 observed orders {orders}")
    assert np.all(np.abs(orders - 4.0) < 0.3), orders


def test_batched_equals_loop():
    mats = [random_stable_system(4, 2, s) for s in range(3)]
    A = torch.tensor(np.stack([a for a, _ in mats])); B = torch.tensor(np.stack([b for _, b in mats]))
    probe = SumOfSines.random(2, n_sines=4, seed=3, batch_shape=(3,))
    x0 = torch.tensor([[0.1, 0.2, 0.3, 0.4]], dtype=T).expand(3, 4)
    cam = paper_camouflage(4, 2)
    tb = simulate(LinearSystem(A, B), x0, dt=0.02, n_samples=15, substeps=3, probe=probe, camouflage=cam)
    for i in range(3):
        pi = SumOfSines(probe.amplitude[i], probe.freq[i], probe.phase[i])
        ti = simulate(LinearSystem(A[i], B[i]), x0[i], dt=0.02, n_samples=15, substeps=3, probe=pi, camouflage=cam)
        for name in ("x", "u", "psi", "Ixx", "Ixu", "Ixpsi", "Ix", "Iu"):
            torch.testing.assert_close(getattr(tb, name)[i], getattr(ti, name), rtol=1e-13, atol=1e-14)


def test_integrals_of_constant_state_are_exact():
    """x' = 0: the integral of x_a x_b over one sample is dt * x_a x_b (hand-derived)."""
    system = LinearSystem(torch.zeros(2, 2, dtype=T), torch.zeros(2, 1, dtype=T))
    x0 = torch.tensor([2.0, -3.0], dtype=T)
    tr = simulate(system, x0, dt=0.1, n_samples=3, substeps=2)
    torch.testing.assert_close(tr.Ixx, 0.1 * sym_quad(x0).expand(3, 3), rtol=1e-14, atol=0)


@pytest.mark.parametrize("k, skip", [(1, 0), (1, 3), (2, 1), (5, 0)])
def test_interval_rows_are_sums_of_sample_integrals(k, skip):
    """interval_data: row l covers samples skip + l k ... skip + (l + 1) k - 1, so its integrals are the sums of
    theirs and its end-point terms are the differences of x_a x_b and x at its two ends (by hand, in a loop)."""
    from arrl_torch import interval_data
    A, B, probe, cam, x0 = _setup()
    tr = simulate(LinearSystem(torch.tensor(A), torch.tensor(B)), x0, dt=0.05, n_samples=23, substeps=2,
                  probe=probe, camouflage=cam)
    d = interval_data(tr, samples_per_interval=k, skip=skip)
    L = (23 - skip) // k
    assert d.L == L
    for l in range(L):
        s0, s1 = skip + l * k, skip + (l + 1) * k
        for name in ("Ixx", "Ixu", "Ixpsi", "Ix", "Iu", "Ipsi"):
            blk = getattr(tr, name)[s0:s1]
            torch.testing.assert_close(getattr(d, name)[l], blk.sum(0), rtol=1e-15, atol=0)
        xa, xb = tr.x[s0], tr.x[s1]
        assert torch.equal(d.dx[l], xb - xa)
        assert torch.equal(d.dxx[l], sym_quad(xb) - sym_quad(xa))


def test_iss_violation_names_time_and_norm():
    A, B, probe, _, x0 = _setup()
    cam = ScalarCamouflage(lambda t: 0.3 * (torch.sin(t) + torch.cos(t) + 0.02), torch.eye(2, 3, dtype=T))
    with pytest.raises(ISSBoundError, match=r"\|\|F\(t\)\|\|_2 = 0.4\d* at t = 0.7\d* s exceeds .*gamma = 0.3"):
        simulate(LinearSystem(A, B), x0, dt=0.01, n_samples=100, probe=probe, camouflage=cam, gamma=0.3)
    # The paper's own bound passes.
    simulate(LinearSystem(A, B), x0, dt=0.01, n_samples=100, probe=probe, camouflage=paper_camouflage(3, 2),
             gamma=paper_gamma())


def test_shape_errors():
    A, B, probe, cam, x0 = _setup()
    system = LinearSystem(A, B)
    with pytest.raises(ShapeError, match=r"x0: expected shape \(\*batch, 3\)"):
        simulate(system, torch.zeros(4, dtype=T), n_samples=2)
    with pytest.raises(ShapeError, match=r"K: expected shape \(\*batch, 2, 3\)"):
        simulate(system, x0, n_samples=2, K=torch.zeros(3, 2, dtype=T))
    with pytest.raises(ShapeError, match=r"camouflage: expected F\(t\) of shape"):
        simulate(system, x0, n_samples=2, camouflage=paper_camouflage(2))
    with pytest.raises(ShapeError, match="B: expected shape"):
        LinearSystem(torch.zeros(3, 3, dtype=T), torch.zeros(2, 1, dtype=T))
    with pytest.raises(ShapeError, match="A: expected a square"):
        LinearSystem(torch.zeros(3, 2, dtype=T), torch.zeros(3, 1, dtype=T))
    with pytest.raises(ValueError, match="NaN"):
        simulate(system, torch.tensor([np.nan, 0, 0], dtype=T), n_samples=2)


# ------------------------------------------------------------------------------------------------ stage record
class _SpyPlant:
    """Wraps a plant and keeps (t, x, v) of every call of f: simulate calls the plant at the RK4 stages only."""

    def __init__(self, system):
        self.system, self.n, self.m, self.dtype = system, system.n, system.m, system.dtype
        self.calls = []

    def f(self, t, x, v):
        self.calls.append((t, x, v))
        return self.system.f(t, x, v)


def test_stage_record_is_what_the_plant_was_called_with():
    A, B, probe, cam, x0 = _setup()
    spy = _SpyPlant(LinearSystem(A, B))
    K = 0.2 * torch.ones(2, 3, dtype=T)
    S, sub = 6, 3
    tr = simulate(spy, x0, dt=0.02, n_samples=S, substeps=sub, probe=probe, camouflage=cam, K=K, record_stages=True)
    rec = tr.stages
    assert len(spy.calls) == S * sub * 4
    assert rec.t.shape == (S, sub, 4) and rec.x.shape == (S, sub, 4, 3)
    assert rec.u.shape == rec.psi.shape == (S, sub, 4, 2)
    t_spy = torch.stack([torch.as_tensor(c[0], dtype=T) for c in spy.calls])
    x_spy = torch.stack([c[1] for c in spy.calls])
    v_spy = torch.stack([c[2] for c in spy.calls])
    torch.testing.assert_close(rec.t.reshape(-1), t_spy, rtol=0, atol=0)
    torch.testing.assert_close(rec.x.reshape(-1, 3), x_spy, rtol=0, atol=0)
    torch.testing.assert_close((rec.u + rec.psi).reshape(-1, 2), v_spy, rtol=0, atol=0)
    assert rec.h == pytest.approx(0.02 / sub, rel=1e-15)
    # Without the record the run is the same; the LinearSystem runs through the time-parallel RK4 step maps
    # (the same arithmetic in another order), so equal up to rounding, stages included.
    lin = simulate(LinearSystem(A, B), x0, dt=0.02, n_samples=S, substeps=sub, probe=probe, camouflage=cam, K=K,
                   record_stages=True)
    plain = simulate(LinearSystem(A, B), x0, dt=0.02, n_samples=S, substeps=sub, probe=probe, camouflage=cam, K=K)
    assert plain.stages is None
    torch.testing.assert_close(plain.x, lin.x, rtol=0, atol=0)
    torch.testing.assert_close(plain.x, tr.x, rtol=1e-13, atol=1e-15)
    for f in ("t", "x", "u", "psi"):
        torch.testing.assert_close(getattr(lin.stages, f), getattr(rec, f), rtol=1e-13, atol=1e-15)
    for f in ("Ixx", "Ixu", "Ixpsi", "Ix", "Iu", "Ipsi"):
        torch.testing.assert_close(getattr(plain, f), getattr(tr, f), rtol=1e-13, atol=1e-15)


def test_stage_record_of_the_first_step_by_hand():
    """The four stage arguments of RK4's first step, evaluated directly in numpy."""
    A, B, probe, cam, x0 = _setup()
    h = 0.01 / 2
    tr = simulate(LinearSystem(A, B), x0, dt=0.01, n_samples=2, substeps=2, probe=probe, camouflage=cam,
                  record_stages=True)
    amp, w, ph, M = probe.amplitude.numpy(), probe.freq.numpy(), probe.phase.numpy(), cam.M.numpy()

    def f(t, x):
        u = (amp * np.sin(w * t + ph)).sum(-1)
        return A @ x + B @ (u + (0.2 * np.sin(2 * t) + 0.1) * M @ x), u

    y0 = x0.numpy()
    k1, u1 = f(0.0, y0)
    y2 = y0 + h / 2 * k1
    k2, u2 = f(h / 2, y2)
    y3 = y0 + h / 2 * k2
    k3, u3 = f(h / 2, y3)
    y4 = y0 + h * k3
    _, u4 = f(h, y4)
    rec = tr.stages
    np.testing.assert_allclose(rec.t[0, 0].numpy(), [0.0, h / 2, h / 2, h], rtol=1e-15, atol=0)
    np.testing.assert_allclose(rec.x[0, 0].numpy(), np.stack([y0, y2, y3, y4]), rtol=1e-14, atol=1e-16)
    np.testing.assert_allclose(rec.u[0, 0].numpy(), np.stack([u1, u2, u3, u4]), rtol=1e-13, atol=1e-15)


def test_stage_integrals_equal_the_interval_integrals():
    """RK4's quadrature over the record gives back every per-sample integral of the simulator."""
    A, B, probe, cam, x0 = _setup()
    S, sub = 8, 4
    tr = simulate(LinearSystem(A, B), torch.stack([x0, -x0]), dt=0.01, n_samples=S, substeps=sub, probe=probe,
                  camouflage=cam, record_stages=True)
    rec = tr.stages
    one = torch.ones(1, *rec.t.shape, dtype=T)
    n, m = 3, 2
    torch.testing.assert_close(rec.integrate(one)[..., 0, :], tr.Ix, rtol=1e-13, atol=1e-17)
    torch.testing.assert_close(rec.integrate(one, rec.u)[..., 0, :], tr.Iu, rtol=1e-13, atol=1e-17)
    torch.testing.assert_close(rec.integrate(one, rec.psi)[..., 0, :], tr.Ipsi, rtol=1e-13, atol=1e-17)
    torch.testing.assert_close(rec.integrate(one, sym_quad(rec.x))[..., 0, :], tr.Ixx, rtol=1e-13, atol=1e-17)
    xu = (rec.x.unsqueeze(-1) * rec.u.unsqueeze(-2)).flatten(-2)
    torch.testing.assert_close(rec.integrate(one, xu)[..., 0, :].reshape(2, S, n, m), tr.Ixu, rtol=1e-13, atol=1e-17)
    # A time-weighted integral against solve_ivp of the augmented ODE z' = t x.
    Itx = rec.integrate(rec.t.unsqueeze(0))[0, :, 0, :].sum(0).numpy()
    amp, w, ph, M = probe.amplitude.numpy(), probe.freq.numpy(), probe.phase.numpy(), cam.M.numpy()

    def rhs(t, y):
        u = (amp * np.sin(w * t + ph)).sum(-1)
        x = y[:n]
        return np.concatenate([A @ x + B @ (u + (0.2 * np.sin(2 * t) + 0.1) * M @ x), t * x])
    sol = solve_ivp(rhs, (0, S * 0.01), np.concatenate([x0.numpy(), np.zeros(n)]), method="DOP853", rtol=1e-13,
                    atol=1e-15)
    np.testing.assert_allclose(Itx, sol.y[n:, -1], rtol=0, atol=SIM_RTOL * np.abs(sol.y[n:, -1]).max())


def test_stage_times_are_the_recorded_and_the_iss_grid():
    A, B, probe, cam, x0 = _setup()
    tr = simulate(LinearSystem(A, B), x0, dt=0.01, n_samples=5, substeps=3, t0=0.7, probe=probe, record_stages=True)
    grid = stage_times(0.7, 0.01, 5, 3)
    assert grid.shape == (2 * 5 * 3 + 1,)
    np.testing.assert_allclose(grid.numpy(), 0.7 + 0.01 / 6 * np.arange(31), rtol=1e-15)
    recorded = np.unique(np.round(tr.stages.t.numpy().reshape(-1), 12))
    np.testing.assert_allclose(recorded, np.round(grid.numpy(), 12), rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="substeps"):
        stage_times(0.0, 0.01, 5, 0)


def test_rk4_step_quadrature_is_rk4_on_the_augmented_system_and_odeint_matches_expm():
    import scipy.linalg
    rng = np.random.default_rng(2)
    A = torch.tensor(rng.standard_normal((3, 3)) - 2 * np.eye(3))
    y = torch.tensor(rng.standard_normal(3))
    h = 0.05

    def fun(t, y):
        return A @ y

    def with_quad(t, y):
        return A @ y, torch.cat([torch.sin(t) * y, y * y])

    def augmented(t, yz):
        y = yz[:3]
        return torch.cat([A @ y, torch.sin(t) * y, y * y])
    t = torch.tensor(0.3, dtype=T)
    y1, dz = rk4_step(with_quad, t, y, h, quadrature=True)
    yz1 = rk4_step(augmented, t, torch.cat([y, torch.zeros(6, dtype=T)]), h)
    torch.testing.assert_close(torch.cat([y1, dz]), yz1, rtol=1e-15, atol=1e-17)
    torch.testing.assert_close(rk4_step(fun, t, y, h), y1, rtol=0, atol=0)
    grid = torch.linspace(0, 1, 11, dtype=T)
    Y = odeint_rk4(fun, y, grid, substeps=4)
    ref = np.stack([scipy.linalg.expm(A.numpy() * ti) @ y.numpy() for ti in grid.numpy()])
    np.testing.assert_allclose(Y.numpy(), ref, atol=1e-8)


# ------------------------------------------------------------------------------------- linear plants, step maps
class _GenericPlant:
    """A LinearSystem hidden behind a plain ``f``: simulate then takes its stage-by-stage loop."""

    def __init__(self, system):
        self.system, self.n, self.m, self.dtype, self.device = system, system.n, system.m, system.dtype, system.device

    def f(self, t, x, v):
        return self.system.f(t, x, v)


FIELDS = ("x", "u", "psi", "Ixx", "Ixu", "Ixpsi", "Ix", "Iu", "Ipsi")


@pytest.mark.parametrize("case", ["probe", "batched_plant_K", "fourier_record", "constant_noise", "paper_no_probe"])
def test_linear_step_maps_equal_the_stage_loop(case):
    """The time-parallel RK4 step maps of a LinearSystem against the stage-by-stage loop (values and gradients):
    the same arithmetic in another order, so equal to rounding; the loop itself is checked against solve_ivp."""
    from arrl_torch.signals import ConstantCamouflage, FourierCamouflage
    g = torch.Generator().manual_seed(3)
    n, m, S, sub, dt = 4, 2, 12, 3, 0.02
    A, B = random_stable_system(n, m, 1)
    A, B = torch.as_tensor(A, dtype=T), torch.as_tensor(B, dtype=T)
    x0 = torch.randn(n, generator=g, dtype=T)
    kw, coef = dict(probe=SumOfSines.random(m, n_sines=4, band=(1.0, 30.0), seed=2, batch_shape=(3,))), None
    if case == "batched_plant_K":
        A = A + 0.1 * torch.randn(2, 1, n, n, generator=g, dtype=T)
        kw["K"] = 0.3 * torch.randn(m, n, generator=g, dtype=T)
    elif case == "fourier_record":
        coef = torch.randn(2, 1, m, n, 5, generator=g, dtype=T).requires_grad_(True)
        kw.update(camouflage=FourierCamouflage(coef, 0.5, stage_times(0.0, dt, S, sub), t0=0.0, T_window=S * dt),
                  record_stages=True)
    elif case == "constant_noise":
        coef = torch.randn(m, n, generator=g, dtype=T).requires_grad_(True)
        kw.update(camouflage=ConstantCamouflage(coef, 0.5), process_noise=torch.randn(3, S * sub, n, generator=g,
                                                                                     dtype=T))
    elif case == "paper_no_probe":
        kw = dict(camouflage=paper_camouflage(n, m), K=0.2 * torch.ones(m, n, dtype=T))
    system = LinearSystem(A, B)
    fast = simulate(system, x0, dt=dt, n_samples=S, substeps=sub, **kw)
    loop = simulate(_GenericPlant(system), x0, dt=dt, n_samples=S, substeps=sub, **kw)
    for f in FIELDS:
        a, b = getattr(fast, f), getattr(loop, f)
        assert (a is None) == (b is None), f
        if a is not None:
            assert a.shape == b.shape, f
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-14 * float(b.abs().max()), msg=f)
    if kw.get("record_stages"):
        for f in ("t", "x", "u", "psi"):
            torch.testing.assert_close(getattr(fast.stages, f), getattr(loop.stages, f), rtol=1e-12, atol=1e-14)
    if coef is not None:
        ga, = torch.autograd.grad((fast.Ixx.sum() + fast.Ixpsi.sum()), coef, retain_graph=True)
        gb, = torch.autograd.grad((loop.Ixx.sum() + loop.Ixpsi.sum()), coef)
        torch.testing.assert_close(ga, gb, rtol=1e-10, atol=1e-13 * float(gb.abs().max()))


class _ListProbe:
    """A sum of sines behind a plain callable (no vectorised family): simulate evaluates it time by time."""

    def __init__(self, probe):
        self.probe = probe

    def __call__(self, t):
        return self.probe(t)


@pytest.mark.parametrize("case", ["paper_K", "generic_probe_record", "constant_noise", "fourier", "bare",
                                  "noise_only"])
def test_tiles_of_systems_and_samples_equal_the_stage_loop(case, monkeypatch):
    """Batch-free maps run in tiles of (samples x systems): with tiles far smaller than the run (uneven in both
    directions) every output equals the stage-by-stage loop to rounding (values and gradients)."""
    import importlib
    sim = importlib.import_module("arrl_torch.simulate")            # the module (the package exports the function)
    from arrl_torch.signals import ConstantCamouflage, FourierCamouflage
    monkeypatch.setattr(sim, "_TILE_SYSTEMS", 2)
    monkeypatch.setattr(sim, "_TILE_SYSTEM_SAMPLES", 6)
    monkeypatch.setattr(sim, "_SINE_TABLE", 4)
    g = torch.Generator().manual_seed(5)
    n, m, S, sub, dt = 4, 2, 11, 3, 0.02
    A, B = (torch.as_tensor(v, dtype=T) for v in random_stable_system(n, m, 2))
    x0 = torch.randn(5, n, generator=g, dtype=T)
    amp = torch.rand(5, m, 4, generator=g, dtype=T).requires_grad_(True)
    probe = SumOfSines(amp, 1.0 + 30 * torch.rand(5, m, 4, generator=g, dtype=T),
                       6 * torch.rand(5, m, 4, generator=g, dtype=T))
    kw, params = dict(probe=probe), [amp]
    if case == "paper_K":
        kw.update(camouflage=paper_camouflage(n, m), K=0.3 * torch.randn(m, n, generator=g, dtype=T))
    elif case == "generic_probe_record":
        kw.update(probe=_ListProbe(probe), camouflage=paper_camouflage(n, m), record_stages=True)
    elif case == "constant_noise":
        coef = torch.randn(m, n, generator=g, dtype=T).requires_grad_(True)
        kw.update(camouflage=ConstantCamouflage(coef, 0.5), K=0.2 * torch.ones(m, n, dtype=T),
                  process_noise=torch.randn(5, S * sub, n, generator=g, dtype=T))
        params.append(coef)
    elif case == "fourier":
        coef = torch.randn(m, n, 5, generator=g, dtype=T).requires_grad_(True)
        kw.update(camouflage=FourierCamouflage(coef, 0.5, stage_times(0.0, dt, S, sub), t0=0.0, T_window=S * dt),
                  record_stages=True)
        params.append(coef)
    elif case == "bare":
        kw, params = dict(K=0.2 * torch.ones(m, n, dtype=T)), []
    elif case == "noise_only":
        kw, params = dict(process_noise=torch.randn(S * sub, n, generator=g, dtype=T)), []
    system = LinearSystem(A, B)
    assert sim._shared_maps(system, kw.get("K"), kw.get("camouflage"))
    tiled = simulate(system, x0, dt=dt, n_samples=S, substeps=sub, **kw)
    loop = simulate(_GenericPlant(system), x0, dt=dt, n_samples=S, substeps=sub, **kw)
    for f in FIELDS:
        a, b = getattr(tiled, f), getattr(loop, f)
        assert (a is None) == (b is None), f
        if a is not None:
            assert a.shape == b.shape, f
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-13 * float(b.abs().max()), msg=f)
    if kw.get("record_stages"):
        for f in ("t", "x", "u", "psi"):
            torch.testing.assert_close(getattr(tiled.stages, f), getattr(loop.stages, f), rtol=1e-12, atol=1e-14)
    with torch.no_grad():                                      # the in-place (no autograd) form of the tiles
        plain = simulate(system, x0, dt=dt, n_samples=S, substeps=sub, **kw)
    for f in FIELDS:
        if getattr(plain, f) is not None:
            torch.testing.assert_close(getattr(plain, f), getattr(tiled, f), rtol=1e-13, atol=1e-15, msg=f)
    if params:
        loss = lambda tr: tr.Ixx.sum() + tr.Ixu.sum() + (0 if tr.Ixpsi is None else tr.Ixpsi.sum())  # noqa: E731
        ga = torch.autograd.grad(loss(tiled), params, retain_graph=True)   # a camouflage family shares its norm
        gb = torch.autograd.grad(loss(loop), params)
        for a, b in zip(ga, gb):
            torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12 * float(b.abs().max()))
