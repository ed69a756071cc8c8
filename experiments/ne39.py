"""New England 39-bus, 10-machine grid study: power flow, modes, learning, camouflage, covert attack, design.

Usage::

    python experiments/ne39.py --out results/ne39 [--quick] [--seed S] [--threads T] [--resume] [--report-only]

Plant: PST's ``datane`` case through the same flux-decay grid model as the Kundur study
(:class:`arrl_torch.systems.grid.FluxDecayGrid`): ten one-axis machines with exact saliency, static
exciters on machines 1-9 (machine 10, bus 39, has a constant field voltage), constant-impedance loads,
Kron reduction. Coordinates ``z`` (38): angles relative to machine 10 (9), speeds (10), E'q (10), Efd
(9); inputs: the nine AVR references. ``Q = diag(100 angles, 100 speeds, 1 E'q, 1 Efd)``, ``R = 1e4 I``;
``n(n+1)/2 + nm = 1,083`` unknowns. ``K0``: each unit's speed stabiliser (Kundur's ``K_STAB = 20``).

(a) Linearised model: Algorithm 1 and the reduced ARRL (camouflage ``F(t) = f(t) 0.3 K0``, the paper's
    ``f``) from one batched exploration; covert attack on both designs with the residual detector.
(b) The nonlinear grid explored the same way, a sweep of probe amplitudes with antithetic pairs.
(c) Camouflage designed by gradient (arrl_torch.design) on the linearised model in normalised coordinates.
(d) The paper's, the best constant and (full run) the optimised Fourier camouflage designed the same way, run on the
    nonlinear grid (arrl_torch.design.nonlinear.assess_nonlinear): reduced-ARRL gain error with antithetic probes,
    the eavesdropper's error, detection of its covert attack, the ISS ratio on the nonlinear trajectories.

Writes ``results.json``, ``report.md`` and the figures into ``--out`` (an :class:`arrl_torch.sweep.RunFolder`:
``INCOMPLETE`` while running, ``COMPLETE`` with provenance at the end; the finished parts (a)-(d) are kept
there until the run completes, for ``--resume``); prints one PASS or FAIL line and exits 1 when an acceptance
check fails. Theory: docs/theory.md, sections 6-9 and 12; the case and its choices: docs/ne39.md.
"""
from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import sys
import time

import numpy as np
import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from _common import (Progress, atomic_path, check, design_detectors, finish, make_parser, provenance, rel_fro,  # noqa: E402
                     keep_freed_memory, set_threads, to_jsonable, write_json)
from _intervals import add_rows, pick  # noqa: E402
from kundur import fit_power_law, scaled_probe  # noqa: E402
import _ne39_plots as plots  # noqa: E402
from _lqr_ref import lqr_gain, reference_name  # noqa: E402

from arrl_torch import (ArrlError, AttackSignal, LinearSystem, ScalarCamouflage, SumOfSines, identify_ls,  # noqa: E402
                        interval_data, learn, lqr, paper_gamma, simulate,
                        simulate_covert_attack)
from arrl_torch.design import ConstantCamouflage, DesignProblem, FourierCamouflage, assess_design, optimize  # noqa: E402
from arrl_torch.linalg import sym_pairs  # noqa: E402
from arrl_torch.metrics import attacker_id_error, hidden_energy, residual_energy  # noqa: E402
from arrl_torch.signals import paper_f  # noqa: E402
from arrl_torch.sweep import RunFolder  # noqa: E402
from arrl_torch.systems.grid import FluxDecayGrid  # noqa: E402

DT = 0.01
Q_WEIGHTS = dict(angle=100.0, speed=100.0, eq=1.0, efd=1.0)
R_SCALE = 1e4
K_STAB = 20.0
CAMOUFLAGE_C = 0.3            # F(t) = f(t) * 0.3 K0: the PSS gain moves within 0.87..1.13 of K_STAB (stable)
PAPER_F_SUP = paper_gamma()  # sup |f(t)| of the paper's scalar camouflage factor
# Acceptance bounds (the study's own checks).
PF_TOL, PANDAPOWER_ATOL, EQ_TOL, FD_RTOL, LEMMA1_RATIO = 1e-10, 1e-8, 1e-9, 1e-6, 1e-10
GAIN_TOL = {False: 1e-6, True: 5e-2}      # full run: the brief's bound; --quick: 2 RK4 substeps (smoke test)


def parse_args(argv=None):
    p = make_parser(__doc__.splitlines()[0], default_out="results/ne39")
    p.add_argument("--resume", action="store_true", help="reuse the parts an interrupted run saved in --out")
    p.add_argument("--report-only", action="store_true", help="rewrite report.md from --out/results.json")
    p.add_argument("--attack-amplitude", type=float, default=0.01, help="covert attack amplitude, pu (default 0.01)")
    p.add_argument("--noise-level", type=float, default=1e-3, help="detector noise std relative to each state's RMS")
    p.add_argument("--false-alarm", type=float, default=1e-2, help="false-alarm probability per run and test")
    return p.parse_args(argv)


def config_for(args) -> dict:
    q = bool(args.quick)
    # 0.01 s intervals; the rank of [Ixx Ixu] is bounded by the time-bandwidth product 2 w_max T / pi of the
    # data (3,820 at 100 rad/s, 60 s; 2,546 at 40 s) against 1,083 unknowns; longer data condition better.
    T = 40.0 if q else 60.0
    return dict(seed=args.seed, quick=q, threads=args.threads, dt=DT, T_arrl=T, T_nominal=T, T_attack=T + (2.0 if q else 5.0),
                T_end=T + (7.0 if q else 15.0), Q_weights=Q_WEIGHTS, R_scale=R_SCALE, K_stab=K_STAB,
                probe=dict(n_sines=40, band_rad_s=[1.0, 100.0], amplitude=1e-3, x0="amplitude * N(0, I), seed + 5"),
                camouflage=dict(f="-0.3 (sin t + cos t + 0.02)", M=f"{CAMOUFLAGE_C} * K0"),
                substeps_linear=2 if q else 20, substeps_check=None if q else 10, substeps_nonlinear=5,
                # --quick: (a) learns from 0.02 s intervals (pairs of the 0.01 s samples, 2,000 rows for 1,083
                # unknowns): half the rows of the least-squares QR, the same exploration (30 s of 0.02 s or 0.01 s
                # intervals and 40 s at 1 substep gave a ConditioningError); the attack study keeps 0.01 s.
                learn_samples_per_interval=2 if q else 1,
                T_nonlinear=40.0, feedback_substeps=2, nonlinear_amplitudes=None if q else [1e-6, 1e-5, 1e-4, 3e-4],
                attack=dict(kind="sines", amplitude=args.attack_amplitude, n_sines=5, band_rad_s=[0.5, 5.0],
                            seed=args.seed + 1),
                noise_level=args.noise_level, false_alarm=args.false_alarm, n_calibration_runs=20 if q else 200,
                lqr_reference=reference_name(q),   # --quick: control.lqr's SciPy route (the same K, bit for bit)
                n_test_runs=20 if q else 200,
                design=None if q else dict(T=40.0, steps=3, substeps=1, substeps_eval=5, harmonics=3, identifier_steps=10,
                                           attack_steps=500, assess=["none", "paper f(t) 0.3 K0", "best constant",
                                                                     "optimised Fourier"]))


RESUMED: list = []
TIMINGS: dict = {}      # wall seconds of each cached part (of the run that computed it)


def cached(out, name, resume, fn):
    """``fn()``, saved in ``out`` (atomically) until the run completes; with ``--resume`` the result an earlier
    (interrupted) run saved is loaded instead (``out`` of None: no saving, the --quick run)."""
    path = None if out is None else out / f".part_{name}.pt"
    if resume and path is not None and path.exists():
        RESUMED.append(name)
        val, TIMINGS[name] = torch.load(path, weights_only=False)
        return val
    t0 = time.perf_counter()
    val = fn()
    TIMINGS[name] = time.perf_counter() - t0
    if path is not None:
        with atomic_path(path) as tmp:
            torch.save((val, TIMINGS[name]), tmp)
    return val


# ----------------------------------------------------------------------------------------------- learning helpers
def normalised(data, s):
    """Interval data of the normalised state ``s * z`` (``s : (n,)``): every block scaled accordingly."""
    a, b = sym_pairs(data.n)
    q = s[a] * s[b]
    sc = lambda z: None if z is None else z * s[:, None]  # noqa: E731
    return dataclasses.replace(data, dxx=data.dxx * q, Ixx=data.Ixx * q, Ixu=sc(data.Ixu), Ixpsi=sc(data.Ixpsi),
                               dx=data.dx * s, Ix=data.Ix * s)


def learn_n(data, s, Q, R, K0, algorithm):
    """``learn`` on the normalised data (states divided by their exploration RMS, what a user would do:
    the raw iteration matrix has cond > 1e11 and is refused); returns the result and ``K`` in ``z``."""
    res = learn(normalised(data, s), Q / s[:, None] / s[None, :], R, K0 / s, algorithm=algorithm, tol=1e-12)
    return res, res.K * s


def learn_or_error(*a):
    try:
        return learn_n(*a)
    except ArrlError as exc:
        return exc, None


def explore(plant, s, cfg, amplitudes, substeps, designs=2, T=None):
    """One batched exploration from the equilibrium around ``K0``: batch ``(designs, n_amp)``, design 0 without
    camouflage (Algorithm 1), design 1 with ``F(t) = f(t) M`` (ARRL)."""
    M = torch.stack([torch.zeros_like(s["M"]), s["M"]])[:designs].unsqueeze(1)
    # A random initial state (scaled like the probe, sign-flipped with it in an antithetic pair) excites the
    # weakly controllable directions (machine 10's E'q): from the equilibrium the data are ill-conditioned.
    x0 = torch.as_tensor(amplitudes, dtype=s["A"].dtype)[:, None] * s["x0_unit"]
    x0 = x0.expand(designs, *x0.shape)
    traj = simulate(plant, x0, dt=cfg["dt"], n_samples=int(round((T or cfg["T_arrl"]) / cfg["dt"])), substeps=substeps,
                    probe=scaled_probe(s["probe_unit"], amplitudes), camouflage=ScalarCamouflage(paper_f, M),
                    K=s["K0"], gamma=s["gamma"])
    return traj, interval_data(traj)


# ----------------------------------------------------------------------------------------------- set-up
def build(cfg):
    grid = FluxDecayGrid("ne39")
    red = grid.reduced()
    A, B = red.A, red.B
    Q = grid.Q_diagonal(**cfg["Q_weights"])
    R = cfg["R_scale"] * torch.eye(grid.m, dtype=A.dtype)
    K0 = grid.stabilizing_gain(k_stab=cfg["K_stab"])
    K_ctrl = torch.as_tensor(lqr_gain(A, B, Q, R, scipy=cfg["quick"]), dtype=A.dtype)
    pr = cfg["probe"]
    probe_unit = SumOfSines.random(grid.m, n_sines=pr["n_sines"], band=tuple(pr["band_rad_s"]), amplitude=1.0,
                                   seed=cfg["seed"])
    M = CAMOUFLAGE_C * K0
    x0_unit = torch.randn(red.A.shape[0], generator=torch.Generator().manual_seed(cfg["seed"] + 5), dtype=A.dtype)
    return dict(x0_unit=x0_unit, grid=grid, red=red, A=A, B=B, Q=Q, R=R, K0=K0, K_model=K_ctrl, K_torch=lqr(A, B, Q, R).K,
                probe_unit=probe_unit, M=M, gamma=PAPER_F_SUP * float(torch.linalg.matrix_norm(M, ord=2)),
                names=red.state_names)


def q_limit_check(case, pf) -> dict:
    """The generators' reactive output of the solved flow against the table's limits (the flow ignores them):
    the smallest margin to a limit, in pu, and the buses where a limit would bind."""
    lim = {b["id"]: (b["q_min"], b["q_max"]) for b in case["buses"] if "q_max" in b}
    rows = [(k, q, *lim[k]) for k, t, q in zip(pf["bus"], pf["type"], pf["q_gen"]) if k in lim and t != "pq"]
    margin = min(min(q - lo, hi - q) for _, q, lo, hi in rows)
    return dict(q_limits_enforced=False, smallest_margin_pu=float(margin),
                binding=[k for k, q, lo, hi in rows if not lo <= q <= hi])


CASE39_TABLES = ("bus", "load", "shunt", "gen", "ext_grid")


def case39_tables_pandapower() -> dict | None:
    """MATPOWER's case39 as pandapower ships it (``pandapower.networks.case39()``): the tables of
    :data:`CASE39_TABLES`, each ``(index, list of row dicts)``; None without pandapower."""
    try:
        import pandapower.networks as pn
    except ImportError:
        return None
    net = pn.case39()
    return {k: ([int(i) for i in getattr(net, k).index], getattr(net, k).to_dict("records")) for k in CASE39_TABLES}


def case39_tables_json() -> dict | None:
    """The same tables read from the file ``pandapower.networks.case39()`` loads (pandapower's JSON: one
    DataFrame per table, orient "split"), without importing pandapower (about 1.5 s of CPU with the network it
    builds); None when the package or the file is not there or its format is not that one (the caller then
    uses :func:`case39_tables_pandapower`). tests/test_ne39.py checks the two give the same comparison."""
    import importlib.util
    spec = importlib.util.find_spec("pandapower")
    if spec is None or not spec.submodule_search_locations:
        return None
    path = pathlib.Path(list(spec.submodule_search_locations)[0]) / "networks" / "power_system_test_case_jsons" / "case39.json"
    try:
        obj = json.loads(path.read_text())["_object"]
        out = {}
        for k in CASE39_TABLES:
            if obj[k].get("orient") != "split":
                return None
            t = json.loads(obj[k]["_object"])
            out[k] = ([int(i) for i in t["index"]], [dict(zip(t["columns"], row)) for row in t["data"]])
        return out
    except (OSError, KeyError, TypeError, ValueError):
        return None


def matpower_comparison(case, tol=1e-3, *, tables=None):
    """Where the case table differs from MATPOWER's case39 as pandapower ships it
    (``pandapower.networks.case39()``): loads (net of bus 29's injection), bus shunts, bus types and PV
    set-points, per bus, in pu on 100 MVA; None without pandapower. ``tables``: the case39 tables
    (:func:`case39_tables_json`, the --quick route), default :func:`case39_tables_pandapower`."""
    tables = case39_tables_pandapower() if tables is None else tables
    if tables is None:
        return None
    base = case["base_mva"]
    name = {i: int(row["name"]) for i, row in zip(*tables["bus"])}     # pandapower index -> bus number
    mp = {b: {"p_load": 0.0, "q_load": 0.0, "b_shunt": 0.0, "type": "pq", "vm": None} for b in name.values()}
    for ld in tables["load"][1]:
        mp[name[int(ld["bus"])]]["p_load"] += ld["p_mw"] / base
        mp[name[int(ld["bus"])]]["q_load"] += ld["q_mvar"] / base
    for sh in tables["shunt"][1]:
        mp[name[int(sh["bus"])]]["b_shunt"] -= sh["q_mvar"] / base         # pandapower: q_mvar > 0 absorbs
    for g_ in tables["gen"][1]:
        mp[name[int(g_["bus"])]].update(type="pv", vm=float(g_["vm_pu"]))
    for eg in tables["ext_grid"][1]:
        mp[name[int(eg["bus"])]].update(type="slack", vm=float(eg["vm_pu"]))
    rows = []
    for b in case["buses"]:
        m, k = mp[b["id"]], b["id"]
        q_net = b["q_load"] - (b["q_gen"] if b["type"] == "pq" else 0.0)   # bus 29: the table's Qg as an injection
        for item, ours, theirs in (("P load", b["p_load"], m["p_load"]), ("Q load (net)", q_net, m["q_load"]),
                                   ("shunt susceptance", b["b_shunt"], m["b_shunt"])):
            if abs(ours - theirs) > tol:
                ratio = ours / theirs if abs(theirs) > 1e-12 and abs(ours) > 1e-12 else None
                rows.append(dict(bus=k, item=item, datane=ours, matpower=theirs, ratio=ratio))
        if b["type"] != m["type"] or (b["type"] != "pq" and m["vm"] is not None and abs(b["vm"] - m["vm"]) > 1e-4):
            rows.append(dict(bus=k, item="type / |V| set-point", datane=f"{b['type']} {b['vm']:g}",
                             matpower=f"{m['type']} {m['vm']:g}" if m["vm"] is not None else m["type"], ratio=None))
    return dict(reference="pandapower.networks.case39()", tolerance_pu=tol, differences=rows,
                bus29=dict(datane_type=next(b.get("pst_type", b["type"]) for b in case["buses"] if b["id"] == 29),
                           treated_as="pq with the table's Qg as a constant injection"),
                q_limits=bool(case["power_flow_options"]["q_limits"]))


def power_flow_summary(grid, quick: bool = False):
    """The solved flow, its recomputed mismatch and the cross-check against an independent solver: pandapower
    (full run) or, with ``quick``, :func:`scipy_flow_check` (the same data, SciPy's root finder, no pandapower
    import: about 1 s of CPU less)."""
    pf = grid.pf
    S = pf.V * np.conj(pf.Ybus @ pf.V)
    spec = np.array([complex(b.get("p_gen", 0) - b.get("p_load", 0), (b.get("q_gen", 0) if b["type"] == "pq" else 0)
                             - b.get("q_load", 0)) for b in grid.case["buses"]])
    mis = [abs((S - spec)[k].real) for k, t in enumerate(pf.types) if t != "slack"]
    mis += [abs((S - spec)[k].imag) for k, t in enumerate(pf.types) if t == "pq"]
    out = dict(bus=pf.bus_ids, type=pf.types, vm=pf.vm, va_deg=pf.va_deg, p_gen=pf.p_gen, q_gen=pf.q_gen,
               max_mismatch=float(max(mis)), iterations=pf.iterations, q_limits=False)
    if quick:
        out["pandapower"] = None
        out["independent_flow"] = scipy_flow_check(grid.case, pf)
        return out
    try:                          # cross-check: pandapower built from the same data (MATPOWER-format converter)
        out["pandapower"] = pandapower_check(grid.case, pf)
    except ImportError:
        out["pandapower"] = None
    return out


def matpower_arrays(case) -> dict:
    """The case in MATPOWER's format (``bus``, ``gen``, ``branch`` arrays, MW / Mvar on ``baseMVA``): what
    :func:`pandapower_check` converts and :func:`scipy_flow_check` solves. Bus 29's table ``Qg`` is a constant
    injection (net of its reactive load)."""
    base, T = case["base_mva"], {"slack": 3, "pv": 2, "pq": 1}
    bus = [[b["id"], T[b["type"]], b["p_load"] * base, (b["q_load"] - (b["q_gen"] if b["type"] == "pq" else 0)) * base,
            b["g_shunt"] * base, b["b_shunt"] * base, 1, b["vm"], b["va_deg"], 345.0, 1, 2.0, 0.0] for b in case["buses"]]
    gen = [[b["id"], b["p_gen"] * base, 0, 1e5, -1e5, b["vm"], base, 1, 1e5, -1e5] for b in case["buses"] if b["type"] != "pq"]
    br = [[r["from"], r["to"], r["r"], r["x"], r["b"], 0, 0, 0, 0.0 if r["tap"] == 1.0 else r["tap"], r["shift_deg"], 1,
           -360, 360] for r in case["branches"]]
    return dict(version="2", baseMVA=base, bus=np.array(bus, float), gen=np.array(gen, float),
                branch=np.array(br, float))


def scipy_flow_check(case, pf) -> dict:
    """The flow of :func:`matpower_arrays` solved independently of ``arrl_torch.systems.powerflow``: the bus
    admittance matrix built here from the branch table (MATPOWER's branch model: series ``1 / (r + jx)``, line
    charging ``b / 2`` at each end, off-nominal tap ``tap e^{j shift}`` on the from side) and the bus shunts, the
    mismatch equations (P at PV and PQ buses, Q at PQ buses) solved from a flat start by
    ``scipy.optimize.root`` (MINPACK's hybrid Powell method, finite-difference Jacobian; not Newton-Raphson).
    Returns the largest voltage and angle differences to ``pf`` and the solver's own mismatch (pu)."""
    from scipy.optimize import root
    ppc = matpower_arrays(case)
    base, bus, gen, br = ppc["baseMVA"], ppc["bus"], ppc["gen"], ppc["branch"]
    ix = {int(b): i for i, b in enumerate(bus[:, 0])}
    nb = len(ix)
    f, t = (np.array([ix[int(b)] for b in br[:, c]]) for c in (0, 1))
    ys = 1.0 / (br[:, 2] + 1j * br[:, 3])
    tap = np.where(br[:, 8] == 0.0, 1.0, br[:, 8]) * np.exp(1j * np.deg2rad(br[:, 9]))
    ytt = ys + 0.5j * br[:, 4]
    Y = np.zeros((nb, nb), complex)
    np.add.at(Y, (f, f), ytt / (tap * np.conj(tap)))
    np.add.at(Y, (f, t), -ys / np.conj(tap))
    np.add.at(Y, (t, f), -ys / tap)
    np.add.at(Y, (t, t), ytt)
    Y[np.arange(nb), np.arange(nb)] += (bus[:, 4] + 1j * bus[:, 5]) / base
    gi = np.array([ix[int(b)] for b in gen[:, 0]])
    spec = -(bus[:, 2] + 1j * bus[:, 3]) / base                            # generation minus load, pu
    np.add.at(spec, gi, gen[:, 1] / base)
    types = bus[:, 1].astype(int)
    ang, mag = types != 3, types == 1                                      # unknown angles, unknown magnitudes
    vm = np.ones(nb)
    vm[gi] = gen[:, 5]                                                     # PV and slack set-points
    va = np.full(nb, np.deg2rad(bus[types == 3, 8][0]))                    # flat start at the slack's angle
    na = int(ang.sum())

    def state(z):
        a, m = va.copy(), vm.copy()
        a[ang], m[mag] = z[:na], z[na:]
        return a, m

    def mismatch(z):
        a, m = state(z)
        V = m * np.exp(1j * a)
        S = V * np.conj(Y @ V) - spec
        return np.concatenate([S.real[ang], S.imag[mag]])

    sol = root(mismatch, np.concatenate([va[ang], vm[mag]]), method="hybr", options=dict(xtol=1e-14))
    a, m = state(sol.x)
    return dict(reference="scipy.optimize.root (hybr) on the MATPOWER-format data, Y-bus built in experiments/ne39.py",
                converged=bool(sol.success), max_mismatch_pu=float(np.abs(mismatch(sol.x)).max()),
                max_abs_dvm_pu=float(np.abs(m - pf.vm).max()),
                max_abs_dva_rad=float(np.abs(a - np.deg2rad(pf.va_deg)).max()))


def pandapower_check(case, pf):
    import pandapower as pp
    from pandapower.converter.pypower import from_ppc
    net = from_ppc(matpower_arrays(case), f_hz=case["frequency_hz"], validate_conversion=False)
    pp.runpp(net, algorithm="nr", init="flat", tolerance_mva=1e-10, enforce_q_lims=False, numba=False)
    vm, va = net.res_bus.vm_pu.values, np.deg2rad(net.res_bus.va_degree.values)
    return dict(max_abs_dvm_pu=float(np.abs(vm - pf.vm).max()),
                max_abs_dva_rad=float(np.abs(va - np.deg2rad(pf.va_deg)).max()))


def mode_rows(grid, A, names):
    return [dict(freq_hz=m["freq_hz"], damping_ratio=m["damping_ratio"], kind=m["kind"], machines=m["machines"],
                 groups=m["groups"], eigenvalue=list(m["eigenvalue"]), dominant=m["dominant"])
            for m in grid.modes(torch.as_tensor(A), state_names=names) if m["kind"] != "other"]


def jacobian_check(grid):
    """Autograd Jacobian against central differences (h = 1e-6) on the full 39-state model."""
    A, B = grid.linearize()
    x0, v0, h = grid.x_eq, torch.zeros(grid.m, dtype=torch.float64), 1e-6
    E, Ev = torch.eye(grid.n, dtype=torch.float64) * h, torch.eye(grid.m, dtype=torch.float64) * h
    A_fd = torch.stack([(grid.f(0, x0 + E[j], v0) - grid.f(0, x0 - E[j], v0)) / (2 * h) for j in range(grid.n)], 1)
    B_fd = torch.stack([(grid.f(0, x0, v0 + Ev[j]) - grid.f(0, x0, v0 - Ev[j])) / (2 * h) for j in range(grid.m)], 1)
    return float(max(((A - A_fd).abs() / A.abs().clamp(min=1.0)).max(), ((B - B_fd).abs() / B.abs().clamp(min=1.0)).max()))


# ----------------------------------------------------------------------------------------------- (a) linear
def linear_learning(s, cfg, progress):
    sysl = LinearSystem(s["A"], s["B"])
    progress(f"(a) linearised model: batched exploration {cfg['T_arrl']:g} s, {cfg['substeps_linear']} RK4 substeps")
    traj, data = explore(sysl, s, cfg, [cfg["probe"]["amplitude"]], cfg["substeps_linear"])
    d_nom, d_arrl = pick(data, (0, 0)).without_camouflage_record(), pick(data, (1, 0))
    s["scale"] = 1.0 / traj.x[0, 0].pow(2).mean(0).sqrt()                  # 1 / RMS of each state (nominal run)
    Q, R, K0, Kst = s["Q"], s["R"], s["K0"], s["K_model"]
    k = cfg.get("learn_samples_per_interval", 1)
    ld = data if k == 1 else interval_data(traj, samples_per_interval=k)   # the learner's intervals
    l_nom, l_arrl = (d_nom, d_arrl) if k == 1 else (pick(ld, (0, 0)).without_camouflage_record(), pick(ld, (1, 0)))
    progress(f"(a) learning: Algorithm 1 (nominal) and the reduced ARRL (camouflaged), {l_nom.L} intervals of "
             f"{l_nom.T:g} s")
    r1, K1 = learn_n(l_nom, s["scale"], Q, R, K0, "alg1")
    ra, Ka = learn_n(l_arrl, s["scale"], Q, R, K0, "reduced")
    out = {"K_alg1": K1, "K_arrl": Ka, "rel_error_alg1": rel_fro(K1, Kst), "rel_error_arrl": rel_fro(Ka, Kst),
           "rank": {"alg1": [r1.rank, r1.required_rank], "arrl": [ra.rank, ra.required_rank]},
           "cond": {"alg1": r1.cond, "arrl": ra.cond}, "iterations": {"alg1": r1.iterations, "arrl": ra.iterations},
           "ls_residual": {"alg1": float(r1.residual), "arrl": float(ra.residual)},
           # learn()'s own estimate: a random relative perturbation of every data entry at the recorded RK4
           # error, propagated through the fixed point (normalised coordinates; pessimistic for RK4's
           # structured error, which the Richardson estimate below measures)
           "K_error_estimate_learn": {"alg1": float(r1.K_error_estimate), "arrl": float(ra.K_error_estimate)},
           "data_rel_error": float(d_nom.rel_error) if d_nom.rel_error is not None else None,
           "intervals": d_nom.L, "exploration_s": cfg["T_arrl"], "interval_s": cfg["dt"],
           **({} if k == 1 else {"learn_intervals": l_nom.L, "learn_interval_s": l_nom.T}),
           "exploration_max_abs": traj.x[:, 0].abs().amax(-2)}
    if cfg["substeps_check"]:
        # A posteriori error estimate from the data alone (Richardson, RK4 is 4th order): the same exploration
        # at half the substeps; |K_h - K_2h| / 15 estimates the error of K_h.
        progress(f"(a) error estimate: both explorations again at {cfg['substeps_check']} substeps")
        _, data2 = explore(sysl, s, cfg, [cfg["probe"]["amplitude"]], cfg["substeps_check"])
        K2 = learn_n(pick(data2, (0, 0)).without_camouflage_record(), s["scale"], Q, R, K0, "alg1")[1]
        K2a = learn_n(pick(data2, (1, 0)), s["scale"], Q, R, K0, "reduced")[1]
        out["estimated_error_alg1"] = rel_fro(K1, K2) / 15.0
        out["estimated_error_arrl"] = rel_fro(Ka, K2a) / 15.0
        out["rel_error_alg1_half_substeps"] = rel_fro(K2, Kst)
        out["rel_error_arrl_half_substeps"] = rel_fro(K2a, Kst)
    runs = {"scale": s["scale"], "data": {"nominal": d_nom, "arrl": d_arrl}, "learned": {"nominal": r1, "arrl": ra},
            "K": {"nominal": K1, "arrl": Ka}, "x_start": {"nominal": traj.x[0, 0, -1], "arrl": traj.x[1, 0, -1]},
            "x_expl": {"nominal": traj.x[0, 0], "arrl": traj.x[1, 0]}, "system": sysl}
    return out, runs


# ----------------------------------------------------------------------------------------------- (b) nonlinear
def nonlinear_learning(s, cfg, progress):
    """Amplitude sweep on the nonlinear grid, each amplitude explored with +a and -a (antithetic pair)."""
    plant = s["grid"].reduced_plant()
    amps = list(cfg["nonlinear_amplitudes"])
    n_amp, nd = len(amps), 2
    progress(f"(b) nonlinear grid: exploration {cfg['T_nonlinear']:g} s, amplitudes +-{amps}, {nd} design(s), "
             f"{cfg['substeps_nonlinear']} substeps")
    traj, data = explore(plant, s, cfg, amps + [-a for a in amps], cfg["substeps_nonlinear"], designs=nd,
                         T=cfg["T_nonlinear"])
    Q, R, K0, Kst, sc = s["Q"], s["R"], s["K0"], s["K_model"], s["scale"]
    err = lambda r: None if r[1] is None else rel_fro(r[1], Kst)  # noqa: E731
    sweep = []
    for i, a in enumerate(amps):
        e = {"amplitude": a, "max_abs_angle_rad": float(traj.x[0, i, :, :9].abs().max()),
             "max_abs_Efd_pu": float(traj.x[0, i, :, 29:].abs().max())}
        designs = (("alg1", 0, "alg1"), ("arrl", 1, "reduced"))[:nd]
        for key, d, alg in designs:
            one, two = pick(data, (d, i)), pick(data, (d, n_amp + i))
            if alg == "alg1":
                one, two = one.without_camouflage_record(), two.without_camouflage_record()
            r, ra = learn_or_error(one, sc, Q, R, K0, alg), learn_or_error(add_rows(one, two), sc, Q, R, K0, alg)
            e[f"rel_error_{key}"], e[f"rel_error_{key}_antithetic"] = err(r), err(ra)
            e[f"error_{key}"] = None if r[1] is not None else type(r[0]).__name__
            e[f"ls_residual_{key}"] = None if r[1] is None else float(r[0].residual)
        e["ls_id_error_nominal"] = float(attacker_id_error(identify_ls(pick(data, (0, i))).A, s["A"]))
        sweep.append(e)
    keys = [k for k in ("rel_error_alg1", "rel_error_arrl", "rel_error_alg1_antithetic", "rel_error_arrl_antithetic")
            if k in sweep[0]]
    fits = {k: fit_power_law(sweep, k) for k in keys}
    head = 1e-4 if 1e-4 in amps else amps[0]
    h = next(e for e in sweep if e["amplitude"] == head)
    return {"amplitude": head, "amplitude_sweep": sweep, "substeps": cfg["substeps_nonlinear"], "T": cfg["T_nonlinear"],
            "scaling_fit": {k: v for k, v in fits.items() if v is not None}, **{k: h[k] for k in keys}}


# ----------------------------------------------------------------------------------------------- attack
def attack_study(s, cfg, runs, progress):
    """Covert attack on both designs of the linearised study: eavesdropper LS model, metrics, detectors."""
    w, res, cls, stats = (cfg["T_attack"], cfg["T_end"]), {}, {}, {}
    for d in ("nominal", "arrl"):
        progress(f"(a) attack: {d} design, covert attack {w[0]:g}-{w[1]:g} s and detectors")
        data = runs["data"][d]
        atk, designer = identify_ls(data, input="recorded"), identify_ls(data, input="total")
        attack = make_attack(s, cfg)
        cl = simulate_covert_attack(runs["system"], runs["x_start"][d], runs["K"][d], atk.A, atk.B, attack,
                                    t_start=cfg["T_arrl"], T_end=w[1], dt=cfg["dt"], substeps=cfg["feedback_substeps"])
        re, he = float(residual_energy(cl.t, cl.xbar, cl.xbar_attack_free, w)), float(hidden_energy(cl.t, cl.x_tilde, w))
        r = {"attacker_id_error": float(attacker_id_error(atk.A, s["A"])),
             "attacker_id_error_B": rel_fro(atk.B, s["B"]), "designer_id_error": float(attacker_id_error(designer.A, s["A"])),
             "residual_energy": re, "hidden_energy": he, "residual_to_hidden": re / he if he > 0 else None,
             "max_abs_freq_dev_hz_actual": float(cl.x[..., 9:19].abs().max() / (2 * math.pi))}
        progress(f"(a) attack: {d} design, detectors ({cfg['n_calibration_runs']} + {cfg['n_test_runs']} noisy runs)")
        det, st = design_detectors(cl, designer, runs["K"][d], runs["x_expl"][d], cfg, window=(cfg["T_arrl"], w[1]))
        r.update(det)
        r["attack_free_flagged"] = bool(det["attack_free"]["detected"])
        res[d], cls[d], stats[d] = r, cl, st
    return res, cls, stats


# ----------------------------------------------------------------------------------------------- (c) design
def make_attack(s, cfg):
    a = cfg["attack"]
    return AttackSignal("sines", s["grid"].m, amplitude=a["amplitude"], start=cfg["T_attack"], seed=a["seed"],
                        n_sines=a["n_sines"], band=tuple(a["band_rad_s"]))


def design_problem(s, cfg, dc, amplitude=None):
    """The design problem on the linearised grid in normalised coordinates ``S z`` (``S`` = 1 / RMS of the
    linear study's nominal exploration) and the numbers that define it.

    ``dc``: ``T`` (exploration, s), ``substeps``, ``substeps_eval``, ``harmonics``; ``amplitude``: the probe's (and
    the random initial state's) amplitude, default the study's ``cfg["probe"]["amplitude"]``. The covert-damage
    problem is posed for unit-energy attacks. At the noise threshold (an attack of the attack study's energy
    ``E_a`` is covert while its residual energy stays below the measurement noise's,
    ``eps_noise = n sigma^2 T_window / E_a``, ``sigma = noise_level`` in normalised units) every camouflage leaves
    no covert attack and the damage objective is flat; the problem's ``eps`` is the median residual energy of
    the unit attacks against the paper's camouflage (the median eigenvalue of its residual Gramian; independent of
    the probe's amplitude: the linear record's LS model is). Returns ``(P, info)``; ``info`` holds ``gamma``,
    ``eps``, ``eps_noise``, ``paper_residual_gramian_eig``, ``attack_energy``, ``T_explore`` and (not for JSON)
    ``_K0n``, ``_Mn`` (K0 and the paper's M in normalised coordinates).
    """
    S = s["scale"]
    amp = cfg["probe"]["amplitude"] if amplitude is None else amplitude
    Sm, Si = torch.diag(S), torch.diag(1.0 / S)
    K0n, Mn = s["K0"] @ Si, s["M"] @ Si
    probe = scaled_probe(s["probe_unit"], amp)
    gamma = PAPER_F_SUP * float(torch.linalg.matrix_norm(Mn, ord=2))
    Tw = cfg["T_end"] - cfg["T_attack"]
    atk, tt = make_attack(s, cfg), cfg["T_attack"] + cfg["dt"] * torch.arange(int(round(Tw / cfg["dt"])) + 1)
    E_a = float(torch.trapezoid(torch.stack([atk(t).pow(2).sum() for t in tt.double()]), tt.double()))
    eps_noise = s["grid"].n * cfg["noise_level"] ** 2 * Tw / E_a
    P = DesignProblem(system=LinearSystem(Sm @ s["A"] @ Si, Sm @ s["B"]), x0=S * amp * s["x0_unit"],
                      probe=probe, Q=Si @ s["Q"] @ Si, R=s["R"], K0=K0n, K_explore=K0n, dt=cfg["dt"],
                      n_samples=int(round(dc["T"] / cfg["dt"])), substeps=dc["substeps"],
                      substeps_eval=dc["substeps_eval"], gamma=gamma, eps=eps_noise, T_window=Tw,
                      T_attack=cfg["T_attack"], n_harmonics=dc["harmonics"], name="ne39-normalised")
    with torch.no_grad():
        ev = torch.linalg.eigvalsh(P.metrics(ScalarCamouflage(paper_f, Mn), attacker="ls")["gramians"].H_r)
    P.eps = eps = float(ev.median())
    return P, {"gamma": gamma, "eps": eps, "eps_noise": eps_noise, "paper_residual_gramian_eig": [float(ev.min()),
               float(ev.max())], "attack_energy": E_a, "T_explore": dc["T"], "_K0n": K0n, "_Mn": Mn}


def design_camouflages(P, info, dc, seed, progress, *, fourier: bool, tag="(c) design"):
    """The designs on ``P`` (:func:`design_problem`): ``none``, the paper's ``f(t) 0.3 K0``, the best constant
    within ``gamma`` (``dc["steps"]`` Adam steps on the LS eavesdropper's covert damage from a seeded start near
    ``-K0``; 0 steps: the start) and, with ``fourier``, a Fourier camouflage maximising the eavesdropper's error.
    Every design uses only the entries of ``K0`` (each machine modulates its own speed feedback). Returns ``(cams,
    histories, CPU seconds per optimised design)``."""
    K0n, Mn, gamma = info["_K0n"], info["_Mn"], info["gamma"]
    mask = (K0n != 0).to(K0n.dtype)
    g = torch.Generator().manual_seed(seed)
    base = -K0n / torch.linalg.matrix_norm(K0n, ord=2)
    G0 = base + 0.1 * base.abs().max() * mask * torch.randn(1, *base.shape, generator=g, dtype=K0n.dtype)
    progress(f"{tag}: best constant (covert damage), {dc['steps']} Adam steps")
    c0 = time.process_time()
    rc = optimize(P, lambda ps: ConstantCamouflage(ps[0] * mask, gamma), [G0], "damage_ls", steps=dc["steps"],
                  lr=0.05, log=progress)
    cpu = {"best constant": time.process_time() - c0}
    tg, K = P.t_grid(), dc["harmonics"]
    coef0 = torch.randn(1, *base.shape, 2 * K + 1, generator=g, dtype=K0n.dtype) * mask[..., None]
    four = lambda ps, ex=False, grid=tg: FourierCamouflage(ps[0] * mask[..., None], gamma, grid, t0=0.0,  # noqa: E731
                                                         T_window=P.T_explore, exact=ex)
    cams = {"none": None, "paper f(t) 0.3 K0": ScalarCamouflage(paper_f, Mn),
            "best constant": ConstantCamouflage(rc.best_params[0] * mask, gamma, exact=True)}
    hist = {"constant_history": rc.history}
    if fourier:
        progress(f"{tag}: Fourier camouflage maximising the eavesdropper's error, {dc['steps']} Adam steps")
        c0 = time.process_time()
        rf = optimize(P, four, [coef0], "id_ls", steps=dc["steps"], lr=0.05, log=progress)
        cams["optimised Fourier"], hist["fourier_history"] = four(rf.best_params, True, P.t_grid(P.substeps_eval)), rf.history
        cpu["optimised Fourier"] = time.process_time() - c0
    return cams, hist, cpu


def design_study(s, cfg, progress):
    """Camouflage designed on the linearised grid in normalised coordinates ``S z`` (:func:`design_problem`,
    :func:`design_camouflages`), each design assessed on the linearised model (:func:`arrl_torch.design.assess_design`)."""
    dc = cfg["design"]
    P, info = design_problem(s, cfg, dc)
    cams, hist, _ = design_camouflages(P, info, dc, cfg["seed"], progress, fourier="optimised Fourier" in dc["assess"])
    out = {k: v for k, v in info.items() if not k.startswith("_")}
    out["constant_history"] = hist["constant_history"]
    if "fourier_history" in hist:
        out["fourier_history"] = hist["fourier_history"]
    for name in dc["assess"]:
        cam = cams[name]
        progress(f"(c) design: assessing '{name}'")
        r = assess_design(P, cam, identifier_steps=dc["identifier_steps"], attack_steps=dc["attack_steps"])
        r.pop("_objects")
        out[name] = {k: v for k, v in r.items() if k != "identifier_freqs"}
    return out


# ----------------------------------------------------------------------------------------------- (d) designs, nonlinear grid
NLC_K_TOL = 1e-3        # full run: reduced-ARRL gain error (antithetic pair) on the nonlinear grid, every design
NLC_ISS_RTOL = 1e-9     # ISS ratio max ||psi|| / (gamma ||z||) on the nonlinear trajectories, every design
# The covert attack's energy on the nonlinear grid, pu^2 s (about 1e-3 pu rms on the AVR references over the 10 s
# window): without camouflage its residual comes from the nonlinearity alone, second order in the attack's size
# (energy^2 against the threshold eps * energy); at 1e-3 that residual alone crossed the threshold (measured 30.8
# against 2.18, flagged after 2.7 s), which says nothing about the camouflage.
NLC_ENERGY = 1e-5


def nonlinear_camouflage_config(quick: bool) -> dict:
    """(d): camouflage designed on the linearised grid (:func:`design_problem`, :func:`design_camouflages`) and
    assessed on the nonlinear grid (:func:`arrl_torch.design.nonlinear.assess_nonlinear`).

    The probe and the random initial state at amplitude 1e-4 (not the linear study's 1e-3): on the nonlinear grid
    the antithetic reduced ARRL reaches the RK4 floor there (part (b)'s sweep) and stops at 3e-4. Full: the
    design study's settings (40 s, 3 Adam steps per optimised design, the optimised Fourier design included),
    explorations of 40 s at 5 RK4 substeps (part (b)'s), the whole 10 s attack window at 0.01 s, 200 noisy runs of
    the chi-square test. Quick (a smoke run of a few seconds): a 2 s design problem, the best constant's seeded
    start (no Adam step), no optimised Fourier design, 1.5 s explorations at 1 substep (150 intervals against
    1,083 unknowns: too few to learn from, so no gain is learned and the attack, over its first 0.5 s, runs under
    the LQR gain of the linearisation), no noise study.
    """
    if quick:
        return dict(probe_amplitude=1e-4, design=dict(T=2.0, steps=0, substeps=1, substeps_eval=1, harmonics=3),
                    fourier=False, assess=dict(n_samples=150, substeps=1, attack_dt=0.05, attack_substeps=1,
                                               attack_horizon=0.5, single=False, n_t_bound=200, attack_energy=NLC_ENERGY,
                                               noise_level=1e-3, n_noise_runs=0, false_alarm=0.01, learn_gain=False),
                    K_tol=None, iss_rtol=NLC_ISS_RTOL)
    return dict(probe_amplitude=1e-4, design=dict(T=40.0, steps=3, substeps=1, substeps_eval=5, harmonics=3),
                fourier=True, assess=dict(n_samples=None, substeps=5, attack_dt=0.01, attack_substeps=2,
                                          attack_horizon=None, single=True, n_t_bound=2000, attack_energy=NLC_ENERGY,
                                          noise_level=1e-3, n_noise_runs=200, false_alarm=0.01),
                K_tol=NLC_K_TOL, iss_rtol=NLC_ISS_RTOL)


def nonlinear_camouflage(s, cfg, progress, nc=None):
    """(d) The designs of :func:`design_camouflages` on the nonlinear 39-bus grid (results.json key
    ``nonlinear_camouflage``): reduced-ARRL gain error with antithetic probes (against control.lqr on the
    normalised linearisation), the LS eavesdropper's error, the detection of its covert attack, the ISS ratio on
    the nonlinear trajectories. Returns the entry (with ``_objects``: tensors for the figure)."""
    import warnings
    from arrl_torch.design.nonlinear import ScaledPlant, assess_nonlinear
    from arrl_torch.errors import AccuracyWarning, ConditioningWarning
    nc = nonlinear_camouflage_config(cfg["quick"]) if nc is None else nc
    t0, c0 = time.perf_counter(), time.process_time()
    progress(f"(d) designs for the nonlinear grid: design problem ({nc['design']['T']:g} s, probe amplitude "
             f"{nc['probe_amplitude']:g})")
    P, info = design_problem(s, cfg, nc["design"], amplitude=nc["probe_amplitude"])
    c_problem = time.process_time() - c0
    cams, hist, cpu = design_camouflages(P, info, nc["design"], cfg["seed"], progress, fourier=nc["fourier"],
                                         tag="(d) design")
    c_design = time.process_time() - c0 - c_problem
    A, B, Q, R = (M.numpy() for M in (P.A, P.B, P.Q, P.R))
    K_ref = torch.as_tensor(lqr_gain(A, B, Q, R, scipy=cfg["quick"]), dtype=P.A.dtype)
    plant = ScaledPlant(s["grid"].reduced_plant(), s["scale"])
    progress(f"(d) nonlinear grid: {len(cams)} designs, antithetic pair of {P.T_explore if nc['assess']['n_samples'] is None else nc['assess']['n_samples'] * P.dt:g} s "
             f"explorations at {nc['assess']['substeps']} RK4 substeps")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ConditioningWarning)
        warnings.simplefilter("always", AccuracyWarning)
        out = assess_nonlinear(plant, P, cams, seed=cfg["seed"], on_violation="flag", K_reference=K_ref,
                               iss_rtol=nc["iss_rtol"], **nc["assess"])
    out["learner_warnings"] = sorted({f"{w.category.__name__}: {w.message}" for w in caught
                                      if issubclass(w.category, (ConditioningWarning, AccuracyWarning))})
    out["design_problem"] = {k: v for k, v in info.items() if not k.startswith("_")}
    out["design_histories"] = hist
    out["config"] = nc
    out["reference"] = f"{reference_name(cfg['quick'])} on the normalised linearisation"
    steps = max(nc["design"]["steps"], 1)
    per_step = ", ".join(f"{k} {v / steps:.1f} s" for k, v in cpu.items()) if nc["design"]["steps"] else "not measured"
    out["left_out"] = ([] if nc["fourier"] else ["the optimised Fourier design (this configuration's budget)"]) + \
        [f"the game-designed camouflage and the Stackelberg secret of the Kundur study: not run (each optimised "
         f"design's CPU per Adam step here: {per_step}; every game round adds retraining the camouflage-aware "
         "identifier, 503 unknowns per state, and the attack; the Stackelberg game a certified best response per "
         "round)"]
    out["cpu_seconds"] = dict(design_problem=c_problem, design=c_design, design_per_optimised=cpu,
                              assessment=out["setup"]["cpu_seconds"], total=time.process_time() - c0)
    out["seconds"] = time.perf_counter() - t0
    for k, r in out["designs"].items():
        progress(f"  {k:20s} K err {plots.g(r['reduced_arrl_K_error'])}  eavesdropper {r['eavesdropper_error']:.4g}  "
                 f"detected {r['attack_detected']} at {plots.g(r['detection_time_s'])} s  ISS ratio {r['iss_ratio']:.6f}")
    return out


def nonlinear_camouflage_checks(nl) -> list:
    """Acceptance rows of (d): the ISS bound on the nonlinear trajectories (always) and, when the configuration
    learns (the full run), the reduced-ARRL gain error of every design below ``K_tol``."""
    rows = []
    ratios = [r["iss_ratio"] for r in nl["designs"].values()]
    rows.append(("nonlinear_camouflage_iss", "designs on the nonlinear grid: largest ||psi|| / (gamma ||z||) - 1",
                 max(ratios) - 1.0, nl["config"]["iss_rtol"]))
    if nl["config"]["K_tol"] is not None:
        errs = [r["reduced_arrl_K_error"] for r in nl["designs"].values()]
        rows.append(("nonlinear_camouflage_gain", "designs on the nonlinear grid: largest reduced-ARRL gain error "
                     "(antithetic pair; None: a design's learner stopped)",
                     None if any(e is None for e in errs) else max(errs), nl["config"]["K_tol"]))
    return rows


# ----------------------------------------------------------------------------------------------- acceptance, report
def acceptance(r, cfg) -> dict:
    """The study's acceptance checks: name -> ``check(passed, detail)`` with the measured ``value``, the
    ``bound`` (a bound of True/False asks for that boolean) and a ``label`` for the report."""
    q, att, pp_ = cfg["quick"], r["attack"], r["power_flow"]["pandapower"]
    rows = [("power_flow_mismatch", "power-flow mismatch (pu)", r["power_flow"]["max_mismatch"], PF_TOL)]
    if pp_ is not None:                  # pandapower is optional; without it the cross-check is not claimed
        rows += [("pandapower_dv", "pandapower max dV (pu)", pp_["max_abs_dvm_pu"], PANDAPOWER_ATOL),
                 ("pandapower_dtheta", "pandapower max dtheta (rad)", pp_["max_abs_dva_rad"], PANDAPOWER_ATOL)]
    ind = r["power_flow"].get("independent_flow")
    if ind is not None:                  # --quick: the SciPy solver on the same data (scipy_flow_check)
        rows += [("independent_flow_dv", "independent flow (SciPy root, own Y-bus) max dV (pu)",
                  ind["max_abs_dvm_pu"] if ind["converged"] else None, PANDAPOWER_ATOL),
                 ("independent_flow_dtheta", "independent flow (SciPy root, own Y-bus) max dtheta (rad)",
                  ind["max_abs_dva_rad"] if ind["converged"] else None, PANDAPOWER_ATOL)]
    rows += [("equilibrium", "norm of f(x_eq, 0)", r["equilibrium_residual"], EQ_TOL),
             ("jacobian", "autograd Jacobian vs central differences (rel.)", r["jacobian_fd_error"], FD_RTOL),
             ("gain_alg1", "K_alg1 vs control.lqr (rel.)", r["rel_error_alg1"], GAIN_TOL[q]),
             ("gain_arrl", "K_arrl vs control.lqr (rel.)", r["rel_error_arrl"], GAIN_TOL[q]),
             ("rank_alg1", "Algorithm 1 rank deficiency", r["rank"]["alg1"][1] - r["rank"]["alg1"][0], 0),
             ("rank_arrl", "reduced ARRL rank deficiency", r["rank"]["arrl"][1] - r["rank"]["arrl"][0], 0),
             ("lemma1_nominal_covert", "nominal attack: residual / hidden energy", att["nominal"]["residual_to_hidden"],
              LEMMA1_RATIO),
             ("nominal_not_detected", "nominal attack detected", att["nominal"]["detected"], False),
             ("arrl_detected", "camouflaged (ARRL) attack detected", att["arrl"]["detected"], True),
             ("attack_free_not_flagged", "attack-free run flagged", any(att[d]["attack_free_flagged"] for d in att),
              False)]
    if r.get("nonlinear_camouflage"):
        rows += nonlinear_camouflage_checks(r["nonlinear_camouflage"])
    out = {}
    for key, label, v, b in rows:
        ok = v is b if isinstance(b, bool) else (v is not None and v <= b)
        detail = f"{label}: {v} (required {b})" if isinstance(b, bool) else \
            f"{label}: {plots.g(v, '.3g')} (required <= {b:g})"
        out[key] = {**check(ok, detail), "label": label, "value": v, "bound": b}
    return out


def damping_of(grid, A, names):
    em = mode_rows(grid, A, names)
    lo = min(em, key=lambda m: m["damping_ratio"])
    return dict(min_damping=lo["damping_ratio"], freq_hz=lo["freq_hz"],
                max_real=float(torch.linalg.eigvals(torch.as_tensor(A)).real.max()))


# ----------------------------------------------------------------------------------------------- main
def main(argv=None):
    args = parse_args(argv)
    if args.report_only:
        r = json.loads((args.out / "results.json").read_text())       # redraws the figures made from JSON data
        if "matpower_case39" not in r or "q_limit_check" not in r["power_flow"]:   # an earlier version's results
            case = FluxDecayGrid("ne39").case
            r["matpower_case39"] = to_jsonable(matpower_comparison(case))
            r["power_flow"]["q_limit_check"] = q_limit_check(case, r["power_flow"])
            write_json(args.out / "results.json", r)
        if r["nonlinear"]:
            plots.fig_sweep(args.out, r["nonlinear"]["amplitude_sweep"], r["rel_error_alg1"],
                            f"linearised model ({r['config']['T_arrl']:g} s, {r['config']['substeps_linear']} substeps)")
        if r["design"]:
            plots.fig_design(args.out, {k: v for k, v in r["design"].items() if isinstance(v, dict) and "covert_damage" in v})
        plots.write_report(args.out / "report.md", r, r["config"])
        return r
    set_threads(args.threads)
    keep_freed_memory()
    progress, cfg = Progress(), config_for(args)
    command = ["python", "experiments/ne39.py"] + (list(argv) if argv is not None else sys.argv[1:])
    with RunFolder(args.out, command=command, spec=cfg, threads=args.threads, log=progress) as run:
        res = study(args, cfg, run, progress)
    return res


def study(args, cfg, run, progress):
    out = run.path
    progress("building the NE39 grid, power flow, linearisation, LQR reference")
    s = build(cfg)
    grid, A, B, names = s["grid"], s["A"], s["B"], s["names"]
    res = {"config": cfg, "provenance": provenance(), "state_names": names, "A": A, "B": B, "Q": s["Q"],
           "R": s["R"], "K0": s["K0"], "x_eq": grid.x_eq, "K_model_based": s["K_model"],
           "K_model_based_torch_vs_control": float((s["K_torch"] - s["K_model"]).abs().max()),
           "camouflage_gamma": s["gamma"], "power_flow": power_flow_summary(grid, cfg["quick"]),
           "equilibrium_residual": float(torch.linalg.norm(grid.f(0.0, grid.x_eq, torch.zeros(grid.m, dtype=A.dtype)))),
           "jacobian_fd_error": jacobian_check(grid), "modes": mode_rows(grid, A, names),
           # --quick: case39's tables from pandapower's file without importing pandapower (case39_tables_json)
           "matpower_case39": matpower_comparison(grid.case, tables=case39_tables_json() if cfg["quick"] else None)}
    res["power_flow"]["q_limit_check"] = q_limit_check(grid.case, res["power_flow"])
    keep = None if cfg["quick"] else out
    lin, runs = cached(keep, "linear", args.resume, lambda: linear_learning(s, cfg, progress))
    s["scale"] = runs["scale"]
    res.update(lin)
    loops = {"open loop": A, "PSS K0": A - B @ s["K0"], "model-based K": A - B @ s["K_model"],
             "learned K (Alg. 1)": A - B @ lin["K_alg1"], "learned K (ARRL)": A - B @ lin["K_arrl"]}
    res["damping"] = {k: damping_of(grid, v, names) for k, v in loops.items()}
    t0 = time.perf_counter()
    att, cls, stats = attack_study(s, cfg, runs, progress)
    TIMINGS["attack"] = time.perf_counter() - t0
    res["attack"] = att
    for d in ("nominal", "arrl"):
        res[d] = {k: att[d][k] for k in ("attacker_id_error", "residual_energy", "hidden_energy", "detected",
                                         "detection_time")}
    # --quick (the CI smoke test) leaves out the two costly parts: (b) and (c).
    res["nonlinear"] = cached(keep, "nonlinear", args.resume, lambda: nonlinear_learning(s, cfg, progress)) \
        if cfg["nonlinear_amplitudes"] else None
    res["design"] = cached(keep, "design", args.resume, lambda: design_study(s, cfg, progress)) if cfg["design"] else None
    res["nonlinear_camouflage"] = cached(keep, "nonlinear_camouflage", args.resume,
                                         lambda: nonlinear_camouflage(s, cfg, progress))
    nlc_objs = res["nonlinear_camouflage"].pop("_objects")
    progress("figures")
    open_modes = grid.modes(A, state_names=names)
    table = [(b["vm"], b["va_deg"]) for b in grid.case["buses"]]
    res["figures"] = [
        plots.fig_power_flow(run, res["power_flow"], [t[0] for t in table], [t[1] for t in table]),
        plots.fig_modes(run, {k: grid.modes(v, state_names=names) for k, v in loops.items() if k != "model-based K"}),
        plots.fig_mode_shapes(run, open_modes, grid.n_machines),
        plots.fig_convergence(run, {"Algorithm 1": (runs["learned"]["nominal"].K_history * s["scale"]).numpy(),
                                    "reduced ARRL": (runs["learned"]["arrl"].K_history * s["scale"]).numpy()},
                              s["K_model"].numpy()),
        plots.fig_attack(run, {"nominal": cls["nominal"], "ARRL": cls["arrl"]}, slice(9, 19), cfg["T_attack"]),
        plots.fig_residual(run, {"nominal": cls["nominal"], "ARRL": cls["arrl"]},
                           {"nominal": stats["nominal"], "ARRL": stats["arrl"]}, cfg["T_attack"]),
    ]
    if res["nonlinear"]:
        res["figures"].append(plots.fig_sweep(run, res["nonlinear"]["amplitude_sweep"], lin["rel_error_alg1"],
                                              f"linearised model ({cfg['T_arrl']:g} s, {cfg['substeps_linear']} substeps)"))
    if res["design"]:
        res["figures"].append(plots.fig_design(run, {k: v for k, v in res["design"].items()
                                                     if isinstance(v, dict) and "covert_damage" in v}))
    res["figures"].append(plots.fig_nonlinear_camouflage(run, res["nonlinear_camouflage"], nlc_objs))
    res["runtime_s"], res["resumed_parts"], res["part_times_s"] = progress.elapsed(), RESUMED, TIMINGS
    res["runtime_s_including_resumed_parts"] = res["runtime_s"] + sum(TIMINGS[k] for k in RESUMED)
    res["peak_memory_mb"] = peak_memory_mb()
    res["acceptance_checks"] = acceptance(res, cfg)
    plots.write_report(run.file("report.md"), res, cfg)
    run.write_json("results.json", to_jsonable(res))
    for part in out.glob(".part_*.pt"):
        part.unlink()
    progress(f"wrote {out / 'results.json'}, {out / 'report.md'} and {len(res['figures'])} figures")
    return res


def peak_memory_mb() -> float:
    """Peak resident memory of this process in MiB (``ru_maxrss``, KiB on Linux)."""
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


if __name__ == "__main__":
    sys.exit(finish("ne39", main()["acceptance_checks"]))
