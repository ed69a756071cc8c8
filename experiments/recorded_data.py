"""Learning from recorded samples: K error against the sampling rate, the quadrature and the input's hold,
beside the error estimate; and the recorded-data path against the simulator's exact integrals.

    python experiments/recorded_data.py --out results/recorded [--quick] [--seed 0] [--report-only]

Data sources, all independent of the package's simulator:

* ``smooth``: scipy's ``solve_ivp`` (DOP853, rtol 1e-13) dense output of ``x' = A x + B u0(t)`` sampled at
  the rate; the probe ``u0`` is continuous. Quadratures with the probe unknown (``u`` interpolated like a
  state) and known (``probe=`` callable, suffix ``+probe``).
* ``linear``: python-control's ``forced_response`` (exact for an input linear between samples),
  ``input_hold="linear"``; the row ``spline(as smooth)`` integrates the same data with ``input_hold=
  "continuous"`` (the cost of ignoring the hold).
* ``zoh``: exact zero-order-hold discretisation (matrix exponential), ``input_hold="zoh"``.
* ``camouflage``: ``smooth`` with the paper's slowly varying camouflage ``psi = F(t) x`` in the loop
  (``psi`` recorded at the samples, reduced ARRL), and ``linear`` with a constant ``F``.

Plants: the consensus network (printed A, Q = 10 I, R = I, K0 = 0.1 I, x0 of the paper; 4 s) and a random
8-state, 2-input stable plant (arrl_torch.systems.random, Q = I, R = I, K0 = 0; 10 s). Probe:
SumOfSines.random(m, n_sines=20, band=(1, 100) rad/s). Intervals of INTERVAL_S (0.02 s); error
``||K - K_lqr||_F / ||K_lqr||_F`` against control.lqr; estimate: arrl_torch.recorded.recorded_k_error.
The simulator check uses the consensus set-up of the paper (0.01 s intervals, 2 s).

Writes DIR/results.json (rows, rates to reach the target, simulator check) and DIR/report.md (tables).
"""
from __future__ import annotations

import math
import pathlib
import sys
import warnings

import numpy as np
import scipy.integrate
import scipy.linalg
import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from _common import (Progress, complete_folders, keep_freed_memory, make_parser, prepare_out, single_thread,  # noqa: E402
                     write_json)

import control  # noqa: E402

from arrl_torch import ArrlError, SumOfSines, consensus_network, interval_data, learn, simulate  # noqa: E402
from arrl_torch.recorded import recorded_data_versions, recorded_k_error  # noqa: E402
from arrl_torch.signals.camouflage import paper_f  # noqa: E402
from arrl_torch.systems.random import random_stable_matrices  # noqa: E402

TARGET = 1e-6
INTERVAL_S = 0.02
# Exploration lengths: the random plant's 8 slow states need 10 s to be excited well by its 2 inputs
# (condition number of the data matrix 2e5; 2e8 after 2 s, where the error no longer follows the
# quadrature's order).
EXPLORATION_S = {"consensus": 4.0, "random8": 10.0}
RATES = (50, 100, 200, 500, 1000, 2000)
QUICK_RATES = (100, 500)
LEARN = dict(tol=1e-13, max_iter=60)
F_CONSTANT = -0.3           # the constant camouflage psi = F_CONSTANT x of the linear-hold rows


# ------------------------------------------------------------------------------------------------ plants
def plants(seed: int, quick: bool):
    system, setup = consensus_network()
    out = [dict(name="consensus", A=system.A.numpy(), B=system.B.numpy(), Q=setup["Q"].numpy(),
                R=setup["R"].numpy(), K0=setup["K0"].numpy(), x0=setup["x0"].numpy(), seed=seed)]
    if not quick:
        A, B = random_stable_matrices(8, 2, seed=seed + 7)
        g = np.random.default_rng(seed + 8)
        out.append(dict(name="random8", A=A, B=B, Q=np.eye(8), R=np.eye(2), K0=np.zeros((2, 8)),
                        x0=g.standard_normal(8), seed=seed + 9))
    for p in out:
        p["K_lqr"] = control.lqr(p["A"], p["B"], p["Q"], p["R"])[0]
        m = p["B"].shape[1]
        p["probe"] = SumOfSines.random(m, n_sines=20, band=(1.0, 100.0), amplitude=1.0, seed=p["seed"])
        a, w, ph = (z.numpy() for z in (p["probe"].amplitude, p["probe"].freq, p["probe"].phase))
        p["u0"] = (lambda t, a=a, w=w, ph=ph: (a * np.sin(w * np.asarray(t, float)[..., None, None] + ph)).sum(-1))
    return out


# ------------------------------------------------------------------------------------------ data sources
def smooth_record(p, rate, T_end, camouflage=False):
    """solve_ivp dense output; with ``camouflage`` the paper's psi = paper_f(t) x in the loop."""
    A, B, u0 = p["A"], p["B"], p["u0"]
    m = B.shape[1]
    fF = (lambda t: float(paper_f(torch.tensor(t)))) if camouflage else (lambda t: 0.0)

    def f(t, x):
        return A @ x + B @ (u0(t) + fF(t) * x[:m])
    sol = scipy.integrate.solve_ivp(f, (0.0, T_end), p["x0"], method="DOP853", rtol=1e-13, atol=1e-15,
                                    dense_output=True)
    t = np.arange(int(round(T_end * rate)) + 1) / rate
    x = sol.sol(t).T
    u = u0(t)
    psi = np.array([fF(ti) for ti in t])[:, None] * x[:, :m] if camouflage else None
    return t, x, u, psi


def linear_record(p, rate, T_end, F=None):
    """python-control forced_response (input linear between samples); ``F``: constant psi = F x in the loop."""
    A, B, u0 = p["A"], p["B"], p["u0"]
    n, m = B.shape
    Fm = np.zeros((m, n)) if F is None else F * np.eye(m, n)
    t = np.arange(int(round(T_end * rate)) + 1) / rate
    u = u0(t)
    sysc = control.ss(A + B @ Fm, B, np.eye(n), np.zeros((n, m)))
    x = control.forced_response(sysc, t, u.T, p["x0"], return_x=True).states.T
    return t, x, u, (x @ Fm.T if F is not None else None)


def zoh_record(p, rate, T_end):
    """Exact zero-order-hold response: x_{k+1} = Ad x_k + Bd u_k."""
    A, B, u0 = p["A"], p["B"], p["u0"]
    n, m = B.shape
    h = 1.0 / rate
    M = scipy.linalg.expm(np.block([[A, B], [np.zeros((m, n + m))]]) * h)
    Ad, Bd = M[:n, :n], M[:n, n:]
    t = np.arange(int(round(T_end * rate)) + 1) / rate
    u = u0(t)
    x = np.empty((t.size, n))
    x[0] = p["x0"]
    for k in range(t.size - 1):
        x[k + 1] = Ad @ x[k] + Bd @ u[k]
    return t, x, u, None


# ---------------------------------------------------------------------------------------------- one case
def rel_error(K, K_ref) -> float:
    return float(np.linalg.norm(K - K_ref) / np.linalg.norm(K_ref))


def case(p, rec_args, *, rate, quadrature, input_hold="continuous", probe=None, algorithm="alg1", k):
    t, x, u, psi = rec_args
    Q, R, K0 = (torch.as_tensor(p[key]) for key in ("Q", "R", "K0"))
    row = dict(rate_hz=rate, quadrature=quadrature, input_hold=input_hold, probe_known=probe is not None,
               algorithm=algorithm)
    try:
        rec = recorded_data_versions(t, x, u, psi, samples_per_interval=k, quadrature=quadrature,
                                     input_hold=input_hold, probe=probe)
        res = learn(rec.data, Q, R, K0, algorithm=algorithm, check_stability=False, **LEARN)
        est = recorded_k_error(rec, Q, R, K0, algorithm, result=res, **LEARN)
    except ArrlError as exc:          # a hopeless case (e.g. a rank-deficient or garbage data matrix)
        row.update(error=None, estimate=None, failure=f"{type(exc).__name__}: {exc}"[:200])
        return row
    err = rel_error(res.K.numpy(), p["K_lqr"])
    row.update(error=err, estimate=float(est.relative), estimate_parts=est.components, order=rec.order,
               bounded=bool(float(est.relative) >= err), intervals=rec.data.L)
    return row


def study(p, rates, progress):
    k_of = {r: int(round(INTERVAL_S * r)) for r in rates}
    rows = []
    T_end = EXPLORATION_S[p["name"]]
    for rate in rates:
        k = k_of[rate]
        progress(f"{p['name']}: {rate} Hz ({k} samples per {INTERVAL_S} s interval)")
        sm = smooth_record(p, rate, T_end)
        for q in ("trapezoid", "simpson", "spline", "quintic"):
            rows.append(dict(source="smooth", **case(p, sm, rate=rate, quadrature=q, k=k)))
            rows.append(dict(source="smooth", **case(p, sm, rate=rate, quadrature=q, probe=p["probe"], k=k)))
        lin = linear_record(p, rate, T_end)
        for q in ("trapezoid", "simpson", "spline", "quintic"):
            rows.append(dict(source="linear", **case(p, lin, rate=rate, quadrature=q, input_hold="linear", k=k)))
        rows.append(dict(source="linear", **case(p, lin, rate=rate, quadrature="spline", input_hold="continuous", k=k)))
        zo = zoh_record(p, rate, T_end)
        for q in ("trapezoid", "simpson", "spline", "quintic"):
            rows.append(dict(source="zoh", **case(p, zo, rate=rate, quadrature=q, input_hold="zoh", k=k)))
        if p["name"] == "consensus":
            cam = smooth_record(p, rate, T_end, camouflage=True)
            for q in ("spline", "quintic"):
                rows.append(dict(source="camouflage(smooth, paper F(t))",
                                 **case(p, cam, rate=rate, quadrature=q, probe=p["probe"], algorithm="reduced", k=k)))
            cl = linear_record(p, rate, T_end, F=F_CONSTANT)
            for q in ("spline", "quintic"):
                rows.append(dict(source=f"camouflage(linear, F = {F_CONSTANT} I)",
                                 **case(p, cl, rate=rate, quadrature=q, input_hold="linear", algorithm="reduced", k=k)))
    for r in rows:
        r["plant"] = p["name"]
    return rows


def rate_to_reach(rows, target=TARGET):
    """Per (plant, source, method): the lowest tabulated rate with error <= target, and the log-log
    interpolated rate between it and the previous rate."""
    out = {}
    keyf = (lambda r: (r["plant"], r["source"], label(r)))
    groups = {}
    for r in rows:
        groups.setdefault(keyf(r), []).append(r)
    for key, rs in groups.items():
        rs = sorted(rs, key=lambda r: r["rate_hz"])
        hit = None
        for i, r in enumerate(rs):
            if r["error"] is not None and r["error"] <= target:
                hit = i
                break
        entry = {"first_rate_hz": None, "interpolated_rate_hz": None}
        if hit is not None:
            entry["first_rate_hz"] = rs[hit]["rate_hz"]
            prev = rs[hit - 1] if hit > 0 else None
            if prev is not None and prev["error"] is not None and prev["error"] > target:
                l0, l1 = math.log(prev["rate_hz"]), math.log(rs[hit]["rate_hz"])
                e0, e1 = math.log(prev["error"]), math.log(max(rs[hit]["error"], 1e-300))
                entry["interpolated_rate_hz"] = math.exp(l0 + (math.log(target) - e0) * (l1 - l0) / (e1 - e0))
            else:
                entry["interpolated_rate_hz"] = rs[hit]["rate_hz"]
        out["|".join(key)] = entry
    return out


def label(r) -> str:
    s = r["quadrature"]
    if r.get("probe_known"):
        s += "+probe"
    if r["source"] == "linear" and r["input_hold"] == "continuous":
        s += "(as smooth)"
    return s


# ------------------------------------------------------------------------------- simulator cross-check
def simulator_check(rates, progress):
    """Consensus set-up of the paper: simulate() at each rate (exact integrals, RK4), learn from
    interval_data; then the recorded path on the same samples only (probe known), same intervals."""
    system, setup = consensus_network()
    Q, R, K0, x0 = setup["Q"], setup["R"], setup["K0"], setup["x0"]
    probe = SumOfSines.random(6, n_sines=20, band=(1.0, 100.0), amplitude=1.0, seed=0)
    out = []
    for rate in rates:
        k = int(round(0.01 * rate))
        if k < 1:
            continue
        progress(f"simulator check: {rate} Hz")
        traj = simulate(system, x0, dt=1.0 / rate, n_samples=int(round(2.0 * rate)), substeps=max(1, 4000 // rate),
                        probe=probe)
        K_sim = learn(interval_data(traj, samples_per_interval=k), Q, R, K0, algorithm="alg1", **LEARN).K
        row = dict(rate_hz=rate, samples_per_interval=k)
        for q in ("spline", "quintic"):
            rec = recorded_data_versions(traj.t, traj.x, traj.u, samples_per_interval=k, quadrature=q, probe=probe)
            res = learn(rec.data, Q, R, K0, algorithm="alg1", **LEARN)
            est = recorded_k_error(rec, Q, R, K0, "alg1", result=res, **LEARN)
            row[q] = dict(diff_to_simulator=float(torch.linalg.matrix_norm(res.K - K_sim) / torch.linalg.matrix_norm(K_sim)),
                          estimate=float(est.relative))
        out.append(row)
    return out


# ------------------------------------------------------------------------------------------------ report
def fmt(v) -> str:
    return "-" if v is None else f"{v:.1e}"


def report(rows, reach, sim, cfg) -> str:
    lines = ["# Learning from recorded samples: K error against the sampling rate", "",
             f"Relative K error ||K - K_lqr||_F / ||K_lqr||_F (control.lqr) and, in brackets, the estimate of "
             f"arrl_torch.recorded.recorded_k_error. Intervals of {INTERVAL_S} s; exploration {EXPLORATION_S} s, probe "
             f"SumOfSines.random(m, 20 sines, 1-100 rad/s). `+probe`: the probe passed as a callable (known between "
             f"samples). `*`: the estimate is below the true error.", ""]
    for plant in dict.fromkeys(r["plant"] for r in rows):
        for source in dict.fromkeys(r["source"] for r in rows if r["plant"] == plant):
            rs = [r for r in rows if r["plant"] == plant and r["source"] == source]
            methods = list(dict.fromkeys(label(r) for r in rs))
            rates = sorted({r["rate_hz"] for r in rs})
            lines += [f"## {plant}, {source}", "", "| rate (Hz) | " + " | ".join(methods) + " |",
                      "|---" * (len(methods) + 1) + "|"]
            for rate in rates:
                cells = []
                for mth in methods:
                    r = next((r for r in rs if r["rate_hz"] == rate and label(r) == mth), None)
                    if r is None or r["error"] is None:
                        cells.append("fails")
                    else:
                        star = "" if r["bounded"] else "*"
                        cells.append(f"{fmt(r['error'])} ({fmt(r['estimate'])}{star})")
                lines.append(f"| {rate} | " + " | ".join(cells) + " |")
            reach_cells = []
            for mth in methods:
                e = reach.get(f"{plant}|{source}|{mth}")
                v = e and e["interpolated_rate_hz"]
                reach_cells.append("> max" if not v else f"{v:.0f}")
            lines += [f"| reaches {TARGET:g} at (Hz) | " + " | ".join(reach_cells) + " |", ""]
    lines += ["## The recorded-data path against the simulator's exact integrals", "",
              "Consensus set-up of the paper (2 s, 0.01 s intervals, probe seed 0): simulate() at the rate (exact "
              "interval integrals), K from interval_data; the recorded path on the same samples (probe known). "
              "Relative difference of the gains (estimate in brackets).", "",
              "| rate (Hz) | spline | quintic |", "|---|---|---|"]
    for r in sim:
        lines.append(f"| {r['rate_hz']} | {fmt(r['spline']['diff_to_simulator'])} ({fmt(r['spline']['estimate'])}) | "
                     f"{fmt(r['quintic']['diff_to_simulator'])} ({fmt(r['quintic']['estimate'])}) |")
    lines += ["", "How often the estimate bounds the true error (`*` above marks the misses):", ""]
    for label_, keep in bound_groups():
        sel = [r for r in rows if r["error"] is not None and keep(r)]
        ok = sum(r["bounded"] for r in sel)
        lines.append(f"* {label_}: {ok} of {len(sel)}")
    lines += ["", f"Configuration: {cfg}", ""]
    return "\n".join(lines)


# Errors below this are the data's own floor (solve_ivp at rtol 1e-13, the learner's tolerance, rounding
# amplified by the data matrix's condition number), which the quadrature estimate does not cover.
DATA_FLOOR = 1e-9
# Above this the estimate says itself that it is unreliable (arrl_torch.recorded.UNRELIABLE_ESTIMATE).
UNRELIABLE = 0.1


def mismatched(r) -> bool:
    """The declared hold is not what the data did (forced_response data integrated as smooth)."""
    return r["source"] == "linear" and r["input_hold"] == "continuous"


def bound_groups():
    return [("all cases", lambda r: True),
            ("hold declared as in the data", lambda r: not mismatched(r)),
            (f"... and true error above the data floor {DATA_FLOOR:g} and estimate below {UNRELIABLE:g} (the "
             f"estimate's domain)", lambda r: not mismatched(r) and r["error"] > DATA_FLOOR
             and r["estimate"] < UNRELIABLE)]


def main(argv=None):
    parser = make_parser(__doc__.splitlines()[0], default_out="results/recorded")
    parser.add_argument("--report-only", action="store_true", help="re-render DIR/report.md from DIR/results.json")
    args = parser.parse_args(argv)
    single_thread()
    keep_freed_memory()
    out = prepare_out(args.out)
    if args.report_only:
        import json
        r = json.loads((out / "results.json").read_text())
        (out / "report.md").write_text(report(r["rows"], r["rate_to_reach_target"], r["simulator_check"], r["config"]))
        return
    progress = Progress()
    if args.quick:
        EXPLORATION_S["consensus"] = 2.0
    rates = QUICK_RATES if args.quick else RATES
    cfg = dict(quick=args.quick, seed=args.seed, rates=list(rates), interval_s=INTERVAL_S,
               exploration_s=EXPLORATION_S, target=TARGET, learn=LEARN)
    rows = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for p in plants(args.seed, args.quick):
            rows += study(p, rates, progress)
    reach = rate_to_reach(rows)
    sim = simulator_check((1000,) if args.quick else (100, 200, 500, 1000, 2000), progress)
    bounds = {label_: dict(bounded=sum(r["bounded"] for r in rows if r["error"] is not None and keep(r)),
                           cases=sum(1 for r in rows if r["error"] is not None and keep(r)))
              for label_, keep in bound_groups()}
    write_json(out / "results.json", dict(config=cfg, rows=rows, rate_to_reach_target=reach, simulator_check=sim,
                                          estimate_bounds=bounds, elapsed_s=progress.elapsed()))
    (out / "report.md").write_text(report(rows, reach, sim, cfg))
    progress(f"wrote {out / 'results.json'} and {out / 'report.md'}")


if __name__ == "__main__":
    main()
    complete_folders()
