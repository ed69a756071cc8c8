"""Random plants: accuracy, conditioning, iterations and time of Algorithm 1, Algorithm 2 and the reduced ARRL.

    python experiments/random_plants.py --out DIR [--quick] [--backend serial|ray] [--workers N]
        [--address ADDR] [--threads T] [--seed S] [--plants-per-task K] [--no-early-ray]

Grid: n in (2, 4, 8, 16, 32), m in {1, n/4, n/2, n}; stable and unstable plants; camouflage none, the
paper's family (F(t) = f(t) [I_m 0]) or a generic full one (F(t) = sin(1.3 t) G1 + cos(2.9 t) G2);
without camouflage Algorithm 1 runs, with camouflage Algorithm 2, the reduced ARRL, and Algorithm 1 as
a learner that ignores the camouflage record; on every data set also the certainty-equivalent learner
(``ce``: least-squares model from the learner's total-input record, then lqr; docs/theory.md, section 13). One cell = one (plant, camouflage, algorithm).

Plants (arrl_torch.systems.random): Gaussian A / sqrt(n) shifted to spectral abscissa -0.5 (stable) or
+0.3 (unstable), B Gaussian / sqrt(m); Q = I, R = I; reference K* = R^-1 B' X from scipy's CARE solver
(scipy.linalg.solve_continuous_are: what control.lqr computes when slycot is absent, bit for bit; calling
scipy directly spares every worker the import of control, seconds of CPU). The plant, probe,
initial state and camouflage matrices come from the plant's seed, derived like every cell seed
(SeedSequence of the hash of (n, m, plant, draw)), so every algorithm and camouflage family sees the
same plant; the algorithms are deterministic, so the cell's own seed is recorded but not used.

Initial gain: K0 = 0 for stable plants; for unstable plants the LQR gain (arrl_torch.lqr, Q = I, R = I)
of a 10 % wrong model, A + 0.1 ||A|| E_A and B + 0.1 ||B|| E_B with random unit-norm E (halved until
A - B K0 is Hurwitz; the column k0_model_error says how wrong the model was). K0 is applied during
exploration (u = u0 - K0 x) and starts the policy iteration.

Camouflage scale (the ISS bound, docs/theory.md, section 7): sup_t ||F(t)||_2 <= gamma with
gamma = min(0.3 (sqrt 2 + 0.02), 1 / (4 ||P_e B||_2)), P_e the Lyapunov matrix of the exploration
closed loop (A_e' P_e + P_e A_e = -I, A_e = A - B K0): half the bound under which x'P_e x proves the
camouflaged exploration stable.

Exploration (as tests/test_learn.py, so the rank condition holds): probe SumOfSines.random(m,
n_sines=max(20, 2n), band=(0.1, 10) rad/s), x0 ~ N(0, I), L = 2 (n(n+1)/2 + nm) intervals of T = 0.1 s
(twice the unknowns of Algorithm 1 and the reduced ARRL; at least n(n+1)/2 + 2nm, the count of
Algorithm 2), RK4 with 10 steps per interval, exact interval integrals. Every trajectory of a task
(same n, m) is one batched simulation.

Errors of the library (RankConditionError, StabilityError, ...) are data: the cell records the class in
the column "error" (empty string when the algorithm returned a gain).

Writes DIR/table.jsonl (one row per cell: parameters, seed, results), DIR/results.json, DIR/report.md,
DIR/error_vs_size.png, DIR/error_vs_cond.png, DIR/time_vs_n.png and the resumable store DIR/sweep/
(re-running with the same DIR computes only missing cells).

With --backend ray on a local instance (no --address, no RAY_ADDRESS) the script starts Ray before its
imports of torch, the package and matplotlib, which run meanwhile in a thread (experiments/_ray_early.py);
results.json records the seconds under timings.early_ray; --no-early-ray starts Ray later, from the
backend, as the other scripts do. The table does not depend on the backend.
"""
from __future__ import annotations

import argparse
import math
import os
import pathlib
import statistics
import sys
import time
from collections import Counter, defaultdict

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
if __name__ == "__main__":
    # --backend ray on a local instance: Ray starts while this thread's imports below run in another thread
    from _ray_early import boot_local_ray
    EARLY_RAY = boot_local_ray(sys.argv[1:], ("numpy", "torch", "scipy.linalg", "arrl_torch", "_common", "_plots",
                                              "arrl_torch.sweep", "arrl_torch.systems.random"),
                               worker_modules=("arrl_torch.sweep.backends", "scipy.linalg"))
else:
    EARLY_RAY = None

import numpy as np  # noqa: E402
import torch  # noqa: E402

from _common import keep_freed_memory, pyplot  # noqa: E402
from _lqr_ref import lqr_gain  # noqa: E402
from _plots import PNG_OPTIONS, tight_layout  # noqa: E402

from arrl_torch import (ArrlError, FunctionCamouflage, IntervalData, LinearSystem, ShapeError, SumOfSines,  # noqa: E402
                        interval_data, learn, learn_certainty_equivalent, lqr, paper_gamma, simulate)
from arrl_torch.signals import paper_f  # noqa: E402
from arrl_torch.learn import RANK_RTOL  # noqa: E402
from arrl_torch.sweep import (Grid, RayBackend, RunFolder, Sweep, cell_seed, make_backend, run_sweep,  # noqa: E402
                              write_table)
from arrl_torch.systems.random import random_stable_matrices, random_unstable_matrices  # noqa: E402

STUDY, VERSION = "random_plants", "1"
SIZES = (2, 4, 8, 16, 32)
QUICK_SIZES = (2, 4)
PLANTS = ("stable", "unstable")
CAMOUFLAGES = ("none", "paper", "generic")
ALGORITHMS = {"none": ("alg1", "ce"), "paper": ("alg1", "alg2", "reduced", "ce"),
              "generic": ("alg1", "alg2", "reduced", "ce")}
LABELS = {"alg1": "Algorithm 1", "alg2": "Algorithm 2", "reduced": "reduced ARRL",
          "alg1_ignoring": "Algorithm 1 ignoring the camouflage record",
          "ce": "certainty equivalent (LS model, then lqr)"}
DT, SUBSTEPS = 0.1, 10                 # interval T = 0.1 s, RK4 step 0.01 s
BAND = (0.1, 10.0)                     # probe band, rad/s
K0_MODEL_ERROR = 0.1                   # relative error of the model behind the unstable plants' K0
GENERIC_FREQS = (1.3, 2.9)             # rad/s of the generic camouflage's two terms
VOLATILE = ("learn_s", "sim_s")        # timings: differ between runs, excluded when tables are compared


def draws_for(n: int, quick: bool) -> int:
    """Plants per (n, m, stable/unstable): fewer for the large sizes (each costs minutes of CPU)."""
    if quick:
        return 1
    return {2: 4, 4: 4, 8: 3, 16: 2, 32: 1}[n]


def inputs_for(n: int, large: bool = False) -> tuple:
    """m in {1, n/4, n/2, n} (duplicates dropped); at n = 32 only m in {1, 8} unless ``large``: one (32, 32)
    plant takes about 450 s of CPU here (measured on a loaded machine), more than the rest of the grid."""
    ms = (1, n // 4, n // 2, n) if (n < 32 or large) else (1, n // 4)
    return tuple(dict.fromkeys(m for m in ms if m >= 1))


def make_grid(quick: bool, large: bool = False) -> Grid:
    sizes = QUICK_SIZES if quick else SIZES
    return Grid.product(n=sizes, m=lambda c: inputs_for(c["n"], large), plant=PLANTS,
                        draw=lambda c: range(draws_for(c["n"], quick)), camouflage=CAMOUFLAGES,
                        algorithm=lambda c: ALGORITHMS[c["camouflage"]])


def n_intervals(n: int, m: int) -> int:
    return 2 * (n * (n + 1) // 2 + n * m)


def cell_cost(p: dict) -> float:
    """Rough seconds: the simulation (shared by a task's trajectories) and the least-squares factorisation."""
    n, m = p["n"], p["m"]
    L = n_intervals(n, m)
    d = n * (n + 1) + n * m * (2 if p["algorithm"] == "alg2" else 1)
    return L * (SUBSTEPS * 1e-3 / 7) + 2.0 * L * d * d / 3e9


# ---------------------------------------------------------------------------------------------------
# The cell (batched): everything below runs in worker processes and depends only on its arguments.

def _plant(n: int, m: int, kind: str, seed: int):
    """A, B (numpy), K0 (numpy, zeros for stable plants), the K0 model error, and the exploration closed loop."""
    if kind == "stable":
        A, B = random_stable_matrices(n, m, seed)
        return A, B, np.zeros((m, n)), None
    A, B = random_unstable_matrices(n, m, seed)
    g = np.random.default_rng([seed, 1])
    EA, EB = g.standard_normal((n, n)), g.standard_normal((n, m))
    EA /= np.linalg.norm(EA, 2)
    EB /= np.linalg.norm(EB, 2)
    eps = K0_MODEL_ERROR
    I_n, I_m = torch.eye(n, dtype=torch.float64), torch.eye(m, dtype=torch.float64)
    for _ in range(6):
        A_hat = A + eps * np.linalg.norm(A, 2) * EA
        B_hat = B + eps * np.linalg.norm(B, 2) * EB
        K0 = lqr(torch.tensor(A_hat), torch.tensor(B_hat), I_n, I_m).K.numpy()
        if np.linalg.eigvals(A - B @ K0).real.max() < 0:
            return A, B, K0, eps
        eps /= 2
    K0 = lqr(torch.tensor(A), torch.tensor(B), I_n, I_m).K.numpy()
    return A, B, K0, 0.0


def _iss_gamma(A_e: np.ndarray, B: np.ndarray) -> float:
    import scipy.linalg as sla
    P = sla.solve_continuous_lyapunov(A_e.T, -np.eye(A_e.shape[0]))
    return float(min(paper_gamma(), 0.25 / np.linalg.norm(P @ B, 2)))


def _reference_gain(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """K* = R^-1 B' X, X the stabilising solution of the CARE with Q = I, R = I (SciPy, independent of arrl_torch)."""
    n, m = B.shape
    return lqr_gain(A, B, np.eye(n), np.eye(m), scipy=True)


def _element(data: IntervalData, j: int) -> IntervalData:
    return IntervalData(**{k: (v[j] if isinstance(v, torch.Tensor) else v) for k, v in vars(data).items()})


def _learn_one(data, K0, algorithm, A, B, K_star) -> dict:
    n, m = A.shape[0], B.shape[1]
    out = dict(rel_error=None, stabilizing=None, cond=None, iterations=None, converged=None, residual=None,
               rank=None, required_rank=None, error="", error_message="")
    I_n, I_m = torch.eye(n, dtype=torch.float64), torch.eye(m, dtype=torch.float64)
    t0 = time.perf_counter()
    try:
        if algorithm == "ce":
            res = learn_certainty_equivalent(data, I_n, I_m)
        else:
            res = learn(data, I_n, I_m, torch.tensor(K0), algorithm=algorithm)
    except (ArrlError, torch.linalg.LinAlgError) as exc:        # library errors are results of the study
        out.update(error=type(exc).__name__, error_message=str(exc)[:240], learn_s=time.perf_counter() - t0)
        return out
    out["learn_s"] = time.perf_counter() - t0
    K = res.K.numpy()
    if np.isfinite(K).all():
        out["rel_error"] = float(np.linalg.norm(K - K_star) / np.linalg.norm(K_star))
        out["stabilizing"] = bool(np.linalg.eigvals(A - B @ K).real.max() < 0)
    else:
        out["stabilizing"] = False
    if algorithm == "ce":           # no iteration: the fit's residual, rank and condition number of [Ix Iv]
        out.update(cond=float(res.cond), iterations=0, converged=True, residual=float(res.residual.max()),
                   rank=int(res.rank), required_rank=int(res.required_rank))
        return out
    out.update(cond=float(res.cond), iterations=int(res.iterations), converged=bool(res.converged),
               residual=float(res.residual.max()), rank=int(res.rank), required_rank=int(res.required_rank))
    return out


def cell_batch(params: list, seeds: list) -> list:
    """Cells of one (n, m): simulate every distinct (plant, camouflage) once, batched; learn per cell."""
    keep_freed_memory()                       # (in a Ray worker, its first cell sets it)
    n, m = params[0]["n"], params[0]["m"]
    if any((p["n"], p["m"]) != (n, m) for p in params):
        raise ShapeError(f"cell_batch: cells of one task must share (n, m), got {[(p['n'], p['m']) for p in params]}")
    plants, trajs = {}, []
    for p in params:
        pk = (p["plant"], p["draw"])
        if pk not in plants:
            pseed = cell_seed({"n": n, "m": m, "plant": p["plant"], "draw": p["draw"]})
            A, B, K0, eps = _plant(n, m, p["plant"], pseed)
            plants[pk] = dict(seed=pseed, A=A, B=B, K0=K0, eps=eps, K_star=_reference_gain(A, B),
                              gamma=_iss_gamma(A - B @ K0, B))
        tk = (pk, p["camouflage"])
        if tk not in trajs:
            trajs.append(tk)
    b = len(trajs)
    L = n_intervals(n, m)
    A = torch.tensor(np.stack([plants[pk]["A"] for pk, _ in trajs]))
    B = torch.tensor(np.stack([plants[pk]["B"] for pk, _ in trajs]))
    K0 = torch.tensor(np.stack([plants[pk]["K0"] for pk, _ in trajs]))
    probes = [SumOfSines.random(m, n_sines=max(20, 2 * n), band=BAND, seed=plants[pk]["seed"])
              for pk, _ in trajs]
    probe = SumOfSines(torch.stack([q.amplitude for q in probes]), torch.stack([q.freq for q in probes]),
                       torch.stack([q.phase for q in probes]))
    x0 = torch.tensor(np.stack([np.random.default_rng([plants[pk]["seed"], 2]).standard_normal(n)
                                for pk, _ in trajs]))
    # Camouflage coefficients per trajectory: F_j(t) = f(t) Mp_j + sin(w1 t) G1_j + cos(w2 t) G2_j; zero
    # rows for "none" (psi = 0 exactly, and the record is dropped before learning).
    Mp, G1, G2, gam = np.zeros((b, m, n)), np.zeros((b, m, n)), np.zeros((b, m, n)), np.zeros(b)
    for j, (pk, cam) in enumerate(trajs):
        g = plants[pk]["gamma"]
        if cam == "paper":
            Mp[j] = g / paper_gamma() * np.eye(m, n)            # sup |f| ||[I 0]|| = paper_gamma
        elif cam == "generic":
            r = np.random.default_rng([plants[pk]["seed"], 3])
            H1, H2 = r.standard_normal((m, n)), r.standard_normal((m, n))
            s = g / (np.linalg.norm(H1, 2) + np.linalg.norm(H2, 2))   # ||F(t)|| <= s (||H1|| + ||H2||) = gamma
            G1[j], G2[j] = s * H1, s * H2
        gam[j] = g if cam != "none" else 0.0
    G = torch.tensor(np.stack([Mp, G1, G2], -1))                       # (b, m, n, 3)
    w = torch.tensor([0.0, GENERIC_FREQS[0], GENERIC_FREQS[1]], dtype=torch.float64)
    shift = torch.tensor([0.0, 0.0, math.pi / 2], dtype=torch.float64)    # cos(w t) = sin(w t + pi / 2)

    def coefficients(t):                                                   # (f(t), sin(w1 t), cos(w2 t))
        return torch.cat([paper_f(t).reshape(1), torch.sin(w[1:] * t + shift[1:])])

    cam_fn = FunctionCamouflage(lambda t: G @ coefficients(t), m, n)
    t0 = time.perf_counter()
    data, x_max = _explore(LinearSystem(A, B), x0, probe, cam_fn, K0, L)
    sim_s = (time.perf_counter() - t0) / b
    out = []
    for p in params:
        pk = (p["plant"], p["draw"])
        j = trajs.index((pk, p["camouflage"]))
        d = _element(data, j)
        if p["camouflage"] == "none":
            d = d.without_camouflage_record()
        pl = plants[pk]
        r = _learn_one(d, pl["K0"], p["algorithm"], pl["A"], pl["B"], pl["K_star"])
        r.update(plant_seed=pl["seed"], L=L, gamma=float(gam[j]), k0_model_error=pl["eps"],
                 open_loop_abscissa=float(np.linalg.eigvals(pl["A"]).real.max()),
                 exploration_abscissa=float(np.linalg.eigvals(pl["A"] - pl["B"] @ pl["K0"]).real.max()),
                 K_star_norm=float(np.linalg.norm(pl["K_star"])), x_max=float(x_max[j]), sim_s=sim_s, batch=b)
        out.append(r)
    return out


def _explore(system, x0, probe, camouflage, K0, L):
    """Simulate ``L`` intervals of ``DT`` and return (interval data, max |x| per trajectory)."""
    tr = simulate(system, x0, dt=DT, n_samples=L, substeps=SUBSTEPS, probe=probe, camouflage=camouflage, K=K0)
    x_max = tr.x.abs().flatten(-2).amax(-1)
    return interval_data(tr), x_max.numpy()


def plants_per_task(n: int) -> int:
    """Plants stacked in one task: all of them up to n = 8 (the simulation's cost is per time step, nearly
    independent of the batch), 2 at n = 16, 1 at n = 32 (so that no task holds much of the grid's work)."""
    return 8 if n <= 8 else 2 if n <= 16 else 1


def make_sweep(quick: bool, seed: int, per_task=None, large: bool = False) -> Sweep:
    def task_size(shape):
        n, m = shape
        return 7 * (per_task or plants_per_task(n))   # 7 cells per plant: 1 + 3 + 3 (camouflage x algorithm)
    return Sweep(STUDY, make_grid(quick, large), cell_batch=cell_batch, shape=("n", "m"), task_size=task_size,
                 root_seed=seed, version=VERSION, volatile=VOLATILE, cost=cell_cost,
                 meta={"dt": DT, "substeps": SUBSTEPS, "band": list(BAND), "k0_model_error": K0_MODEL_ERROR})


# ---------------------------------------------------------------------------------------------------
# Summaries, figures, report (driver side).

def kind_of(r: dict) -> str:
    """alg1 / alg2 / reduced, and alg1_ignoring for Algorithm 1 on camouflaged data."""
    return "alg1_ignoring" if r["algorithm"] == "alg1" and r["camouflage"] != "none" else r["algorithm"]


def _q(v, f=".2e"):
    return "n/a" if v is None else format(v, f)


def summarize(rows: list, failures: list) -> dict:
    by = defaultdict(list)
    for r in rows:
        by[(kind_of(r), r["n"])].append(r)
    headline = []
    for (kind, n), rs in sorted(by.items(), key=lambda kv: (list(LABELS).index(kv[0][0]), kv[0][1])):
        ok = [r["rel_error"] for r in rs if r["error"] == "" and r["rel_error"] is not None]
        errs = Counter(r["error"] for r in rs if r["error"])
        headline.append(dict(algorithm=kind, n=n, cells=len(rs), learned=len(ok),
                             median_rel_error=statistics.median(ok) if ok else None,
                             worst_rel_error=max(ok) if ok else None,
                             stabilizing=sum(1 for r in rs if r["stabilizing"]),
                             not_converged=sum(1 for r in rs if r["converged"] is False),
                             failures=dict(sorted(errs.items()))))
    counts = defaultdict(Counter)
    for r in rows:
        counts[kind_of(r)][r["error"] or "none"] += 1
    by_nm = defaultdict(list)
    for r in rows:
        if kind_of(r) in ("alg1", "reduced"):
            by_nm[(r["n"], r["m"])].append(r)
    per_nm = []
    for (n, m), rs in sorted(by_nm.items()):
        ok = [r for r in rs if r["error"] == ""]
        conds = [r["cond"] for r in ok if r["cond"]]
        per_nm.append(dict(n=n, m=m, cells=len(rs), learned=len(ok),
                           median_rel_error=statistics.median(r["rel_error"] for r in ok) if ok else None,
                           median_cond=statistics.median(conds) if conds else None,
                           failures=dict(sorted(Counter(r["error"] for r in rs if r["error"]).items()))))
    return dict(headline=headline, per_size_and_inputs=per_nm,
                failure_counts={k: dict(sorted(v.items())) for k, v in counts.items()},
                task_failures=[{k: f[k] for k in ("n", "m", "plant", "draw", "camouflage", "algorithm", "seed",
                                                  "error_type", "error_message", "attempts")} for f in failures])


STYLE = {"alg1": ("C0", "o"), "alg2": ("C1", "s"), "reduced": ("C2", "^"), "alg1_ignoring": ("C7", "x"),
         "ce": ("C3", "D")}


def plot_error_vs_size(rows, path_fn):
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for kind in ("alg1", "alg2", "reduced"):
        c, mk = STYLE[kind]
        sel = [r for r in rows if kind_of(r) == kind and r["rel_error"] is not None]
        ns = sorted({r["n"] for r in sel})
        med = [statistics.median(r["rel_error"] for r in sel if r["n"] == n) for n in ns]
        worst = [max(r["rel_error"] for r in sel if r["n"] == n) for n in ns]
        axes[0].plot(ns, med, color=c, marker=mk, label=f"{LABELS[kind]}, median")
        axes[0].plot(ns, worst, color=c, marker=mk, ls="--", alpha=0.6, label=f"{LABELS[kind]}, worst")
        ratio = [r["m"] / r["n"] for r in sel]
        axes[1].scatter(ratio, [r["rel_error"] for r in sel], s=[8 + 3 * r["n"] for r in sel], color=c,
                        marker=mk, alpha=0.5, label=LABELS[kind])
    axes[0].set_xscale("log", base=2)
    axes[0].set_xlabel("state dimension n")
    axes[0].set_title("over all m, plants and camouflage families", fontsize=9)
    axes[1].set_xscale("log", base=2)
    axes[1].set_xlabel("inputs per state m / n (marker size grows with n)")
    axes[1].set_title("every learned gain", fontsize=9)
    for ax in axes:
        ax.set_yscale("log")
        ax.set_ylabel("relative gain error ||K - K*||_F / ||K*||_F")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    tight_layout(fig)
    return fig


def plot_error_vs_cond(rows):
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    allc = []
    for kind in ("alg1", "alg2", "reduced"):
        c, mk = STYLE[kind]
        sel = [r for r in rows if kind_of(r) == kind and r["rel_error"] is not None and r["cond"]]
        allc += [r["cond"] for r in sel]
        ax.scatter([r["cond"] for r in sel], [r["rel_error"] for r in sel], color=c, marker=mk, s=14, alpha=0.6,
                   label=LABELS[kind])
    if allc:
        xs = np.logspace(np.log10(min(allc)), np.log10(max(allc)), 20)
        ratio = statistics.median(r["rel_error"] / r["cond"] for r in rows
                                  if kind_of(r) != "alg1_ignoring" and r["rel_error"] and r["cond"])
        ax.plot(xs, 1e-15 * xs, "k:", lw=1, label="cond x 1e-15 (float64 rounding of the data)")
        ax.plot(xs, ratio * xs, "k--", lw=1, label=f"cond x {ratio:.0e} (median error / cond)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("condition number of the iteration matrix at K0 (dimensionless)")
    ax.set_ylabel("relative gain error ||K - K*||_F / ||K*||_F")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    tight_layout(fig)
    return fig


def plot_time_vs_n(rows):
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    for kind in ("alg1", "alg2", "reduced"):
        c, mk = STYLE[kind]
        sel = [r for r in rows if kind_of(r) == kind and r["error"] == "" and r.get("learn_s") is not None]
        ns = sorted({r["n"] for r in sel})
        ax.plot(ns, [statistics.median(r["learn_s"] for r in sel if r["n"] == n) for n in ns], color=c, marker=mk,
                label=f"learn, {LABELS[kind]} (median over m)")
        ax.plot(ns, [max(r["learn_s"] for r in sel if r["n"] == n) for n in ns], color=c, marker=mk, ls="--",
                alpha=0.5, label=f"learn, {LABELS[kind]} (slowest cell)")
    sim = [r for r in rows if r.get("sim_s") is not None]
    ns = sorted({r["n"] for r in sim})
    ax.plot(ns, [statistics.median(r["sim_s"] for r in sim if r["n"] == n) for n in ns], color="k", marker="d",
            label="simulation per trajectory (batched, amortised)")
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("state dimension n")
    ax.set_ylabel("wall time per cell (s, one thread)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    tight_layout(fig)
    return fig


def write_report(run, results, summary):
    sw, prov = results["sweep"], results["provenance"]
    cmd = " ".join(results["command"])
    lines = [
        "# Random plants: Algorithm 1, Algorithm 2 and the reduced ARRL", "",
        f"Command: `{cmd}`. Backend {sw['backend']} ({sw['workers']} workers, {prov['threads']} torch thread(s) "
        f"each); {sw['cells_total']} cells: {sw['cells_computed']} computed, {sw['cells_reused']} reused from the "
        f"store, {sw['failures']} task failures; wall time {results['timings']['total_s']:.1f} s (load average "
        f"{results['load_average']['start'][0]:.2f} at the start, {results['load_average']['end'][0]:.2f} at the end; "
        f"timings are wall times and grow with the machine's load).", "",
        "Set-up: see the docstring of `experiments/random_plants.py` (plants, K0 from a 10 % wrong model for "
        "unstable plants, camouflage scaled to half its quadratic-stability bound, L = 2 (n(n+1)/2 + nm) "
        "intervals of 0.1 s, exact RK4 interval integrals). Relative error ||K - K*||_F / ||K*||_F against "
        "the gain of the stabilising CARE solution (`scipy.linalg.solve_continuous_are`, as `control.lqr`); a "
        "gain is stabilising when max Re eig(A - B K) < 0.", "",
        "## Gain error per size (learned gains only)", "",
        "| algorithm | n | cells | learned | median error | worst error | stabilising | not converged | "
        "failures by class |", "|---|---|---|---|---|---|---|---|---|"]
    for h in summary["headline"]:
        fails = ", ".join(f"{k} {v}" for k, v in h["failures"].items()) or "-"
        lines.append(f"| {LABELS[h['algorithm']]} | {h['n']} | {h['cells']} | {h['learned']} | "
                     f"{_q(h['median_rel_error'])} | {_q(h['worst_rel_error'])} | {h['stabilizing']} | "
                     f"{h['not_converged']} | {fails} |")
    lines += ["", "## Algorithm 1 (no camouflage) and the reduced ARRL (camouflage) per (n, m)", "",
              "| n | m | cells | learned | median error | median cond | failures by class |", "|---|---|---|---|---|---|---|"]
    for h in summary["per_size_and_inputs"]:
        fails = ", ".join(f"{k} {v}" for k, v in h["failures"].items()) or "-"
        lines.append(f"| {h['n']} | {h['m']} | {h['cells']} | {h['learned']} | {_q(h['median_rel_error'])} | "
                     f"{_q(h['median_cond'], '.1e')} | {fails} |")
    rank_nm = [f"({h['n']}, {h['m']})" for h in summary["per_size_and_inputs"] if "RankConditionError" in h["failures"]]
    lines += ["", "A RankConditionError means the interval data are numerically rank deficient (singular values "
              f"below learn's rank_rtol, default {RANK_RTOL:g}, of the largest); here at (n, m) = "
              + (", ".join(rank_nm) or "none") + ": with few inputs the probe cannot excite all n(n+1)/2 quadratic "
              "directions within 2 (n(n+1)/2 + nm) intervals (the median condition number grows as m / n falls). "
              "A ConditioningError means the data determine the gain but too ill-conditioned to compute it in "
              "floating point. A StabilityError is raised only when a model fitted to the same data proves that "
              "K0 does not stabilise (docs/theory.md, section 5).", ""]
    lines += ["", "## Outcomes by error class (all sizes)", "",
              "| algorithm | " + " | ".join(sorted({k for v in summary["failure_counts"].values() for k in v})) + " |"]
    classes = sorted({k for v in summary["failure_counts"].values() for k in v})
    lines.append("|---|" + "---|" * len(classes))
    for kind in LABELS:
        if kind in summary["failure_counts"]:
            lines.append(f"| {LABELS[kind]} | " + " | ".join(str(summary["failure_counts"][kind].get(c, 0))
                                                            for c in classes) + " |")
    lines += ["", "(`none`: the algorithm returned a gain. Algorithm 1 on camouflaged data uses the recorded "
              "control u without the camouflage psi, i.e. wrong data: its failures show why the ARRL is needed.)"]
    if summary["task_failures"]:
        lines += ["", f"## Task failures ({len(summary['task_failures'])})", ""]
        lines += [f"- {f}" for f in summary["task_failures"]]
    lines += ["", "## Figures", "", "- `error_vs_size.png`: median and worst error against n; every error against m/n",
              "- `error_vs_cond.png`: error against the condition number of the iteration matrix",
              "- `time_vs_n.png`: learning and (amortised) simulation time against n", "",
              "## Provenance", "",
              "; ".join(f"{k} {prov.get(k)}" for k in ("package", "git_commit", "torch", "numpy", "scipy", "threads",
                                                       "device")), ""]
    run.write_text("report.md", "\n".join(lines) + "\n")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=pathlib.Path, default=pathlib.Path("results/random_plants"),
                   help="output directory (default results/random_plants); re-running resumes from DIR/sweep")
    p.add_argument("--quick", action="store_true", help="smoke-test grid (n in 2, 4; one plant each; seconds)")
    p.add_argument("--seed", type=int, default=0, help="root seed of every plant (default 0)")
    p.add_argument("--backend", choices=("serial", "ray"), default="serial", help="where cells run (default serial)")
    p.add_argument("--workers", type=int, default=None,
                   help="Ray, local mode: CPUs for the local instance (default: all cores)")
    p.add_argument("--address", default=None, help="Ray cluster address (default: RAY_ADDRESS, else a local instance)")
    p.add_argument("--threads", type=int, default=1, help="torch threads per worker (default 1)")
    p.add_argument("--plants-per-task", type=int, default=None,
                   help="plants stacked per task (default: all for n <= 8, 2 for n = 16, 1 for n = 32)")
    p.add_argument("--large", action="store_true",
                   help="also m = 16 and m = 32 at n = 32 (adds about an hour of CPU)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-early-ray", action="store_true",
                   help="with --backend ray on a local instance: start Ray from the backend, after the imports "
                        "(default: before them, the imports running meanwhile)")
    return p.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    keep_freed_memory()
    t0 = time.perf_counter()
    load_start = list(os.getloadavg())
    command = ["python", "experiments/random_plants.py"] + (list(argv) if argv is not None else sys.argv[1:])
    sweep = make_sweep(args.quick, args.seed, args.plants_per_task, args.large)
    if EARLY_RAY is not None and args.backend == "ray":      # started before the imports; stopped after the sweep
        backend = RayBackend(workers=args.workers, threads=args.threads, shutdown=True)
    else:
        backend = make_backend(args.backend, workers=args.workers, address=args.address, threads=args.threads)
    with RunFolder(args.out, command=command, spec=sweep.describe(), threads=args.threads, keep=("sweep",)) as run:
        res = run_sweep(sweep, run.path / "sweep", backend=backend, progress=not args.no_progress)
        run.file("sweep")
        write_table(run.file("table.jsonl"), res.table())
        if res.failures:
            write_table(run.file("failures.jsonl"), res.failures)
        summary = summarize(res.rows, res.failures)
        prov = {k: res.provenance.get(k) for k in ("package", "git_commit", "git_dirty", "torch", "numpy", "scipy",
                                                   "ray", "threads", "device", "host", "cpu_count", "time")}
        results = dict(study=STUDY, version=VERSION, quick=args.quick, seed=args.seed, command=command,
                       grid={"sizes": list(QUICK_SIZES if args.quick else SIZES), "plants": list(PLANTS),
                             "camouflages": list(CAMOUFLAGES), "algorithms": ALGORITHMS, "dt": DT,
                             "substeps": SUBSTEPS, "band": list(BAND), "k0_model_error": K0_MODEL_ERROR,
                             "cells": len(sweep.grid), "grid_digest": sweep.grid.digest()},
                       sweep={k: res.stats[k] for k in ("backend", "workers", "cells_total", "cells_computed",
                                                        "cells_reused", "failures", "tasks_total", "tasks_run",
                                                        "startup_s", "driver_tasks", "elapsed_s")},
                       provenance=prov, **summary)
        results["timings"] = {"total_s": time.perf_counter() - t0, "sweep_s": res.stats["elapsed_s"],
                              "early_ray": EARLY_RAY}
        results["load_average"] = {"start": load_start, "end": list(os.getloadavg())}
        rows = res.rows
        for name, fig in (("error_vs_size.png", plot_error_vs_size(rows, None)),
                          ("error_vs_cond.png", plot_error_vs_cond(rows)), ("time_vs_n.png", plot_time_vs_n(rows))):
            run.savefig(fig, name, dpi=120, **PNG_OPTIONS)
            pyplot().close(fig)
        results["timings"]["total_s"] = time.perf_counter() - t0
        run.write_json("results.json", results)
        write_report(run, results, summary)
    print(f"wrote {args.out / 'results.json'} ({res.stats['cells_computed']} cells computed, "
          f"{res.stats['cells_reused']} reused, {res.stats['failures']} failures)", file=sys.stderr)
    return results


if __name__ == "__main__":
    main()
