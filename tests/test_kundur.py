"""Flux-decay Kundur grid: equilibrium, network solution, Jacobians, modes, coordinates, gains."""
import numpy as np
import pytest
import torch

from arrl_torch.systems.kundur import STATE_NAMES, GridShapeError, KundurGrid
from arrl_torch.systems.powerflow import CASE_NAMES, build_ybus

control = pytest.importorskip("control")

# The brief's acceptance bound on ||f(x_eq, 0)||.
EQUILIBRIUM_TOL = 1e-9
# Two direct linear solves of the same network (reduced vs unreduced): rounding level.
NETWORK_ATOL = 1e-10
# Central differences, h = 1e-6: truncation ~h^2 |f'''|, rounding ~eps |f| / h, with |f| up to
# KA / TA ~ 2e4: a relative bound of 1e-6 on each entry (scaled by max(1, |entry|)).
FD_STEP = 1e-6
FD_RTOL = 1e-6
# A batched call against a loop of single calls: rounding only (batched BLAS paths differ).
BATCH_ATOL = 1e-12
BATCH_RTOL = 1e-13
# Sums of Jacobian rows that cancel analytically: rounding relative to the row's size.
ROW_SUM_RTOL = 1e-12

VARIANTS = [(c, s) for c in CASE_NAMES for s in ("exact", "xq_eq_xd")]


@pytest.fixture(scope="module")
def grids():
    return {v: KundurGrid.from_case(v[0], saliency=v[1]) for v in VARIANTS}


@pytest.mark.parametrize("variant", VARIANTS)
def test_equilibrium(grids, variant):
    g = grids[variant]
    assert g.x_eq.shape == (16,) and g.x_eq.dtype == torch.float64
    r = g.f(0.0, g.x_eq, torch.zeros(4, dtype=torch.float64))
    assert torch.linalg.norm(r) <= EQUILIBRIUM_TOL
    # The model at x_eq reproduces the power flow's terminal voltages and outputs.
    idx = [g.pf.index(b) for b in g.machine_buses]
    alg = g.algebraic(g.x_eq)
    np.testing.assert_allclose(alg["Vt"].numpy(), g.pf.vm[idx], atol=NETWORK_ATOL)
    Vbus = g.network_voltages(g.x_eq)
    np.testing.assert_allclose(Vbus, g.pf.V, atol=NETWORK_ATOL)


def unreduced_solution(g, x):
    """Solve the full network + stator equations as one real linear system (no Kron reduction).

    Unknowns: real and imaginary bus voltages and the machines' Id, Iq. Loads and the
    machine-less generation are constant admittances at their power-flow voltage.
    """
    case, pf = g.case, g.pf
    Y = build_ybus(case)
    mac = [pf.index(b) for b in g.machine_buses]
    for k, b in enumerate(case["buses"]):
        Y[k, k] += complex(b["p_load"], -b["q_load"]) / pf.vm[k] ** 2
        if k not in mac:
            Y[k, k] -= complex(pf.p_gen[k], -pf.q_gen[k]) / pf.vm[k] ** 2
    nb = len(pf.V)
    p = {k: t.numpy() for k, t in g.params.items()}
    delta, Eq = x[0:4].numpy(), x[8:12].numpy()
    N = 2 * nb + 8
    M = np.zeros((N, N))
    rhs = np.zeros(N)
    # Network rows: Re/Im of (Y V - I_inj) = 0, V = Vr + j Vi.
    M[:nb, :nb], M[:nb, nb:2 * nb] = Y.real, -Y.imag
    M[nb:2 * nb, :nb], M[nb:2 * nb, nb:2 * nb] = Y.imag, Y.real
    for i, k in enumerate(mac):
        # I_inj = (Id + j Iq) e^{j(delta - pi/2)} = (Id + j Iq)(sin d - j cos d)
        s, c = np.sin(delta[i]), np.cos(delta[i])
        jd, jq = 2 * nb + i, 2 * nb + 4 + i
        M[k, jd], M[k, jq] = -s, -c
        M[nb + k, jd], M[nb + k, jq] = c, -s
        # Vd = Vr sin d - Vi cos d, Vq = Vr cos d + Vi sin d
        r1, r2 = 2 * nb + i, 2 * nb + 4 + i
        M[r1, k], M[r1, nb + k] = s, -c                      # Vd + Ra Id - Xq Iq = 0
        M[r1, jd], M[r1, jq] = p["ra"][i], -p["xq"][i]
        M[r2, k], M[r2, nb + k] = c, s                       # Vq + Ra Iq + Xd' Id = Eq
        M[r2, jq], M[r2, jd] = p["ra"][i], p["xd_t"][i]
        rhs[r2] = Eq[i]
    sol = np.linalg.solve(M, rhs)
    Id, Iq = sol[2 * nb:2 * nb + 4], sol[2 * nb + 4:]
    V = sol[:nb][mac] + 1j * sol[nb:2 * nb][mac]
    Vdq = V * np.exp(-1j * (delta - np.pi / 2))
    Pe = Vdq.real * Id + Vdq.imag * Iq + p["ra"] * (Id ** 2 + Iq ** 2)
    return dict(Id=Id, Iq=Iq, Vt=np.abs(V), Pe=Pe)


@pytest.mark.parametrize("variant", VARIANTS)
def test_reduced_network_matches_unreduced_solution(grids, variant):
    g = grids[variant]
    gen = torch.Generator().manual_seed(1)
    x = g.x_eq + torch.cat([0.3 * torch.randn(4, generator=gen, dtype=torch.float64),
                            torch.zeros(4, dtype=torch.float64),
                            0.1 * torch.randn(8, generator=gen, dtype=torch.float64)])
    ref = unreduced_solution(g, x)
    alg = g.algebraic(x)
    for key in ("Id", "Iq", "Vt", "Pe"):
        np.testing.assert_allclose(alg[key].numpy(), ref[key], atol=NETWORK_ATOL, err_msg=key)


@pytest.mark.parametrize("variant", VARIANTS)
def test_autograd_jacobian_matches_central_differences(grids, variant):
    g = grids[variant]
    A, B = g.linearize()
    assert A.shape == (16, 16) and B.shape == (16, 4)
    x0, v0 = g.x_eq, torch.zeros(4, dtype=torch.float64)
    E = torch.eye(16, dtype=torch.float64) * FD_STEP
    A_fd = torch.stack([(g.f(0, x0 + E[j], v0) - g.f(0, x0 - E[j], v0)) / (2 * FD_STEP)
                        for j in range(16)], dim=1)
    Ev = torch.eye(4, dtype=torch.float64) * FD_STEP
    B_fd = torch.stack([(g.f(0, x0, v0 + Ev[j]) - g.f(0, x0, v0 - Ev[j])) / (2 * FD_STEP)
                        for j in range(4)], dim=1)
    assert torch.all((A - A_fd).abs() <= FD_RTOL * A.abs().clamp(min=1.0))
    assert torch.all((B - B_fd).abs() <= FD_RTOL * B.abs().clamp(min=1.0))
    # B is KA / TA on each machine's Efd row: the input enters only the exciter.
    p = g.params
    np.testing.assert_allclose(B[12:].numpy(), np.diag((p["KA"] / p["TA"]).numpy()), rtol=1e-12)
    assert torch.all(B[:12] == 0)


def test_gradcheck_f():
    g = KundurGrid.from_case("d2asbeg")
    x = (g.x_eq + 0.01 * torch.randn(2, 16, dtype=torch.float64)).requires_grad_()
    v = (0.01 * torch.randn(2, 4, dtype=torch.float64)).requires_grad_()
    assert torch.autograd.gradcheck(lambda a, b: g.f(0.0, a, b), (x, v))


def test_batched_equals_loop(grids):
    g = grids[("d2asbeg", "exact")]
    gen = torch.Generator().manual_seed(2)
    x = g.x_eq + 0.05 * torch.randn(3, 5, 16, generator=gen, dtype=torch.float64)
    v = 0.05 * torch.randn(3, 5, 4, generator=gen, dtype=torch.float64)
    out = g.f(0.0, x, v)
    assert out.shape == (3, 5, 16)
    for i in range(3):
        for j in range(5):
            torch.testing.assert_close(out[i, j], g.f(0.0, x[i, j], v[i, j]), atol=BATCH_ATOL, rtol=BATCH_RTOL)
    # v broadcast over a batch of states; f_dev is f on deviations.
    out_b = g.f(0.0, x, v[0, 0])
    torch.testing.assert_close(out_b[1, 2], g.f(0.0, x[1, 2], v[0, 0]), atol=BATCH_ATOL, rtol=BATCH_RTOL)
    torch.testing.assert_close(g.f_dev(0.0, x - g.x_eq, v), out, atol=BATCH_ATOL, rtol=BATCH_RTOL)


def test_shape_errors(grids):
    g = grids[("d2asbeg", "exact")]
    with pytest.raises(GridShapeError, match=r"x: expected .*\(\*batch, 16\), got \(15,\)"):
        g.f(0.0, torch.zeros(15, dtype=torch.float64))
    with pytest.raises(GridShapeError, match=r"v: expected"):
        g.f(0.0, g.x_eq, torch.zeros(3, dtype=torch.float64))
    with pytest.raises(ValueError, match="saliency"):
        KundurGrid.from_case("d2asbeg", saliency="two-axis")


@pytest.mark.parametrize("variant", VARIANTS)
def test_modes_and_open_loop_instability(grids, variant):
    g = grids[variant]
    A, _ = g.linearize()
    modes = g.modes()
    lam = np.linalg.eigvals(A.numpy())
    # One entry per real eigenvalue or conjugate pair, eigenvalues as numpy computes them.
    n_pairs = sum(1 for md in modes if md["freq_hz"] > 0)
    assert 2 * n_pairs + sum(1 for md in modes if md["freq_hz"] == 0) == 16
    for md in modes:
        re, im = md["eigenvalue"]
        assert np.min(np.abs(lam - (re + 1j * im))) < 1e-6 * max(1, abs(re + 1j * im))
        assert sum(md["participation"].values()) == pytest.approx(1.0)
    inter = [md for md in modes if md["kind"] == "inter-area"]
    local = [md for md in modes if md["kind"] == "local"]
    assert len(inter) == 1 and len(local) == 2
    assert 0.55 < inter[0]["freq_hz"] < 0.65
    # The inter-area speed shape: area 1 (machines 1, 2) against area 2 (machines 3, 4).
    ang = np.array([a for _, a in inter[0]["speed_shape"]])
    cos = np.cos(np.deg2rad(ang - ang[0]))
    assert cos[1] > 0.5 and cos[2] < -0.5 and cos[3] < -0.5
    # High-gain static exciters, no stabiliser: the inter-area mode is unstable.
    assert inter[0]["damping_ratio"] < 0
    # Absolute angles with D = 0: a double zero eigenvalue (common angle and common speed).
    assert np.sum(np.abs(lam) < 1e-6) == 2


@pytest.mark.parametrize("variant", VARIANTS)
def test_relative_coordinates_remove_the_angle_zero(grids, variant):
    g = grids[variant]
    A, B = g.linearize()
    red = g.reduced()
    T, Tr = red.T, red.T_right
    torch.testing.assert_close(T @ Tr, torch.eye(15, dtype=torch.float64))
    ones_delta = torch.cat([torch.ones(4), torch.zeros(12)]).double()
    # The null space of T (common angle) is mapped to zero: rows of A sum to zero over the angles.
    assert torch.all((A @ ones_delta).abs() <= ROW_SUM_RTOL * A.abs().sum(dim=1).clamp(min=1.0))
    torch.testing.assert_close(red.A @ T, T @ A, atol=1e-9, rtol=0)   # z' = A_red z exactly
    lam = np.sort_complex(np.linalg.eigvals(A.numpy()))
    lam_red = np.linalg.eigvals(red.A.numpy())
    assert np.sum(np.abs(lam_red) < 1e-6) == 1            # the common speed (D = 0) remains
    for l in lam_red:
        assert np.min(np.abs(lam - l)) < 1e-6 * max(1.0, abs(l))
    # Round trip of the state maps.
    z = torch.randn(7, 15, dtype=torch.float64)
    torch.testing.assert_close(g.to_reduced(g.from_reduced(z)), z)


def test_Q_paper_is_angle_differences_plus_energy(grids):
    g = grids[("d2asbeg", "exact")]
    w = dict(angle=3.0, speed=2.0, eq=5.0, efd=0.5)
    Q = g.Q_paper(**w)
    assert Q.shape == (15, 15)
    dx = torch.randn(16, dtype=torch.float64)
    z = g.to_reduced(g.x_eq + dx)
    d = dx[:4]
    expect = (w["angle"] * sum((d[i] - d[j]) ** 2 for i in range(4) for j in range(i + 1, 4))
              + w["speed"] * dx[4:8].square().sum() + w["eq"] * dx[8:12].square().sum()
              + w["efd"] * dx[12:].square().sum())
    torch.testing.assert_close(z @ Q @ z, expect)
    Qf = g.Q_paper(**w, coords="full")
    torch.testing.assert_close(dx @ Qf @ dx, expect)
    assert np.linalg.eigvalsh(Q.numpy()).min() > 0


@pytest.mark.parametrize("variant", VARIANTS)
def test_lqr_well_posed_in_relative_coordinates(grids, variant):
    g = grids[variant]
    red = g.reduced()
    K, _, E = control.lqr(red.A.numpy(), red.B.numpy(), g.Q_paper().numpy(), np.eye(4))
    assert np.max(E.real) < 0


@pytest.mark.parametrize("variant", VARIANTS)
def test_stabilizing_gain_is_hurwitz(grids, variant):
    g = grids[variant]
    red = g.reduced()
    K0 = g.stabilizing_gain()
    assert K0.shape == (4, 15)
    assert np.max(np.linalg.eigvals(red.A.numpy()).real) > 0          # open loop unstable
    lam = np.linalg.eigvals((red.A - red.B @ K0).numpy())
    assert np.max(lam.real) < -0.5                                     # K_STAB = 20: margin
    # Decentralised: machine i's input uses only its own speed.
    Kf = g.stabilizing_gain(coords="full").numpy()
    assert np.count_nonzero(Kf) == 4 and np.all(np.diag(Kf[:, 4:8]) < 0)


def test_stabilizing_gain_settles_the_nonlinear_grid(grids):
    g = grids[("d2asbeg", "exact")]
    K0 = g.stabilizing_gain()
    x = g.x_eq.clone()
    x[2] += 0.05                                   # 2.9 degree kick of machine 3
    dt, steps = 0.01, 1000

    def rhs(xx):
        return g.f(0.0, xx, -(g.to_reduced(xx) @ K0.T))

    with torch.no_grad():
        for _ in range(steps):
            k1 = rhs(x)
            k2 = rhs(x + 0.5 * dt * k1)
            k3 = rhs(x + 0.5 * dt * k2)
            k4 = rhs(x + dt * k3)
            x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    z = g.to_reduced(x)
    assert z[:3].abs().max() < 1e-3 and z[3:7].abs().max() < 1e-3


def test_state_names():
    assert STATE_NAMES[:2] == ["delta1", "delta2"] and STATE_NAMES[4] == "omega1"
    assert STATE_NAMES[8] == "Eq1" and STATE_NAMES[15] == "Efd4"


def test_reduced_plant_is_the_grid_in_relative_coordinates(grids):
    g = grids[("ex12_6", "exact")]
    plant = g.reduced_plant()
    assert (plant.n, plant.m) == (15, 4)
    assert torch.linalg.norm(plant.f(0.0, torch.zeros(15, dtype=torch.float64))) <= EQUILIBRIUM_TOL
    red = g.reduced()
    A, B = plant.linearize()
    torch.testing.assert_close(A, red.A, atol=1e-9, rtol=1e-12)
    torch.testing.assert_close(B, red.B, atol=1e-9, rtol=1e-12)
    # Same trajectory as the absolute model (Euler steps are enough to compare the two maps).
    x = g.x_eq + 0.02 * torch.randn(16, dtype=torch.float64)
    z = g.to_reduced(x)
    v = 0.01 * torch.ones(4, dtype=torch.float64)
    for _ in range(50):
        x = x + 1e-3 * g.f(0.0, x, v)
        z = z + 1e-3 * plant.f(0.0, z, v)
    torch.testing.assert_close(g.to_reduced(x), z, atol=1e-10, rtol=0)


@pytest.mark.parametrize("case,saliency", [("d2asbeg", "exact"), ("d2asbeg", "xq_eq_xd"), ("ex12_6", "exact"),
                                           ("ne39", "exact")])
def test_linearize_equals_jacrev_bit_for_bit(case, saliency):
    """linearize() computes what torch.func.jacrev computes (without its torch._dynamo import), bit for bit:
    the Kundur study's designs depend on A at rounding level."""
    from arrl_torch.systems.grid import FluxDecayGrid
    g = FluxDecayGrid(case, saliency=saliency)
    A, B = g.linearize()
    v0 = torch.zeros(g.m, dtype=torch.float64)
    A_ref, B_ref = torch.func.jacrev(lambda xx, vv: g.f(0.0, xx, vv), argnums=(0, 1))(g.x_eq, v0)
    assert torch.equal(A, A_ref) and torch.equal(B, B_ref)
    plant = g.reduced_plant()
    Az, Bz = plant.linearize()
    z0 = torch.zeros(plant.n, dtype=torch.float64)
    Az_ref, Bz_ref = torch.func.jacrev(lambda zz, vv: plant.f(0.0, zz, vv), argnums=(0, 1))(z0, v0)
    assert torch.equal(Az, Az_ref) and torch.equal(Bz, Bz_ref)
    assert not A.requires_grad and not Az.requires_grad
