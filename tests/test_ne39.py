"""New England 39-bus grid through the generic flux-decay model: data conversion, equilibrium, network
solution, Jacobians, modes, coordinates, gains; and the generic model against KundurGrid."""
import pathlib

import numpy as np
import pytest
import torch

from arrl_torch.errors import CaseDataError, ShapeError
from arrl_torch.systems.grid import FluxDecayGrid
from arrl_torch.systems.kundur import KundurGrid
from arrl_torch.systems.powerflow import build_ybus, load_case, machine_params_system_base

control = pytest.importorskip("control")

# The brief's acceptance bound on ||f(x_eq, 0)||.
EQUILIBRIUM_TOL = 1e-9
# Two direct linear solves of the same network (reduced vs unreduced): rounding level.
NETWORK_ATOL = 1e-10
# Central differences, h = 1e-6: truncation ~h^2 |f'''|, rounding ~eps |f| / h with |f| up to KA / TA ~ 2e3.
FD_STEP = 1e-6
FD_RTOL = 1e-6
# A batched call against a loop of single calls: rounding only.
BATCH_ATOL = 1e-12
BATCH_RTOL = 1e-13
N, E = 10, 9                       # machines, exciters (machine 10 has none)


@pytest.fixture(scope="module")
def grid():
    return FluxDecayGrid("ne39")


def test_machine_data_converted_to_the_system_base():
    # datane.m: machine 1 on 1000 MVA, xd 1.0, x'd 0.31, xq 0.69, ra 0.0014, H 4.2 s; machine 10 H 50 s.
    macs = load_case("ne39")["machines"]
    p1, p10 = machine_params_system_base(macs[0], 100.0), machine_params_system_base(macs[9], 100.0)
    assert macs[0]["mva_base"] == 1000.0
    assert p1["xd"] == pytest.approx(0.1) and p1["xd_t"] == pytest.approx(0.031) and p1["xq"] == pytest.approx(0.069)
    assert p1["ra"] == pytest.approx(0.00014) and p1["H"] == pytest.approx(42.0) and p1["Td0_t"] == 10.2
    assert p10["H"] == pytest.approx(500.0) and p10["xd_t"] == pytest.approx(0.006)


def test_case_structure(grid):
    case = grid.case
    assert len(case["buses"]) == 39 and len(case["branches"]) == 46
    assert [e["machine"] for e in case["exciters"]] == list(range(1, 10))
    kas = [e["KA"] for e in case["exciters"]]
    assert kas == [5.0, 6.2, 5.0, 5.0, 40.0, 5.0, 40.0, 5.0, 40.0]
    assert "snl-pstess" in case["source"] and "/work" not in case["source"]
    types = {b["id"]: b["type"] for b in case["buses"]}
    assert types[39] == "slack" and all(types[k] == "pv" for k in range(30, 39)) and types[29] == "pq"
    assert (grid.n, grid.m, grid.n_machines, grid.exciter_machines) == (3 * N + E, E, N, list(range(E)))
    assert grid.ref == 9                                # the swing-bus machine is the default reference
    assert grid.areas is None
    assert grid.state_names[-1] == "Efd9" and "Efd10" not in grid.state_names


def test_equilibrium(grid):
    assert grid.x_eq.shape == (39,) and grid.x_eq.dtype == torch.float64
    assert torch.linalg.norm(grid.f(0.0, grid.x_eq, torch.zeros(E, dtype=torch.float64))) <= EQUILIBRIUM_TOL
    idx = [grid.pf.index(b) for b in grid.machine_buses]
    np.testing.assert_allclose(grid.algebraic(grid.x_eq)["Vt"].numpy(), grid.pf.vm[idx], atol=NETWORK_ATOL)
    np.testing.assert_allclose(grid.network_voltages(grid.x_eq), grid.pf.V, atol=NETWORK_ATOL)
    # Pm is the air-gap power: the power-flow output plus the armature loss Ra |I|^2.
    S = grid.pf.p_gen[idx] + 1j * grid.pf.q_gen[idx]
    loss = grid.params["ra"].numpy() * np.abs(S / grid.pf.vm[idx]) ** 2
    np.testing.assert_allclose(grid.params["Pm"].numpy(), grid.pf.p_gen[idx] + loss, rtol=1e-10)


def unreduced_solution(g, x):
    """Network + stator equations solved as one real linear system (no Kron reduction), N machines."""
    case, pf = g.case, g.pf
    Y = build_ybus(case)
    mac = [pf.index(b) for b in g.machine_buses]
    for k, b in enumerate(case["buses"]):
        Y[k, k] += complex(b["p_load"], -b["q_load"]) / pf.vm[k] ** 2
        if k not in mac:
            Y[k, k] -= complex(pf.p_gen[k], -pf.q_gen[k]) / pf.vm[k] ** 2
    nb, n_m = len(pf.V), g.n_machines
    p = {k: t.numpy() for k, t in g.params.items()}
    delta, Eq = x[0:n_m].numpy(), x[2 * n_m:3 * n_m].numpy()
    M = np.zeros((2 * nb + 2 * n_m, 2 * nb + 2 * n_m))
    rhs = np.zeros(2 * nb + 2 * n_m)
    M[:nb, :nb], M[:nb, nb:2 * nb] = Y.real, -Y.imag
    M[nb:2 * nb, :nb], M[nb:2 * nb, nb:2 * nb] = Y.imag, Y.real
    for i, k in enumerate(mac):
        s, c = np.sin(delta[i]), np.cos(delta[i])
        jd, jq = 2 * nb + i, 2 * nb + n_m + i
        M[k, jd], M[k, jq] = -s, -c                          # injection (Id + j Iq) e^{j(delta - pi/2)}
        M[nb + k, jd], M[nb + k, jq] = c, -s
        M[jd, k], M[jd, nb + k], M[jd, jd], M[jd, jq] = s, -c, p["ra"][i], -p["xq"][i]
        M[jq, k], M[jq, nb + k], M[jq, jq], M[jq, jd] = c, s, p["ra"][i], p["xd_t"][i]
        rhs[jq] = Eq[i]
    sol = np.linalg.solve(M, rhs)
    Id, Iq = sol[2 * nb:2 * nb + n_m], sol[2 * nb + n_m:]
    V = sol[:nb][mac] + 1j * sol[nb:2 * nb][mac]
    Vdq = V * np.exp(-1j * (delta - np.pi / 2))
    return dict(Id=Id, Iq=Iq, Vt=np.abs(V), Pe=Vdq.real * Id + Vdq.imag * Iq + p["ra"] * (Id ** 2 + Iq ** 2))


def test_reduced_network_matches_unreduced_solution(grid):
    gen = torch.Generator().manual_seed(1)
    x = grid.x_eq + torch.cat([0.2 * torch.randn(N, generator=gen, dtype=torch.float64), torch.zeros(N, dtype=torch.float64),
                               0.05 * torch.randn(N + E, generator=gen, dtype=torch.float64)])
    ref, alg = unreduced_solution(grid, x), grid.algebraic(x)
    for key in ("Id", "Iq", "Vt", "Pe"):
        np.testing.assert_allclose(alg[key].numpy(), ref[key], atol=NETWORK_ATOL, err_msg=key)


def test_autograd_jacobian_matches_central_differences(grid):
    A, B = grid.linearize()
    assert A.shape == (39, 39) and B.shape == (39, E)
    x0, v0 = grid.x_eq, torch.zeros(E, dtype=torch.float64)
    Ex, Ev = torch.eye(39, dtype=torch.float64) * FD_STEP, torch.eye(E, dtype=torch.float64) * FD_STEP
    A_fd = torch.stack([(grid.f(0, x0 + Ex[j], v0) - grid.f(0, x0 - Ex[j], v0)) / (2 * FD_STEP) for j in range(39)], 1)
    B_fd = torch.stack([(grid.f(0, x0, v0 + Ev[j]) - grid.f(0, x0, v0 - Ev[j])) / (2 * FD_STEP) for j in range(E)], 1)
    assert torch.all((A - A_fd).abs() <= FD_RTOL * A.abs().clamp(min=1.0))
    assert torch.all((B - B_fd).abs() <= FD_RTOL * B.abs().clamp(min=1.0))
    p = grid.params
    np.testing.assert_allclose(B[30:].numpy(), np.diag((p["KA"] / p["TA"]).numpy()), rtol=1e-12)
    assert torch.all(B[:30] == 0)
    # Machine 10 has a constant field voltage: its E'q row sees no exciter state.
    assert torch.all(A[29, 30:] == 0)


def test_gradcheck_f(grid):
    gen = torch.Generator().manual_seed(3)
    x = (grid.x_eq + 0.01 * torch.randn(2, 39, generator=gen, dtype=torch.float64)).requires_grad_()
    v = (0.01 * torch.randn(2, E, generator=gen, dtype=torch.float64)).requires_grad_()
    assert torch.autograd.gradcheck(lambda a, b: grid.f(0.0, a, b), (x, v))


def test_batched_equals_loop(grid):
    gen = torch.Generator().manual_seed(2)
    x = grid.x_eq + 0.05 * torch.randn(2, 3, 39, generator=gen, dtype=torch.float64)
    v = 0.05 * torch.randn(2, 3, E, generator=gen, dtype=torch.float64)
    out = grid.f(0.0, x, v)
    for i in range(2):
        for j in range(3):
            torch.testing.assert_close(out[i, j], grid.f(0.0, x[i, j], v[i, j]), atol=BATCH_ATOL, rtol=BATCH_RTOL)
    torch.testing.assert_close(grid.f(0.0, x, v[0, 0])[1, 2], grid.f(0.0, x[1, 2], v[0, 0]), atol=BATCH_ATOL,
                               rtol=BATCH_RTOL)


def test_shape_errors(grid):
    with pytest.raises(ShapeError, match=r"x: expected .*\(\*batch, 39\), got \(38,\)"):
        grid.f(0.0, torch.zeros(38, dtype=torch.float64))
    with pytest.raises(ShapeError, match=r"v: expected .*\(\*batch, 9\)"):
        grid.f(0.0, grid.x_eq, torch.zeros(10, dtype=torch.float64))
    with pytest.raises(CaseDataError, match="KundurGrid needs 4"):
        KundurGrid("ne39")


def test_modes_and_participation(grid):
    red = grid.reduced()
    modes = grid.modes(red.A, state_names=red.state_names)
    lam = np.linalg.eigvals(red.A.numpy())
    assert 2 * sum(1 for m in modes if m["freq_hz"] > 0) + sum(1 for m in modes if m["freq_hz"] == 0) == 38
    for m in modes:
        re, im = m["eigenvalue"]
        assert np.min(np.abs(lam - (re + 1j * im))) < 1e-6 * max(1.0, abs(re + 1j * im))
        assert sum(m["participation"].values()) == pytest.approx(1.0)
    em = [m for m in modes if m["kind"] != "other"]
    assert len(em) == N - 1                              # one swing mode per machine pair
    slow = min(em, key=lambda m: m["freq_hz"])
    # The slowest mode: machine 10 (the large equivalent machine at bus 39) against the New England machines.
    assert 0.5 < slow["freq_hz"] < 0.7 and slow["kind"] == "inter-area"
    assert slow["groups"][0] == [10] and len(slow["groups"][1]) >= 5
    assert any(m["kind"] == "local" for m in em)
    for m in em:                                        # groups partition the participating machines
        assert sorted(m["groups"][0] + m["groups"][1]) == sorted(m["machines"])
    # Open loop unstable (static exciters, no stabiliser); the common speed gives one zero eigenvalue.
    assert lam.real.max() > 0 and np.sum(np.abs(lam) < 1e-6) == 1


def test_relative_coordinates_and_weights(grid):
    red = grid.reduced()
    assert red.state_names[0] == "delta1-10" and red.state_names[9] == "omega1" and red.state_names[-1] == "Efd9"
    torch.testing.assert_close(red.T @ red.T_right, torch.eye(38, dtype=torch.float64))
    A, _ = grid.linearize()
    torch.testing.assert_close(red.A @ red.T, red.T @ A, atol=1e-9, rtol=0)
    w = dict(angle=100.0, speed=100.0, eq=1.0, efd=1.0)
    Q = grid.Q_diagonal(**w)
    expect = torch.cat([torch.full((19,), 100.0), torch.ones(19)]).double()
    torch.testing.assert_close(Q, torch.diag(expect))
    dx = torch.randn(39, dtype=torch.float64)
    z = grid.to_reduced(grid.x_eq + dx)
    torch.testing.assert_close(dx @ grid.Q_diagonal(**w, coords="full") @ dx, z @ Q @ z)
    d = dx[:N]
    Qp = grid.Q_paper(angle=2.0, speed=0.0, eq=0.0, efd=0.0)
    torch.testing.assert_close(z @ Qp @ z, 2.0 * sum((d[i] - d[j]) ** 2 for i in range(N) for j in range(i + 1, N)))


def test_stabilizing_gain_and_lqr(grid):
    red = grid.reduced()
    K0 = grid.stabilizing_gain()
    assert K0.shape == (E, 38)
    assert np.max(np.linalg.eigvals((red.A - red.B @ K0).numpy()).real) < -0.04
    Kf = grid.stabilizing_gain(coords="full").numpy()
    assert np.count_nonzero(Kf) == E and np.all(np.diag(Kf[:, N:N + E]) < 0)
    Q = grid.Q_diagonal(angle=100.0, speed=100.0)
    _, _, ev = control.lqr(red.A.numpy(), red.B.numpy(), Q.numpy(), 1e4 * np.eye(E))
    assert np.max(ev.real) < 0


def test_reduced_plant(grid):
    plant = grid.reduced_plant()
    assert (plant.n, plant.m) == (38, E)
    assert torch.linalg.norm(plant.f(0.0, torch.zeros(38, dtype=torch.float64))) <= EQUILIBRIUM_TOL
    A, B = plant.linearize()
    red = grid.reduced()
    torch.testing.assert_close(A, red.A, atol=1e-9, rtol=1e-12)
    torch.testing.assert_close(B, red.B, atol=1e-9, rtol=1e-12)


@pytest.mark.parametrize("case", ["d2asbeg", "ex12_6"])
def test_generic_grid_is_kundur_grid(case):
    """KundurGrid is the generic model with machine 1 as reference: same equilibrium, f, A, B, modes."""
    k, g = KundurGrid(case), FluxDecayGrid(case, ref=0)
    assert torch.equal(k.x_eq, g.x_eq)
    x = k.x_eq + 0.01 * torch.randn(3, 16, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    v = 0.01 * torch.ones(4, dtype=torch.float64)
    assert torch.equal(k.f(0.0, x, v), g.f(0.0, x, v))
    assert torch.equal(k.reduced().A, g.reduced().A) and torch.equal(k.reduced().B, g.reduced().B)
    assert [m["kind"] for m in k.modes()] == [m["kind"] for m in g.modes()]
    assert FluxDecayGrid(case).ref == [mc["bus"] for mc in k.case["machines"]].index(k.pf.bus_ids[k.pf.types.index("slack")])


def test_quick_routes_match_pandapower():
    """ne39.py --quick's cross-checks without pandapower: the SciPy power flow on the MATPOWER-format data agrees
    with pandapower on it (and with the package's flow), and case39's tables read from pandapower's file give
    the comparison that pandapower.networks.case39() gives."""
    pytest.importorskip("pandapower")
    import sys
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "experiments"))
    import ne39
    from arrl_torch.systems.grid import FluxDecayGrid
    g = FluxDecayGrid("ne39")
    ind, ref = ne39.scipy_flow_check(g.case, g.pf), ne39.pandapower_check(g.case, g.pf)
    assert ind["converged"] and ind["max_mismatch_pu"] < 1e-10
    assert ind["max_abs_dvm_pu"] < 1e-10 and ind["max_abs_dva_rad"] < 1e-10
    assert abs(ind["max_abs_dvm_pu"] - ref["max_abs_dvm_pu"]) < 1e-12
    assert abs(ind["max_abs_dva_rad"] - ref["max_abs_dva_rad"]) < 1e-12
    tables = ne39.case39_tables_json()
    assert tables is not None
    a, b = ne39.matpower_comparison(g.case, tables=tables), ne39.matpower_comparison(g.case)
    assert a["differences"] and len(a["differences"]) == len(b["differences"])
    for ra, rb in zip(a["differences"], b["differences"]):
        assert ra.keys() == rb.keys()
        for k in ra:
            if isinstance(ra[k], float):
                assert ra[k] == pytest.approx(rb[k], rel=1e-12, abs=1e-15), (ra, rb)
            else:
                assert ra[k] == rb[k], (ra, rb)
    assert {k: v for k, v in a.items() if k != "differences"} == {k: v for k, v in b.items() if k != "differences"}
