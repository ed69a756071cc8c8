"""Monte Carlo noise study: learned-gain error of Algorithm 1 and the ARRL under measurement noise, plain
least squares against the cumulative-regression estimator (arrl_torch.robust), and learning without a
stabilising initial gain (arrl_torch.stabilize). Beside every plain least-squares point, the certainty-equivalent
learner on the same data (rows ``ce`` and ``ce_camouflaged``; docs/theory.md, section 13), with its time.

    python experiments/noise_study.py --out results/noise [--quick] [--seed 0] [--draws 50]
        [--backend serial|ray] [--workers N] [--address ADDR] [--threads T]

Set-up (consensus, printed A, Q = 10 I, R = I, K0 = 0.1 I): the paper's probe
(SumOfSines.random(6, n_sines=20, band=(1, 100), seed)) applied open loop from x0; Algorithm 1 explores
without camouflage, the ARRL (reduced form) with the paper's camouflage. The sensor samples the state at
1 kHz (RK4 step 1 ms, as the paper's 0.01 s samples with 10 substeps); each sample has independent Gaussian
noise of standard deviation sigma_rel * rms(x_c) per channel; the interval integrals are the exact ones
plus the noise effect of trapezoidal quadrature of the measured samples (arrl_torch.noise, model
"exact_plus_noise"). Intervals of T = interval_s seconds, the first exploration_s seconds of the record.
All draws of a point share the noise-free trajectory and are one batch. Relative error
||K - K_lqr||_F / ||K_lqr||_F against control.lqr (computed by its SciPy route, experiments/_lqr_ref.py, the same
K bit for bit without importing python-control); a gain stabilises when max Re eig(A - B K) < 0.

The measurement-noise grid runs through arrl_torch.sweep: one cell per (algorithm, sigma_rel, exploration,
interval, estimator, draw), the draws of a point stacked in one task (one batched learn call). Draw d's noise
comes from its own seed, SeedSequence-derived from (seed, algorithm, sigma_rel, d): it is shared by the
exploration lengths (a shorter exploration is the head of the same record), interval lengths and estimators
of that draw, so they are compared on the same noise, and a cell's result does not depend on where or
beside which cells it ran. DIR/sweep/ is the resumable store (a re-run computes only missing cells),
DIR/table.jsonl one row per cell.

Theory: docs/theory.md, sections 10 (noise, the cumulative-integral regression) and 11 (learning without a
stabilising guess). Writes DIR/results.json (rows, target, from_zero_gain, timings), DIR/report.md and
DIR/*.png; prints one PASS or FAIL line and exits non-zero when an acceptance check fails.
"""
from __future__ import annotations

import functools
import pathlib
import sys
import time

import numpy as np
import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from _common import (Progress, add_sweep_arguments, check, importable, make_parser, prepare_out, provenance, run,  # noqa: E402
                     keep_freed_memory, set_threads, write_json)
from _noise_report import plots, write_report  # noqa: E402
from _lqr_ref import lqr_gain  # noqa: E402
from _report import error_text  # noqa: E402

from arrl_torch import (LinearSystem, RankConditionError, StabilityError, SumOfSines,  # noqa: E402
                        consensus_network, interval_data, learn, learn_certainty_equivalent, paper_camouflage,
                        simulate)
from arrl_torch.noise import head, measure, white_process_noise  # noqa: E402
from arrl_torch.robust import denoise, integral_regression  # noqa: E402
from arrl_torch.stabilize import learn_from_scratch  # noqa: E402
from arrl_torch.sweep import Grid, Sweep, cell_seed, make_backend, run_sweep, write_table  # noqa: E402

STUDY, VERSION = "noise_study", "3"
POINT = ("algorithm", "sigma_rel", "exploration_s", "interval_s", "estimator")   # the axes of one grid point

SENSOR_DT = 1e-3
FULL = dict(sigmas=(0.0, 1e-5, 1e-4, 1e-3, 1e-2), intervals=(0.01, 0.05, 0.1), explorations=(2.0, 5.0, 10.0))
# --quick: one 5 s exploration (the robust median at sigma_rel 1e-3 was 5.0e-3 there, 2.3e-3 at 10 s: the target
# 1e-2 holds either way; measured with 10 draws)
QUICK = dict(sigmas=(0.0, 1e-3), intervals=(0.01,), explorations=(5.0,))
QUICK_DRAWS = 10           # --quick: draws a point (a smoke run; the study's own minimum is 50)
ALGORITHMS = {"alg1": "Algorithm 1", "reduced": "ARRL (reduced)"}
TARGET = dict(sigma_rel=1e-3, max_exploration_s=10.0, median_rel_error=1e-2)
EXACT_RTOL = 1e-6          # acceptance: noise-free learning (and learning from K0 = 0) is exact to this level
MIN_INTERVALS_EXACT = 114  # ... on rows with at least 2 x 57 intervals (57 unknowns for n = m = 6)


def rel_error(K, K_ref):
    K_ref = torch.as_tensor(K_ref, dtype=K.dtype)
    err = torch.linalg.matrix_norm(K - K_ref) / torch.linalg.matrix_norm(K_ref)
    return torch.where(torch.isfinite(err), err, torch.full_like(err, float("inf"))).numpy()


def stabilizing(A, B, K):
    ok = torch.isfinite(K).flatten(-2).all(-1)
    Kc = torch.where(ok[..., None, None], K, torch.zeros_like(K))
    ev = torch.linalg.eigvals(A - B @ Kc).real.amax(-1)
    return (ok & (ev < 0)).numpy()


def summarize(err, stab):
    return dict(median_rel_error=float(np.median(err)), p90_rel_error=float(np.quantile(err, 0.9)),
                stabilizing_fraction=float(np.mean(stab)))


def from_zero_gain(seed: int, quick: bool, log) -> dict:
    """Noise-free learning without a stabilising guess: consensus from K0 = 0, Kundur with no stabiliser."""
    out = {}
    system, st = consensus_network("printed")
    A, B = system.A, system.B
    K_ref = lqr_gain(A, B, st["Q"], st["R"], scipy=True)
    probe = SumOfSines.random(6, n_sines=20, band=(1.0, 100.0), seed=seed)
    traj = simulate(system, st["x0"], dt=0.01, n_samples=200, substeps=10 if quick else 20, probe=probe,
                    camouflage=paper_camouflage(6))
    data = interval_data(traj)
    zero = torch.zeros(6, 6, dtype=torch.float64)
    try:
        learn(data, st["Q"], st["R"], zero)
        out["consensus_learn_K0_zero"] = "accepted (no StabilityError)"
    except StabilityError as exc:
        out["consensus_learn_K0_zero"] = error_text(exc)
    t0 = time.perf_counter()
    res, vi = learn_from_scratch(data, st["Q"], st["R"], algorithm="reduced")
    out["consensus_rel_error"] = float(rel_error(res.K, K_ref))
    out["consensus_vi_steps"], out["consensus_vi_tau"] = vi.iterations, vi.tau
    out["consensus_pi_iterations"] = res.iterations
    out["consensus_seconds"] = time.perf_counter() - t0
    log(f"from K0 = 0, consensus: rel error {out['consensus_rel_error']:.2e}")
    try:
        from arrl_torch.systems.kundur import KundurGrid
    except ImportError as exc:                      # pragma: no cover - the grid model is part of the package
        out["kundur_rel_error"] = None
        out["kundur_note"] = f"Kundur model unavailable: {exc}"
        return out
    grid = KundurGrid()
    red = grid.reduced()
    A, B = red.A, red.B
    Q, R = grid.Q_paper(), torch.eye(4, dtype=torch.float64)
    K_ref = lqr_gain(A, B, Q, R, scipy=True)
    probe = SumOfSines.random(4, n_sines=20, band=(1.0, 100.0), seed=seed, amplitude=0.01)
    x0 = 0.01 * torch.randn(15, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    substeps = 20 if quick else 40
    traj = simulate(LinearSystem(A, B), x0, dt=0.01, n_samples=500, substeps=substeps, probe=probe)
    data = interval_data(traj)
    t0 = time.perf_counter()
    res, vi = learn_from_scratch(data, Q, R, algorithm="alg1")
    out["kundur_rel_error"] = float(rel_error(res.K, K_ref))
    out["kundur_vi_steps"], out["kundur_vi_tau"] = vi.iterations, vi.tau
    out["kundur_pi_iterations"] = res.iterations
    out["kundur_seconds"] = time.perf_counter() - t0
    out["kundur_setup"] = (f"linearised d2asbeg grid in relative-angle coordinates (n=15, m=4), Q_paper, R=I, "
                           f"open-loop A unstable (max Re eig {float(torch.linalg.eigvals(A).real.max()):.3f}); "
                           f"5 s at 0.01 s, {substeps} RK4 substeps, probe only (Algorithm 1), no initial gain")
    log(f"no stabiliser, Kundur: rel error {out['kundur_rel_error']:.2e} ({vi.iterations} VI steps)")
    return out


PROCESS_INTENSITIES = (1e-4, 1e-3, 1e-2)


def process_noise_rows(system, st, probe, K_ref, draws, seed, log):
    """Process noise only (x' = A x + B v + w, W = s^2 I, no measurement noise), Algorithm 1, 10 s, T = 0.01 s."""
    A, B, Q, R = system.A, system.B, st["Q"], st["R"]
    S = int(round(10.0 / SENSOR_DT))
    clean = simulate(system, st["x0"], dt=SENSOR_DT, n_samples=S, substeps=1, probe=probe, integrals=False)
    rows = []
    for i, s in enumerate(PROCESS_INTENSITIES):
        eye = torch.eye(6, dtype=torch.float64)
        w = white_process_noise(eye, s * s * eye, dt=SENSOR_DT, n_samples=S, substeps=1, draws=draws,
                                seed=seed * 1000 + 500 + i)
        traj = simulate(system, st["x0"].expand(draws, 6), dt=SENSOR_DT, n_samples=S, substeps=1, probe=probe,
                        process_noise=w)
        dev = (traj.x - clean.x).pow(2).mean((-1, -2)).sqrt() / clean.x.pow(2).mean().sqrt()
        K0 = st["K0"].expand(draws, 6, 6)
        for est in ("ls", "robust"):
            data = interval_data(traj, samples_per_interval=10) if est == "ls" else denoise(traj, samples_per_interval=10)
            res = learn(data, Q, R, K0, algorithm="alg1", check_stability=False, max_iter=30)
            err, stab = rel_error(res.K, K_ref), stabilizing(A, B, res.K)
            rows.append(dict(algorithm="alg1", estimator=est, process_W=s * s, state_deviation_rel=float(dev.median()),
                             interval_s=0.01, n_intervals=1000, exploration_s=10.0, draws=draws, **summarize(err, stab)))
        log(f"process noise W = {s * s:g} I done")
    return rows


@functools.lru_cache(maxsize=2)
def _setting(probe_seed: int):
    """The consensus plant, its weights, the LQR reference and the paper's probe (one per worker)."""
    system, st = consensus_network("printed")
    K_ref = lqr_gain(system.A, system.B, st["Q"], st["R"], scipy=True)
    probe = SumOfSines.random(6, n_sines=20, band=(1.0, 100.0), seed=probe_seed)
    return system, st, K_ref, probe


@functools.lru_cache(maxsize=2)
def _clean(algorithm: str, record_s: float, probe_seed: int):
    """The noise-free 1 kHz record of ``record_s`` seconds (shared by every point of the algorithm)."""
    system, st, _, probe = _setting(probe_seed)
    cam = paper_camouflage(6) if algorithm == "reduced" else None
    return simulate(system, st["x0"], dt=SENSOR_DT, n_samples=int(round(record_s / SENSOR_DT)), substeps=1,
                    probe=probe, camouflage=cam)


def noise_seeds(p: dict, draws) -> list:
    """The noise seed of each draw: from (probe seed, algorithm, sigma_rel, draw) only, so the exploration
    lengths, interval lengths and estimators of a draw see the same noise."""
    return [cell_seed({"algorithm": p["algorithm"], "sigma_rel": p["sigma_rel"], "draw": d}, p["probe_seed"])
            for d in draws]


@functools.lru_cache(maxsize=1)             # the tasks of one record run one after the other (record_cost)
def _measured(algorithm: str, sigma_rel: float, exploration_s: float, record_s: float, probe_seed: int,
              seeds: tuple):
    """The measured record of the draws (``len(seeds)`` of them) and its cumulative-integral regression."""
    cam = paper_camouflage(6) if algorithm == "reduced" else None
    meas = measure(_clean(algorithm, record_s, probe_seed), sigma_rel=sigma_rel, seed=list(seeds), camouflage=cam)
    meas = head(meas, int(round(exploration_s / SENSOR_DT)))
    return meas, functools.lru_cache(maxsize=1)(lambda: integral_regression(meas))


def noise_point(params: list, seeds: list) -> list:
    """One grid point, several draws (the cells of one task: equal POINT parameters): one batched learn.

    Returns one row per draw: ``rel_error``, ``stabilizing``, ``error`` ("" or the library's error class)
    and ``error_text``; ``learn_s`` is volatile (a timing)."""
    keep_freed_memory()                       # (in a Ray worker, its first cell sets it)
    p = params[0]
    system, st, K_ref, _ = _setting(p["probe_seed"])
    A, B, Q, R = system.A, system.B, st["Q"], st["R"]
    draws = [q["draw"] for q in params]
    meas, gamma = _measured(p["algorithm"], p["sigma_rel"], p["exploration_s"], p["record_s"], p["probe_seed"],
                            tuple(noise_seeds(p, draws)))
    k = int(round(p["interval_s"] / SENSOR_DT))
    data = interval_data(meas, samples_per_interval=k) if p["estimator"] == "ls" else \
        denoise(meas, samples_per_interval=k, Gamma=gamma())
    K0 = st["K0"].expand(len(draws), 6, 6)
    t0 = time.perf_counter()
    try:
        res = learn(data, Q, R, K0, algorithm=p["algorithm"], check_stability=False, max_iter=30)
    except RankConditionError as exc:
        return [dict(rel_error=None, stabilizing=False, error=type(exc).__name__, error_text=error_text(exc),
                     learn_s=None) for _ in draws]
    dt = (time.perf_counter() - t0) / len(draws)
    err, stab = rel_error(res.K, K_ref), stabilizing(A, B, res.K)
    rows = [dict(rel_error=float(e), stabilizing=bool(s_), error="", error_text="", learn_s=dt)
            for e, s_ in zip(err, stab)]
    if p["estimator"] == "ls":                  # the certainty-equivalent learner on the same data
        t0 = time.perf_counter()
        try:
            K = learn_certainty_equivalent(data, Q, R, estimate_error=False).K
            ce_err, ce_stab, ce_error = rel_error(K, K_ref), stabilizing(A, B, K), ""
        except (RankConditionError, StabilityError) as exc:
            ce_err, ce_stab, ce_error = [None] * len(draws), [False] * len(draws), type(exc).__name__
        ce_s = (time.perf_counter() - t0) / len(draws)
        for r, e, s_ in zip(rows, ce_err, ce_stab):
            r.update(ce_rel_error=None if e is None else float(e), ce_stabilizing=bool(s_), ce_error=ce_error,
                     ce_s=ce_s)
    return rows


def make_sweep(grid: dict, draws: int, probe_seed: int) -> Sweep:
    """The measurement-noise grid as a sweep: every point of ``grid`` times ``draws`` draws."""
    record_s = float(max(grid["explorations"]))
    cells = Grid.product(algorithm=tuple(ALGORITHMS), sigma_rel=grid["sigmas"], exploration_s=grid["explorations"],
                         interval_s=grid["intervals"], estimator=("ls", "robust"), record_s=(record_s,),
                         probe_seed=(probe_seed,), draw=range(draws))
    return Sweep(STUDY, cells, cell_batch=importable(noise_point), shape=POINT, task_size=draws, root_seed=probe_seed,
                 version=VERSION, volatile=("learn_s", "ce_s"), cost=record_cost)


def record_cost(q: dict) -> float:
    """A cell's cost for the sweep's largest-first order: its exploration length, the same for every point of
    one measured record (algorithm, sigma_rel, exploration_s). The tasks of one record then tie and run one
    after the other (the sort is stable, the grid is in record order), so the record's measurement and its
    integral regression (``_measured``: about 0.5 GB for 50 draws of 10 s) are computed once per record
    instead of once per point. With the per-point cost (intervals x 3 for the regression) the largest-first
    order interleaved the records and the full run measured 180 times instead of 30 (100 M page faults, more
    system than user CPU); the results do not depend on the order."""
    return float(q["exploration_s"])


def point_rows(table: list, draws: int) -> tuple:
    """The per-draw table summarised per point (the rows of results.json); points the data cannot
    determine (RankConditionError) go to ``skipped``."""
    groups: dict = {}
    for r in table:
        groups.setdefault(tuple(r[k] for k in POINT), []).append(r)
    rows, skipped = [], []
    for key, rs in groups.items():
        q = dict(zip(POINT, key))
        base = dict(algorithm=q["algorithm"], estimator=q["estimator"], sigma_rel=q["sigma_rel"],
                    interval_s=q["interval_s"], n_intervals=int(round(q["exploration_s"] / q["interval_s"])),
                    exploration_s=q["exploration_s"])
        bad = [r for r in rs if r["error"]]
        if bad:
            skipped.append(dict(base, reason=bad[0]["error_text"]))
            continue
        err = np.array([r["rel_error"] if r["rel_error"] is not None else np.inf for r in rs])
        stab = np.array([bool(r["stabilizing"]) for r in rs])
        rows.append(dict(base, draws=len(rs), time_s=_total(rs, "learn_s"), **summarize(err, stab)))
        if q["estimator"] == "ls" and "ce_rel_error" in rs[0] and not any(r["ce_error"] for r in rs):
            err = np.array([r["ce_rel_error"] if r["ce_rel_error"] is not None else np.inf for r in rs])
            stab = np.array([bool(r["ce_stabilizing"]) for r in rs])
            rows.append(dict(base, algorithm=CE_NAMES[q["algorithm"]], draws=len(rs), time_s=_total(rs, "ce_s"),
                             **summarize(err, stab)))
    return rows, skipped


def _total(rs, key):
    """Time of a point's draws (each row holds its share of the batched call), None when not recorded."""
    vals = [r.get(key) for r in rs]
    return None if any(v is None for v in vals) else float(sum(vals))


def measurement_rows(grid, draws, seed, args, out, log):
    """The measurement-noise grid through the sweep API: ``(rows, skipped, timings, sweep_stats)``."""
    sweep = make_sweep(grid, draws, seed)
    backend = make_backend(args.backend, workers=args.workers, address=args.address, threads=args.threads)
    log(f"measurement-noise grid: {len(sweep.grid)} cells ({len(sweep.grid) // draws} points x {draws} draws), "
        f"backend {args.backend}")
    res = run_sweep(sweep, out / "sweep", backend=backend, progress=not args.no_progress)
    table = res.table()
    write_table(out / "table.jsonl", table)
    if res.failures:
        write_table(out / "failures.jsonl", res.failures)
    rows, skipped = point_rows(res.rows, draws)
    stats = {k: res.stats[k] for k in ("backend", "workers", "cells_total", "cells_computed", "cells_reused",
                                       "failures", "tasks_total", "tasks_run", "startup_s", "elapsed_s")}
    learn_s = [r["learn_s"] for r in res.rows if r.get("learn_s") is not None]
    timings = {"sweep_s": res.stats["elapsed_s"], "learn_per_draw_median_s": float(np.median(learn_s)) if learn_s
               else None}
    return rows, skipped, timings, stats


CE_NAMES = {"alg1": "ce", "reduced": "ce_camouflaged"}    # the certainty-equivalent learner on each design's data


def target_summary(rows) -> dict:
    """The best points at the target noise level (<= 10 s, Algorithm 1) and the plain LS in the paper's setting."""
    cand = [r for r in rows if r["sigma_rel"] == TARGET["sigma_rel"] and r["exploration_s"] <= TARGET[
        "max_exploration_s"] and r["algorithm"] == "alg1"]
    # Medians equal to 10 significant digits are a tie (two designs can give the same estimate up to rounding, which
    # then decided the pick): the shorter exploration, then the fewer intervals, wins it.
    def rank(r):
        return float(f"{r['median_rel_error']:.10g}"), r["exploration_s"], r["n_intervals"]
    best = {est: min((r for r in cand if r["estimator"] == est), key=rank, default=None) for est in ("ls", "robust")}
    paper = [r for r in rows if r["algorithm"] == "alg1" and r["estimator"] == "ls" and r["sigma_rel"] == TARGET[
        "sigma_rel"] and r["interval_s"] == 0.01 and r["exploration_s"] == 2.0]
    return dict(TARGET, best_robust=best["robust"], best_ls=best["ls"], ls_paper_setting=paper[0] if paper else None,
                met=bool(best["robust"] and best["robust"]["median_rel_error"] <= TARGET["median_rel_error"]))


def acceptance(rows, target, fz) -> dict:
    exact = [r for r in rows if r["sigma_rel"] == 0 and r["n_intervals"] >= MIN_INTERVALS_EXACT]
    worst = max((r["median_rel_error"] for r in exact), default=None)
    best = (target["best_robust"] or {}).get("median_rel_error")
    zero = {k: fz.get(f"{k}_rel_error") for k in ("consensus", "kundur")}
    return {
        "noise_free_rows_exact": check(worst is not None and worst < EXACT_RTOL, "largest median error of the "
                                       f"{len(exact)} noise-free rows with >= {MIN_INTERVALS_EXACT} intervals: "
                                       + ("no such row" if worst is None else f"{worst:.2e}")
                                       + f", required < {EXACT_RTOL:g}"),
        "robust_target_met": check(target["met"], f"best robust median at sigma_rel = {TARGET['sigma_rel']:g} within "
                                   f"{TARGET['max_exploration_s']:g} s: " + ("none" if best is None else f"{best:.2e}")
                                   + f", required <= {TARGET['median_rel_error']:g}"),
        "learning_without_stabilising_gain": check(all(v is not None and v < EXACT_RTOL for v in zero.values()),
                                                   "relative error from K0 = 0: consensus " + ", Kundur ".join(
                                                       "none" if v is None else f"{v:.2e}" for v in zero.values())
                                                   + f", required < {EXACT_RTOL:g}")}


def main(argv=None):
    parser = make_parser(__doc__.splitlines()[0], default_out="results/noise_study")
    parser.add_argument("--draws", type=int, default=None,
                        help=f"Monte Carlo draws per point (default 50; {QUICK_DRAWS} with --quick)")
    add_sweep_arguments(parser)
    args = parser.parse_args(argv)
    set_threads(args.threads)
    keep_freed_memory()
    out = prepare_out(args.out)
    log = Progress()
    grid = QUICK if args.quick else FULL
    draws = args.draws if args.draws is not None else (QUICK_DRAWS if args.quick else 50)
    if draws < (1 if args.quick else 50):
        parser.error("--draws: the study needs at least 50 draws a point")
    system, st = consensus_network("printed")
    A, B, Q, R = system.A, system.B, st["Q"], st["R"]
    K_ref = lqr_gain(A, B, Q, R, scipy=True)
    probe = SumOfSines.random(6, n_sines=20, band=(1.0, 100.0), seed=args.seed)
    rows, skipped, timings, sweep_stats = measurement_rows(grid, draws, args.seed, args, out, log)
    process_rows = [] if args.quick else process_noise_rows(system, st, probe, K_ref, draws, args.seed, log)
    log("learning from K0 = 0 / without a stabiliser")
    fz = from_zero_gain(args.seed, args.quick, log)
    target = target_summary(rows)
    timings["total_s"] = log.elapsed()
    results = dict(study="noise_study", quick=args.quick, seed=args.seed, draws=draws, sensor_dt=SENSOR_DT,
                   noise_model="measurement noise on 1 kHz state samples, integrals exact_plus_noise (trapezoid)",
                   grid=grid, rows=rows, skipped=skipped, target=target, from_zero_gain=fz,
                   process_noise_rows=process_rows, timings=timings, sweep=sweep_stats,
                   acceptance_checks=acceptance(rows, target, fz))
    captions = plots(rows, grid, out, TARGET, ALGORITHMS)
    results["figures"] = list(captions)
    results["provenance"] = provenance()
    write_json(out / "results.json", results)
    write_report(results, out, captions)
    log(f"wrote {out / 'results.json'}")
    return results


if __name__ == "__main__":
    run(main, "noise_study")
