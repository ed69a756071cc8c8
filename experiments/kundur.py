"""The Kundur two-area grid study of the paper (Sec. VI-B): learning, camouflage, covert attack, detection.

Usage::

    python experiments/kundur.py --out results/kundur [--quick] [--seed S] [--case d2asbeg|ex12_6]
        [--noise-level L] [--attack-amplitude A]

Plant: the flux-decay four-machine grid of :mod:`arrl_torch.systems.kundur` (PST case ``d2asbeg``,
exact saliency) in the 15 reduced coordinates ``z = [delta2-1, delta3-1, delta4-1, omega1..4, Eq1..4,
Efd1..4]`` (angles relative to machine 1, deviations from the power-flow equilibrium). Inputs: the four
supplementary signals on the AVR references.

(a) Linearised model ``z' = A z + B v``: Algorithm 1 on 5 s of exploration, ARRL (camouflaged) on 8 s,
    0.01 s samples, exploring around the speed stabiliser ``K0`` (the recorded control is
    ``u = probe - K0 z``); covert attack 15-25 s on both designs with the residual detector.
(b) The nonlinear grid (``reduced_plant``) explored the same way with a sweep of probe amplitudes:
    the learned gains against the model-based gain of the linearisation, from one exploration (error
    first order in the amplitude) and from an antithetic pair ``+-`` probe with the interval data summed
    row by row (second order).

Theory: docs/theory.md, sections 6-8 and 12; the grid model: docs/kundur.md. Writes ``results.json``,
``report.md`` and the figures into ``--out``; prints one PASS or FAIL line and exits non-zero when an
acceptance check fails.
"""
from __future__ import annotations

import math
import pathlib
import sys

import numpy as np
import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from _common import (Progress, check, design_detectors, make_parser, prepare_out, provenance, rel_fro, run,  # noqa: E402
                     keep_freed_memory, set_threads, write_json)
from _intervals import add_rows, pick, trapezoid_data  # noqa: E402
from _kundur_figures import figures  # noqa: E402
from _kundur_report import write_report  # noqa: E402
from _lqr_ref import lqr_gain, reference_name  # noqa: E402
from _report import error_text, yes_no  # noqa: E402

from arrl_torch import (ArrlError, IntervalData, LinearSystem, ScalarCamouflage, SumOfSines, interval_data,  # noqa: E402
                        learn, lqr, paper_gamma, rank_report, simulate)
from arrl_torch.attacks import simulate_covert_attack  # noqa: E402
from arrl_torch.identify import identify_ls  # noqa: E402
from arrl_torch.signals import AttackSignal  # noqa: E402
from arrl_torch.metrics import attack_cost, attacker_id_error, hidden_energy, residual_energy  # noqa: E402
from arrl_torch.signals import paper_f  # noqa: E402
from arrl_torch.systems.kundur import KundurGrid  # noqa: E402

DT = 0.01
T_NOMINAL, T_ARRL, T_ATTACK, T_END = 5.0, 8.0, 15.0, 25.0
# LQR weights: angle differences (inter-area flows) and speeds weighted 100, E'q and Efd 1; R = 1e4 I because
# v (pu on the AVR reference) is amplified by KA / TA = 4000 into dEfd/dt (R = I puts a pole at -4000 rad/s).
Q_WEIGHTS = dict(angle=100.0, speed=100.0, eq=1.0, efd=1.0)
R_SCALE = 1e4
K_STAB = 20.0                          # Kundur's Example 12.6 PSS gain: the initial stabilising gain K0
PROBE = dict(n_sines=20, band=(2.0, 200.0))   # rad/s; a lower band leaves the fast Efd directions unexcited
PROBE_AMPLITUDE = 1e-3                 # pu on the AVR references (linear study: scale-free)
NONLINEAR_AMPLITUDES_FULL = (1e-4, 3e-4, 1e-3, 3e-3, 1e-2)
NONLINEAR_AMPLITUDES_QUICK = (1e-3, 3e-3)
CAMOUFLAGE_C = 1.0                     # F(t) = f(t) * CAMOUFLAGE_C * K0
ENTRY_RTOL = 1e-9                      # entries of K* below this fraction of max|K*| get no entry-wise percentage
GAIN_RTOL = 1e-6                       # acceptance: learned gains on the linearised model against control.lqr
LEMMA1_RATIO = 1e-10                   # acceptance: nominal residual / hidden energy (rounding level)
VISIBLE_RATIO = 1e-3                   # acceptance: ARRL residual / hidden energy (the attack shows)


def parse_args(argv=None):
    p = make_parser(__doc__.splitlines()[0], default_out="results/kundur")
    p.add_argument("--case", choices=("d2asbeg", "ex12_6"), default="d2asbeg", help="grid data (default d2asbeg)")
    p.add_argument("--attack-amplitude", type=float, default=0.01,
                   help="covert attack amplitude, pu on the AVR references (default 0.01)")
    p.add_argument("--noise-level", type=float, default=1e-3,
                   help="detector measurement noise std per state, relative to that state's RMS during "
                        "exploration (default 1e-3)")
    p.add_argument("--false-alarm", type=float, default=1e-2,
                   help="false-alarm probability per run of each residual test (default 0.01)")
    return p.parse_args(argv)


def config_for(args) -> dict:
    quick = bool(args.quick)
    return dict(case=args.case, saliency="exact", seed=args.seed, quick=quick, dt=DT, T_nominal=T_NOMINAL,
                T_arrl=T_ARRL, T_attack=T_ATTACK, T_end=T_END, Q_weights=Q_WEIGHTS, R_scale=R_SCALE, K_stab=K_STAB,
                probe=dict(kind="SumOfSines.random", n_sines=PROBE["n_sines"], band_rad_s=list(PROBE["band"]),
                           amplitude=PROBE_AMPLITUDE),
                # --quick: 4 RK4 substeps on the nonlinear grid keep the antithetic pair's second-order error
                # (fitted exponent 1.85 at 4, 1.94 at 5, 1.56 at 3: the RK4 error shows below 4).
                substeps_linear=10 if quick else 20, substeps_nonlinear=4 if quick else 20, feedback_substeps=2,
                nonlinear_amplitudes=list(NONLINEAR_AMPLITUDES_QUICK if quick else NONLINEAR_AMPLITUDES_FULL),
                camouflage=dict(f="-0.3 (sin t + cos t + 0.02)", M=f"{CAMOUFLAGE_C} * K0", c=CAMOUFLAGE_C),
                attack=dict(kind="sines", amplitude=args.attack_amplitude, n_sines=5, band_rad_s=[0.5, 5.0],
                            seed=args.seed + 1),
                noise_level=args.noise_level, false_alarm=args.false_alarm,
                n_calibration_runs=20 if quick else 400, n_test_runs=20 if quick else 400,
                T_performance=6.0 if quick else 20.0,
                # --quick: the kick responses at one RK4 step per 0.01 s sample (fastest closed-loop pole 40.5 rad/s:
                # |lambda| h = 0.4), half the grid evaluations of the full run's 2 substeps
                substeps_performance=1 if quick else 2,
                # --quick: (b) explores the nonlinear grid for 5 s (ARRL too; the full run 8 s): the ARRL error
                # 2.0e-2 at 1e-3 pu (7.7e-3 on 8 s), fitted exponents 1.02 / 1.84 antithetic (0.99 / 1.96 on 8 s)
                **({"T_nonlinear": 5.0} if quick else {}),
                nonlinear_attack=not quick, integration_sweep=[] if quick else [1, 2, 3, 5, 10, 20, 40],
                # --quick: control.lqr's SciPy route without importing python-control (the same K, bit for bit)
                lqr_reference=reference_name(quick))


# ----------------------------------------------------------------------------------------------- helpers
def entry_error_pct(K, K_ref) -> np.ndarray:
    """100 |K_ij - K*_ij| / |K*_ij| (nan where |K*_ij| < ENTRY_RTOL max |K*|)."""
    K, K_ref = np.asarray(K, float), np.asarray(K_ref, float)
    big = np.abs(K_ref) >= ENTRY_RTOL * np.abs(K_ref).max()
    out = np.full(K.shape, np.nan)
    out[big] = 100.0 * np.abs(K - K_ref)[big] / np.abs(K_ref)[big]
    return out


def inter_area(grid, A_cl, names) -> dict | None:
    """The inter-area mode of ``A_cl`` (frequency, damping) or None."""
    for md in grid.modes(torch.as_tensor(A_cl), state_names=names):
        if md["kind"] == "inter-area":
            return {"freq_hz": md["freq_hz"], "damping_ratio": md["damping_ratio"],
                    "eigenvalue": list(md["eigenvalue"])}
    return None


def mode_list(grid, A_cl, names) -> list:
    return [{"freq_hz": md["freq_hz"], "damping_ratio": md["damping_ratio"], "kind": md["kind"],
             "area": md["area"], "eigenvalue": list(md["eigenvalue"]), "dominant": md["dominant"]}
            for md in grid.modes(torch.as_tensor(A_cl), state_names=names)]


def learn_safe(data, Q, R, K0, algorithm, **kw):
    """learn() that returns the library's exception instead of raising (used in the sweeps: a failure there
    is a result to report, e.g. a StabilityError when the data's bias is too large for policy iteration)."""
    try:
        return learn(data, Q, R, K0, algorithm=algorithm, **kw)
    except ArrlError as exc:
        return exc


# ----------------------------------------------------------------------------------------------- set-up
def build(cfg):
    grid = KundurGrid.from_case(cfg["case"], saliency=cfg["saliency"])
    red = grid.reduced()
    A, B = red.A, red.B
    Q = grid.Q_paper(**cfg["Q_weights"])
    R = cfg["R_scale"] * torch.eye(4, dtype=A.dtype)
    K0 = grid.stabilizing_gain(k_stab=cfg["K_stab"])
    K_ctrl = torch.as_tensor(lqr_gain(A, B, Q, R, scipy=cfg["quick"]), dtype=A.dtype)
    K_torch = lqr(A, B, Q, R).K
    probe_unit = SumOfSines.random(4, n_sines=cfg["probe"]["n_sines"], band=tuple(cfg["probe"]["band_rad_s"]),
                                   amplitude=1.0, seed=cfg["seed"])
    M = CAMOUFLAGE_C * K0
    gamma = paper_gamma() * float(torch.linalg.matrix_norm(M, ord=2))
    return dict(grid=grid, red=red, A=A, B=B, Q=Q, R=R, K0=K0, K_model=K_ctrl, K_torch=K_torch,
                probe_unit=probe_unit, M=M, gamma=gamma, names=red.state_names)


def scaled_probe(unit: SumOfSines, amplitudes) -> SumOfSines:
    a = torch.as_tensor(amplitudes, dtype=unit.amplitude.dtype)
    return SumOfSines(a.reshape(*a.shape, 1, 1) * unit.amplitude, unit.freq, unit.phase)


def explore(plant, s, cfg, amplitudes, substeps, T=None):
    """One batched exploration of ``T`` (default ``T_arrl``, 8 s): batch ``(2, n_amp)``, design 0 without
    camouflage (nominal, its first 5 s are used), design 1 with ``F(t) = f(t) M`` (ARRL). Returns the trajectory
    and its interval data."""
    n_amp = len(amplitudes)
    probe = scaled_probe(s["probe_unit"], amplitudes)                          # (n_amp, 4, k)
    M = torch.stack([torch.zeros_like(s["M"]), s["M"]]).unsqueeze(1)           # (2, 1, 4, 15)
    cam = ScalarCamouflage(paper_f, M)
    x0 = torch.zeros(2, n_amp, plant.n, dtype=s["A"].dtype)
    n_samples = int(round((cfg["T_arrl"] if T is None else T) / cfg["dt"]))
    traj = simulate(plant, x0, dt=cfg["dt"], n_samples=n_samples, substeps=substeps, probe=probe, camouflage=cam,
                    K=s["K0"], gamma=s["gamma"])
    return traj, interval_data(traj)


# ----------------------------------------------------------------------------------------------- (a) linear
def linear_learning(s, cfg, progress):
    sysl = LinearSystem(s["A"], s["B"])
    progress(f"(a) linearised model: batched exploration 8 s ({cfg['substeps_linear']} RK4 substeps per sample)")
    traj, data = explore(sysl, s, cfg, [cfg["probe"]["amplitude"]], cfg["substeps_linear"])
    n_nom = int(round(cfg["T_nominal"] / cfg["dt"]))
    d_nom = pick(data, (0, 0), n_nom).without_camouflage_record()
    d_arrl = pick(data, (1, 0))
    Q, R, K0, Kst = s["Q"], s["R"], s["K0"], s["K_model"]
    progress("(a) learning: Algorithm 1 (5 s), reduced ARRL and Algorithm 2 (8 s, camouflaged)")
    r1 = learn(d_nom, Q, R, K0, algorithm="alg1", tol=1e-12)
    ra = learn(d_arrl, Q, R, K0, algorithm="reduced", tol=1e-12)
    r2 = learn(d_arrl, Q, R, K0, algorithm="alg2", tol=1e-12)
    r1c = learn(d_arrl, Q, R, K0, algorithm="alg1", tol=1e-12, check_stability=False)
    # What sampled quadrature gives: trapezoid on the 0.01 s samples of the same nominal exploration.
    x_nom, u_nom = traj.x[0, 0, :n_nom + 1], traj.u[0, 0, :n_nom + 1]
    rt = learn_safe(trapezoid_data(x_nom, u_nom, cfg["dt"]), Q, R, K0, "alg1", tol=1e-12, check_stability=False)
    sweep = []
    for sub in cfg["integration_sweep"]:
        progress(f"(a) integration-accuracy sweep: Algorithm 1, 5 s, {sub} RK4 substeps per sample")
        tr_s = simulate(sysl, torch.zeros(sysl.n, dtype=s["A"].dtype), dt=cfg["dt"], n_samples=n_nom, substeps=sub,
                        probe=scaled_probe(s["probe_unit"], cfg["probe"]["amplitude"]), K=K0)
        rs = learn_safe(interval_data(tr_s), Q, R, K0, "alg1", tol=1e-12, check_stability=False)
        sweep.append({"substeps": sub, "rel_error_alg1": rel_fro(rs.K, Kst) if not isinstance(rs, Exception) else None,
                      "max_entry_error_pct": float(np.nanmax(entry_error_pct(rs.K, Kst)))
                      if not isinstance(rs, Exception) else None})
    out = {"K_alg1": r1.K, "K_arrl": ra.K, "K_alg2": r2.K, "integration_sweep": sweep,
           "rel_error_alg1": rel_fro(r1.K, Kst), "rel_error_arrl": rel_fro(ra.K, Kst), "rel_error_alg2": rel_fro(r2.K, Kst),
           "rel_error_alg1_on_camouflaged_data": rel_fro(r1c.K, Kst),
           "rel_error_alg1_trapezoid": rel_fro(rt.K, Kst) if not isinstance(rt, Exception) else None,
           "max_entry_error_pct_alg1": float(np.nanmax(entry_error_pct(r1.K, Kst))),
           "max_entry_error_pct_arrl": float(np.nanmax(entry_error_pct(ra.K, Kst))),
           "iterations": {"alg1": r1.iterations, "arrl": ra.iterations, "alg2": r2.iterations},
           "converged": {"alg1": r1.converged, "arrl": ra.converged, "alg2": r2.converged},
           "cond": {"alg1": r1.cond, "arrl": ra.cond, "alg2": r2.cond},
           "rank": {"alg1": [r1.rank, r1.required_rank], "arrl": [ra.rank, ra.required_rank],
                    "alg2": [r2.rank, r2.required_rank]},
           "rank_report": {"nominal": rank_report(d_nom), "arrl": rank_report(d_arrl)},
           "exploration_max_abs": {"nominal": traj.x[0, 0, :n_nom + 1].abs().amax(0),
                                   "arrl": traj.x[1, 0].abs().amax(0)}}
    runs = {"traj": traj, "data": {"nominal": d_nom, "arrl": d_arrl}, "learned": {"nominal": r1, "arrl": ra},
            "x_start": {"nominal": traj.x[0, 0, n_nom], "arrl": traj.x[1, 0, -1]},
            "x_expl": {"nominal": traj.x[0, 0, :n_nom + 1], "arrl": traj.x[1, 0]},
            "t_expl": {"nominal": traj.t[:n_nom + 1], "arrl": traj.t}, "system": sysl}
    return out, runs


# ----------------------------------------------------------------------------------------------- (b) nonlinear
def fit_power_law(sweep, key) -> dict | None:
    """Least-squares fit ``log e = log c + p log a`` over the sweep entries where ``key`` learned."""
    pts = [(e["amplitude"], e[key]) for e in sweep if e[key] is not None]
    if len(pts) < 2:
        return None
    la, le = np.log([q[0] for q in pts]), np.log([q[1] for q in pts])
    p_, c_ = np.polyfit(la, le, 1)
    return {"exponent": float(p_), "coefficient": float(np.exp(c_)), "n_points": len(pts)}


def nonlinear_learning(s, cfg, progress):
    """Learning on the nonlinear grid for a sweep of probe amplitudes ``a``.

    Each amplitude is explored twice, with the probe ``+a p(t)`` and ``-a p(t)`` (same camouflage, both from
    the equilibrium). ``rel_error_*`` use the ``+a`` run alone. ``rel_error_*_antithetic`` use the two runs'
    interval data summed row by row: every term of the data that is odd in ``a`` cancels, which removes the
    leading (order ``a^3``) effect of the quadratic nonlinearity against the ``a^2`` signal, so the
    gain error drops from first to second order in ``a`` (at the price of twice the exploration time).
    """
    plant = s["grid"].reduced_plant()
    amps = list(cfg["nonlinear_amplitudes"])
    n_amp = len(amps)
    T_nl = cfg.get("T_nonlinear", cfg["T_arrl"])
    progress(f"(b) nonlinear grid: batched exploration {T_nl:g} s, amplitudes +-{amps} "
             f"({cfg['substeps_nonlinear']} RK4 substeps)")
    traj, data = explore(plant, s, cfg, amps + [-a for a in amps], cfg["substeps_nonlinear"], T=T_nl)
    n_nom = int(round(cfg["T_nominal"] / cfg["dt"]))
    Q, R, K0, Kst = s["Q"], s["R"], s["K0"], s["K_model"]

    def err(r):
        return rel_fro(r.K, Kst) if not isinstance(r, Exception) else None

    def msg(r):
        return None if not isinstance(r, Exception) else error_text(r)

    sweep, learned = [], {}
    for i, a in enumerate(amps):
        d_nom = pick(data, (0, i), n_nom).without_camouflage_record()
        d_arrl = pick(data, (1, i))
        d_nom_m = pick(data, (0, n_amp + i), n_nom).without_camouflage_record()
        d_arrl_m = pick(data, (1, n_amp + i))
        r1 = learn_safe(d_nom, Q, R, K0, "alg1", tol=1e-12)
        ra = learn_safe(d_arrl, Q, R, K0, "reduced", tol=1e-12)
        r1s = learn_safe(add_rows(d_nom, d_nom_m), Q, R, K0, "alg1", tol=1e-12)
        ras = learn_safe(add_rows(d_arrl, d_arrl_m), Q, R, K0, "reduced", tol=1e-12)
        xmax = traj.x[:, i].abs().amax(-2)                                    # (2, 15)
        e = {"amplitude": a, "rel_error_alg1": err(r1), "rel_error_arrl": err(ra),
             "rel_error_alg1_antithetic": err(r1s), "rel_error_arrl_antithetic": err(ras),
             "error_alg1": msg(r1), "error_arrl": msg(ra), "error_alg1_antithetic": msg(r1s),
             "error_arrl_antithetic": msg(ras),
             "ls_id_error_nominal": float(attacker_id_error(identify_ls(d_nom).A, s["A"])),
             "max_abs_angle_rad": float(xmax[:, :3].max()), "max_abs_omega_rad_s": float(xmax[:, 3:7].max()),
             "max_abs_Efd_pu": float(xmax[:, 11:].max())}
        sweep.append(e)
        learned[a] = {"nominal": r1, "arrl": ra, "data": {"nominal": d_nom, "arrl": d_arrl},
                      "x_start": {"nominal": traj.x[0, i, n_nom], "arrl": traj.x[1, i, -1]}}
    fits = {k: fit_power_law(sweep, k) for k in ("rel_error_alg1", "rel_error_arrl", "rel_error_alg1_antithetic",
                                                  "rel_error_arrl_antithetic")}
    head = PROBE_AMPLITUDE if PROBE_AMPLITUDE in amps else amps[0]
    h = next(e for e in sweep if e["amplitude"] == head)
    ih = amps.index(head)
    # Control: the antithetic pair's rows stacked (not added) leave the odd-order bias in place.
    stacked = learn_safe(IntervalData.cat([pick(data, (0, ih), n_nom), pick(data, (0, n_amp + ih), n_nom)])
                         .without_camouflage_record(), Q, R, K0, "alg1", tol=1e-12)
    out = {"amplitude": head, "rel_error_alg1_antithetic_stacked": err(stacked), "rel_error_alg1": h["rel_error_alg1"], "rel_error_arrl": h["rel_error_arrl"],
           "rel_error_alg1_antithetic": h["rel_error_alg1_antithetic"],
           "rel_error_arrl_antithetic": h["rel_error_arrl_antithetic"],
           "amplitude_sweep": sweep, "scaling_fit": {k: v for k, v in fits.items() if v is not None},
           "substeps": cfg["substeps_nonlinear"], "T_arrl": T_nl}
    runs = {"plant": plant, "learned": learned, "headline": head, "traj": traj}
    return out, runs


# ----------------------------------------------------------------------------------------------- attack
def attack_study(system, A_true, s, cfg, design_runs, progress, label):
    """Covert attack 15-25 s on each design; metrics and detectors. ``design_runs[d]`` has ``data``,
    ``K``, ``x_start``, ``t_start``, ``x_expl``."""
    Q, R = s["Q"], s["R"]
    w = (cfg["T_attack"], cfg["T_end"])
    res, runs = {}, {}
    for d, dr in design_runs.items():
        progress(f"{label}: {d} design, covert attack {w[0]:g}-{w[1]:g} s")
        atk = identify_ls(dr["data"], input="recorded")
        designer = identify_ls(dr["data"], input="total")
        attack = AttackSignal("sines", 4, amplitude=cfg["attack"]["amplitude"], start=cfg["T_attack"],
                              seed=cfg["attack"]["seed"], n_sines=cfg["attack"]["n_sines"],
                              band=tuple(cfg["attack"]["band_rad_s"]))
        cl = simulate_covert_attack(system, dr["x_start"], dr["K"], atk.A, atk.B, attack, t_start=dr["t_start"],
                                    T_end=cfg["T_end"], dt=cfg["dt"], substeps=cfg["feedback_substeps"])
        re = float(residual_energy(cl.t, cl.xbar, cl.xbar_attack_free, w))
        he = float(hidden_energy(cl.t, cl.x_tilde, w))
        r = {"attacker_id_error": float(attacker_id_error(atk.A, A_true)),
             "attacker_id_error_B": float(torch.linalg.matrix_norm(atk.B - s["B"]) / torch.linalg.matrix_norm(s["B"])),
             "attacker_max_real_eig": float(torch.linalg.eigvals(atk.A).real.max()),
             "designer_id_error": float(attacker_id_error(designer.A, A_true)),
             "residual_energy": re, "hidden_energy": he, "residual_to_hidden": re / he if he > 0 else None,
             "attack_cost": float(attack_cost(cl.t, cl.x, cl.u, Q, R, w)),
             "attack_free_cost": float(attack_cost(cl.t, cl.x_attack_free, cl.u_attack_free, Q, R, w)),
             "max_abs_freq_dev_hz_actual": float(cl.x[..., -1 - int(round((w[1] - w[0]) / cfg["dt"])):, 3:7].abs().max()
                                                 / (2 * math.pi)),
             "max_abs_freq_dev_hz_measured": float(
                 (cl.xbar - cl.x_attack_free)[..., 3:7].abs().max() / (2 * math.pi))}
        progress(f"{label}: {d} design, detectors ({cfg['n_calibration_runs']} + {cfg['n_test_runs']} noisy runs)")
        det, traces = design_detectors(cl, designer, dr["K"], dr["x_expl"], cfg, window=(dr["t_start"], cfg["T_end"]))
        r.update(det)
        res[d] = r
        runs[d] = {"cl": cl, "traces": traces}
    return res, runs


def performance_runs(s, K_alg1, K_arrl, substeps=2, T=20.0, kick=0.05):
    """The nonlinear grid after a kick of machine 3's angle, with no control, the PSS K0 and the learned gains."""
    plant = s["grid"].reduced_plant()
    Ks = torch.stack([torch.zeros_like(s["K0"]), s["K0"], K_alg1, K_arrl])
    z0 = torch.zeros(4, 15, dtype=s["A"].dtype)
    z0[:, 1] = kick                                    # delta3 - delta1
    n = int(round(T / DT))
    tr = simulate(plant, z0, dt=DT, n_samples=n, substeps=substeps, K=Ks, integrals=False)
    d23 = tr.x[..., 0] - tr.x[..., 1]                 # delta2 - delta3 deviation
    labels = ["no control (open loop)", f"speed PSS K0 (K_STAB = {K_STAB:g})", "learned K (Alg. 1)",
              "learned K (ARRL)"]
    late = tr.t >= T - 5.0
    stats = {lab: {"max_abs_d23_rad": float(d23[i].abs().max()), "max_abs_d23_last5s_rad": float(d23[i, late].abs().max())}
             for i, lab in enumerate(labels)}
    return tr.t, d23, labels, stats


# ----------------------------------------------------------------------------------------------- main
def acceptance(r: dict) -> dict:
    """The study's acceptance checks (the claims of its report, on the linearised model)."""
    a = r["attack"]
    ia = r["inter_area_damping"]
    worst = max(("rel_error_alg1", "rel_error_arrl"), key=lambda k: r[k])
    z = [ia[k]["damping_ratio"] for k in ("open loop", "PSS K0", "learned K (Alg. 1)")]
    return {
        "learned_gains_exact": check(r[worst] < GAIN_RTOL, f"largest learned-gain error {worst} = {r[worst]:.2e}, "
                                     f"required < {GAIN_RTOL:g}"),
        "inter_area_mode_damped": check(z[0] < 0 < z[1] < z[2], f"inter-area damping ratio open loop {z[0]:+.3f}, "
                                        f"PSS K0 {z[1]:.3f}, learned {z[2]:.3f}; required open < 0 < K0 < learned"),
        "lemma1_nominal_covert": check(a["nominal"]["residual_to_hidden"] < LEMMA1_RATIO, "nominal residual / hidden "
                                       f"energy {a['nominal']['residual_to_hidden']:.2e}, required < {LEMMA1_RATIO:g}"),
        "arrl_attack_visible": check(a["arrl"]["residual_to_hidden"] > VISIBLE_RATIO, "ARRL residual / hidden energy "
                                     f"{a['arrl']['residual_to_hidden']:.3g}, required > {VISIBLE_RATIO:g}"),
        "detector_flags_arrl_only": check(a["arrl"]["detected"] and not a["nominal"]["detected"], "chi-square test on "
                                          f"draw 0 detects the ARRL attack: {yes_no(a['arrl']['detected'])}, the "
                                          f"nominal one: {yes_no(a['nominal']['detected'])}; required yes / no")}


def nonlinear_attack(nl, nl_runs, A, s, cfg, progress):
    """The covert attack on the nonlinear grid with the gains learned there (headline amplitude), if both learned."""
    h = nl_runs["learned"][nl_runs["headline"]]
    if any(isinstance(h[d], Exception) for d in ("nominal", "arrl")):
        return None
    n_nom = int(round(cfg["T_nominal"] / cfg["dt"]))
    i = cfg["nonlinear_amplitudes"].index(nl_runs["headline"])
    tr = nl_runs["traj"]
    runs_nl = {d: {"data": h["data"][d], "K": h[d].K, "x_start": h["x_start"][d],
                   "t_start": cfg["T_nominal"] if d == "nominal" else cfg["T_arrl"],
                   "x_expl": tr.x[0, i, :n_nom + 1] if d == "nominal" else tr.x[1, i]}
               for d in ("nominal", "arrl")}
    return attack_study(nl_runs["plant"], A, s, cfg, runs_nl, progress, "(b) attack, nonlinear")[0]


def main(argv=None):
    args = parse_args(argv)
    set_threads(args.threads)
    keep_freed_memory()
    progress = Progress()
    cfg = config_for(args)
    out = prepare_out(args.out)
    progress(f"building the {cfg['case']} grid, linearisation, LQR reference")
    s = build(cfg)
    grid, A, B, names = s["grid"], s["A"], s["B"], s["names"]
    Kst = s["K_model"]
    res = {"config": cfg, "state_names": names, "A": A, "B": B, "Q": s["Q"], "R": s["R"], "K0": s["K0"],
           "K_model_based": Kst, "K_model_based_torch_vs_control": float((s["K_torch"] - Kst).abs().max()),
           "camouflage_M": s["M"], "camouflage_gamma": s["gamma"],
           "equilibrium_residual": float(torch.linalg.norm(grid.f(0.0, grid.x_eq, torch.zeros(4, dtype=A.dtype))))}
    res["modes"] = mode_list(grid, A, names)
    lin, lin_runs = linear_learning(s, cfg, progress)
    res.update(lin)
    loops = {"open loop": A, "PSS K0": A - B @ s["K0"], "model-based K": A - B @ Kst,
             "learned K (Alg. 1)": A - B @ lin["K_alg1"], "learned K (ARRL)": A - B @ lin["K_arrl"]}
    res["inter_area_damping"] = {k: inter_area(grid, v, names) for k, v in loops.items()}
    res["modes_by_loop"] = {k: [m for m in mode_list(grid, v, names) if m["kind"] != "other"] for k, v in loops.items()}
    res["closed_loop_fastest_pole"] = float(torch.linalg.eigvals(A - B @ Kst).abs().max())
    nl, nl_runs = nonlinear_learning(s, cfg, progress)
    res["nonlinear"] = nl
    # Attack study on the linearised model.
    runs = {d: {"data": lin_runs["data"][d], "K": lin_runs["learned"][d].K, "x_start": lin_runs["x_start"][d],
                "t_start": float(lin_runs["t_expl"][d][-1]), "x_expl": lin_runs["x_expl"][d]}
            for d in ("nominal", "arrl")}
    att, att_runs = attack_study(lin_runs["system"], A, s, cfg, runs, progress, "(a) attack")
    res["attack"] = att
    for key in ("attacker_id_error", "residual_energy", "hidden_energy", "attack_cost", "detected", "detection_time"):
        res[key] = {d: att[d][key] for d in ("nominal", "arrl")}
    if cfg["nonlinear_attack"]:
        nl_att = nonlinear_attack(nl, nl_runs, A, s, cfg, progress)
        if nl_att is not None:
            nl["attack"] = nl_att
    progress("nonlinear performance runs (0.05 rad kick of G3)")
    perf = performance_runs(s, lin["K_alg1"], lin["K_arrl"], substeps=cfg.get("substeps_performance", 2),
                            T=cfg["T_performance"])
    res["performance_nonlinear"] = perf[3]
    progress("figures")
    entry_errors = {"nominal": entry_error_pct(lin["K_alg1"], Kst), "arrl": entry_error_pct(lin["K_arrl"], Kst)}
    captions = figures(out, dict(lin_runs=lin_runs, att_runs=att_runs, perf=perf, entry_errors=entry_errors,
                                 K_model=Kst), res, cfg)
    res["figures"] = list(captions)
    res["acceptance_checks"] = acceptance(res)
    res["runtime_s"] = progress.elapsed()
    write_report(out / "report.md", res, cfg, grid, captions)
    res["provenance"] = provenance()
    write_json(out / "results.json", res)
    progress(f"wrote {out / 'results.json'}, {out / 'report.md'} and {len(captions)} figures")
    return res


if __name__ == "__main__":
    run(main, "kundur")
