"""Solver benchmark (docs/theory.md, section 5): factored vs re-formed iterations, learning vs CARE, batching, simulation.

    python benchmarks/solver.py --out DIR [--quick]

``--quick`` uses fewer repeats and smaller simulation batches; it still measures n = 40 (learning over the
data QR) and batch 1024 (throughput), with fewer repeats for the large cases.

Writes ``DIR/results.json``. Every ratio is measured in this process, side by side with its baseline, and
interleaved: subject and baseline (and, in the profile, every part) are called in turn, A, B, A, B, ..., and
each keeps its best time, so that a drift of the machine's speed over the run (up to 2x over minutes on a
shared machine) slows both sides alike and cancels in the ratio; the n <= 16 cases take the best of 3 x the
repeats (30 rounds, 9 with ``--quick``), which a loaded machine needs for a stable best. Learning over the data QR
at n = 16 runs all those rounds in each of 8 windows a second apart (3 with ``--quick``), each side keeping its
best over all of them, and keeps every window's ratio and GEMM rate: the host's speed changes from second to
second. The batch rows also time the data QR by every reachable LAPACK route (``batch_qr_routes``), interleaved
with a batch-1 learn, and say what the fastest allows.
Single-threaded (the default) these comparisons are timed in the process's CPU time, so that a call descheduled
midway on a loaded machine (the longer side more often) does not bias the ratio; with ``--threads`` > 1, in wall
time.
The per-iteration comparison calls each side 7 times in a row per round (the iterations of one learn at
n = 16) and keeps the best mean: an iteration of a solve follows the previous iteration, with the solver's
constants still in the cache, not the other side's work.
The ``floor_*`` entries are the limits of the ratios for a factored learner: the data QR plus, per iteration,
forming the K-problem with its right-hand side and one bare least-squares solve of it (for one problem on the CPU
the single-problem solver's form: its changing rows stacked on the constant rows' triangular factor, one
triangular-pentagonal QR and a triangular solve; in the batch rows the torch solver's Householder QR of
``[A, r]``), with no back-substitution for ``P``, rank check, error estimate, convergence test or validation (in the
batch rows only the solve, so the batch floor is lower still). The per-iteration rows also time the torch solver's
iteration (``torch_iteration_s``: what a batch, autograd, float32 or a GPU runs). Iterations are always timed at
a fresh ``K`` (the solvers keep the matrices and their factorisation at the last ``K``, which a repeated call at
the same ``K`` would reuse).
Both sides run single-threaded (torch and BLAS, ``--threads`` to change): the problems are small, and on a
shared 2-core machine a thread pool mostly measures contention.
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import multiprocessing as mp
import resource
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import scipy.linalg as sla
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from arrl_torch import (LinearSystem, SumOfSines, consensus_network, interval_data, learn,  # noqa: E402
                        paper_camouflage, simulate)
from _bench import add_threads_argument, bench_provenance, load_check, set_threads  # noqa: E402
from arrl_torch._single import Single, _trs  # noqa: E402
from arrl_torch.learn import RANK_RTOL, _Chunked, _factor, _Factored, _validate  # noqa: E402
from arrl_torch.linalg import sym_to_full, sym_weights, vec  # noqa: E402
from arrl_torch.systems.random import random_stable_matrices  # noqa: E402

T = torch.float64
# Calls in a row per timed block of bench_iterations: the iterations of one learn at n = 16 (7).
ITERATIONS_PER_BLOCK = 7


def best_of(fn, repeat):
    """Smallest wall time of ``repeat`` calls (seconds) and the last result."""
    best, out = float("inf"), None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def best_of_each(fns, repeat, block=1):
    """Interleaved timing: ``repeat`` rounds, each calling every function of the dict ``fns`` in turn
    (A, B, A, B, ...), ``block`` times in a row. Returns ``{name: (smallest time per call (s), last result)}``,
    the time per call being the mean over its block: a slow stretch of the machine hits every function in the
    same rounds, so ratios of the best times do not see the drift. Timed in CPU time of the process when
    single-threaded (the default), else wall time."""
    # Single-threaded, the process's CPU time is the time of the work itself: on a loaded machine a call that is
    # descheduled midway (a 7 ms learn usually is, at a load of 4 on 2 cores) does not count the wait. With a
    # thread pool, CPU time would add the threads up, so wall time.
    clock = time.process_time if torch.get_num_threads() == 1 else time.perf_counter
    best = {k: float("inf") for k in fns}
    outs = {k: None for k in fns}
    for _ in range(repeat):
        for k, fn in fns.items():
            t = clock()
            for _ in range(block):
                outs[k] = fn()
            best[k] = min(best[k], (clock() - t) / block)
    return {k: (best[k], outs[k]) for k in fns}


def make_data(n, m, seed, substeps):
    A, B = random_stable_matrices(n, m, seed)
    p = n * (n + 1) // 2
    L = 2 * (p + n * m)
    probe = SumOfSines.random(m, n_sines=max(20, 2 * n), band=(0.1, 10.0), seed=seed)
    x0 = torch.tensor(np.random.default_rng(seed).standard_normal(n))
    tr = simulate(LinearSystem(A, B), x0, dt=0.05, n_samples=2 * L, substeps=substeps, probe=probe)
    return A, B, interval_data(tr, samples_per_interval=2)


def reformed_iteration(data, Q, R, K):
    """One iteration as printed: form Theta_k (L rows, Kronecker products) and call lstsq."""
    n = data.n
    Mxx = vec(sym_to_full(data.Ixx, n))
    w = sym_weights(n)
    Mxu = vec(data.Ixu.transpose(-1, -2))
    eye = torch.eye(n, dtype=T)
    KtR = K.T @ R
    Theta = torch.cat([data.dxx * w, -2 * Mxx @ torch.kron(eye, KtR) - 2 * Mxu @ torch.kron(eye, R)], -1)
    Phi = -(Mxx @ vec(Q + KtR @ K).unsqueeze(-1))
    return torch.linalg.lstsq(Theta, Phi).solution


def bench_iterations(sizes, substeps, repeat):
    rows = []
    for n, m in sizes:
        A, B, data = make_data(n, m, seed=n, substeps=substeps)
        Q, R = torch.eye(n, dtype=T), torch.eye(m, dtype=T)
        Q, R, K0 = _validate(data, Q, R, None, "alg1")
        t_setup, sol = best_of(lambda: Single(data, R, "alg1"), max(1, repeat // 2))
        fac = _Factored(data, R, "alg1")
        Kn, Qn = K0.numpy(), Q.numpy()
        # A fresh K each call: the factored solvers keep the matrices and their factorisation at the last K,
        # which a repeated call at the same K would reuse (not an iteration).
        # Interleaved (factored, re-formed, factored, ...): the machine's drift cancels in the ratio. Each side runs
        # ITERATIONS_PER_BLOCK calls in a row (the iterations of one solve), timed as their mean: an iteration
        # inside a solve follows another iteration, not the other side's work, which evicts its constants from
        # the cache (a single call after the re-formed iteration measured about 0.12 ms slower at n = 16).
        # "fact" is what learn runs for one float64 problem on the CPU (arrl_torch._single); "torch" the general
        # solver's iteration (a batch, autograd, float32 or a GPU).
        # "floor": the K-problem formed and solved alone (_bare_solve_tp), in the same blocks as the others.
        tm = best_of_each({"fact": lambda: sol.step(Kn.copy(), Qn),
                           "torch": lambda: fac.step(K0.clone(), Q),
                           "floor": lambda: _bare_solve_tp(sol, Kn.copy(), Qn),
                           "ref": lambda: reformed_iteration(data, Q, R, K0)}, 3 * repeat if n <= 16 else repeat,
                          block=ITERATIONS_PER_BLOCK)
        t_fact, t_torch, t_floor, t_ref = tm["fact"][0], tm["torch"][0], tm["floor"][0], tm["ref"][0]
        row = dict(n=n, m=m, L=data.L, factored_iteration_s=t_fact, torch_iteration_s=t_torch,
                   kproblem_form_solve_s=t_floor, reformed_iteration_s=t_ref, factor_once_s=t_setup,
                   per_iteration_speedup=t_ref / t_fact, per_iteration_speedup_torch=t_ref / t_torch,
                   per_iteration_speedup_floor=t_ref / t_floor)
        print(f"  n={n:3d} m={m:3d} L={data.L:5d}: factored {t_fact * 1e3:8.3f} ms/it (torch solver "
              f"{t_torch * 1e3:.3f}), re-formed {t_ref * 1e3:8.3f} ms/it, speed-up "
              f"{row['per_iteration_speedup']:6.1f}x ({row['per_iteration_speedup_torch']:.1f}x) (factor once "
              f"{t_setup * 1e3:.1f} ms)", flush=True)
        rows.append(row)
    return rows


def bench_learn_vs_care(substeps, repeat):
    n, m = 16, 4
    A, B, data = make_data(n, m, seed=16, substeps=substeps)
    Q, R = torch.eye(n, dtype=T), torch.eye(m, dtype=T)
    # Interleaved (learn, CARE, learn, ...): the machine's drift cancels in the ratio.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tm = best_of_each({"learn": lambda: learn(data, Q, R, algorithm="alg1"),
                           "care": lambda: sla.solve_continuous_are(A, B, np.eye(n), np.eye(m))}, 3 * repeat)
    (t_learn, res), (t_care, _) = tm["learn"], tm["care"]
    print(f"  n=16 m=4: learn (all {res.iterations} iterations, from data) {t_learn * 1e3:.2f} ms, "
          f"scipy CARE {t_care * 1e3:.2f} ms, ratio {t_learn / t_care:.2f}", flush=True)
    return dict(learn_s=t_learn, care_s=t_care, iterations=res.iterations, learn_over_care=t_learn / t_care)


def bench_learn_vs_qr(sizes, substeps, repeat, windows=8, pause=1.0):
    """Learning time over the time of the single QR of the same data matrix ``D = [dxx, Ixx, Ixu]`` (the
    limit of a factored solver), with the QR's flop count at the measured GEMM rate.

    For n <= 16 the interleaved rounds run in ``windows`` windows ``pause`` seconds apart, each with its own GEMM
    timing, and each side keeps its best over all of them. On this shared machine the host's speed changes from
    one second to the next with no load inside the VM (a 512 x 512 GEMM at 28 to 41 GFLOP/s in windows 5 s apart,
    with no steal time counted), and both the QR and the learn slow down, the learn more: a single window's ratio
    then says which second it ran in. Every window's ratio and GEMM rate is kept (``windows``)."""
    X = torch.randn(512, 512, dtype=T)
    t_gemm, _ = best_of(lambda: X @ X, repeat)
    out = {}
    for n, m in sizes:
        A, B, data = make_data(n, m, seed=n, substeps=substeps)
        Q, R = torch.eye(n, dtype=T), torch.eye(m, dtype=T)
        D = torch.cat([data.dxx, data.Ixx, data.Ixu.flatten(-2)], -1)
        r = 3 * repeat if n <= 16 else max(1, repeat // 5)
        rows = []
        for w in range(windows if n <= 16 else 1):
            if w:
                time.sleep(pause)
            # Interleaved (QR, learn, QR, ...): the machine's drift cancels in the ratio.
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                tm = best_of_each({"qr": lambda: torch.linalg.qr(D, mode="r"),
                                   "learn": lambda: learn(data, Q, R, algorithm="alg1")}, r)
            tg, _ = best_of(lambda: X @ X, 3)
            t_gemm = min(t_gemm, tg)
            rows.append(dict(qr_s=tm["qr"][0], learn_s=tm["learn"][0], learn_over_qr=tm["learn"][0] / tm["qr"][0],
                             gemm_flops_per_s=2 * 512 ** 3 / tg))
        gemm = 2 * 512 ** 3 / t_gemm
        t_qr, t_learn = min(w["qr_s"] for w in rows), min(w["learn_s"] for w in rows)
        Lr, d = D.shape
        flops = 2 * Lr * d * d - 2 * d ** 3 / 3
        ratios = [w["learn_over_qr"] for w in rows]
        out[n] = dict(n=n, m=m, L=Lr, d=d, qr_s=t_qr, learn_s=t_learn, learn_over_qr=t_learn / t_qr,
                      qr_flops=flops, gemm_flops_per_s=gemm, qr_flop_limit_s=flops / gemm, windows=rows,
                      window_ratio_min=min(ratios), window_ratio_max=max(ratios))
        spread = (f"; windows {min(ratios):.2f}-{max(ratios):.2f} at "
                  f"{min(w['gemm_flops_per_s'] for w in rows) / 1e9:.0f}-"
                  f"{max(w['gemm_flops_per_s'] for w in rows) / 1e9:.0f} GFLOP/s") if len(rows) > 1 else ""
        print(f"  n={n} m={m}: learn {t_learn * 1e3:.1f} ms, one QR of D ({Lr} x {d}) {t_qr * 1e3:.1f} ms "
              f"(flop limit {flops / gemm * 1e3:.1f} ms at {gemm / 1e9:.1f} GFLOP/s): ratio {t_learn / t_qr:.2f}"
              + spread, flush=True)
    return out


def _bare_solve(A, r=None):
    """Least squares of ``A`` (*b, rows, q) by geqrf, ormqr and a triangular solve (a right-hand side of ones)."""
    hh, tau = torch.geqrf(A)
    r = torch.ones(*A.shape[:-1], 1, dtype=A.dtype) if r is None else r
    c = torch.ormqr(hh, tau, r, left=True, transpose=True)[..., :A.shape[-1], :]
    return torch.linalg.solve_triangular(hh[..., :A.shape[-1], :], c, upper=True)


def _bare_solve_aug(aug, nm):
    """Least squares of the K-problem ``[A, r]`` (*b, rows, nm + 1) by one geqrf (``Q'r`` is its last column) and a
    triangular solve: the solver's own form of the K-problem solve."""
    hh, _ = torch.geqrf(aug)
    return torch.linalg.solve_triangular(hh[..., :nm, :nm], hh[..., :nm, nm:], upper=True)


def _bare_solve_tp(sol, K, Q):
    """The K-problem of the single-problem solver formed at ``K`` (its changing rows ``[X_k, r_k]``) and solved by one
    triangular-pentagonal QR against the constant rows' factor and a triangular solve: that solver's own form of
    the K-problem solve (no back-substitution for ``P``)."""
    Ra = sol._qr(sol.entry(K, Q))[0]
    return _trs(Ra[:sol.nm, :sol.nm], Ra[:sol.nm, sol.nm])


def profile_learn(n, m, substeps, repeat):
    """Where one learn's time goes at ``(n, m)`` (Algorithm 1, one float64 problem on the CPU: the single-problem
    solver): the data QR, the setup, the rank/condition check, one iteration, the residual and the first-order
    error estimate, each its best of ``repeat`` rounds that call every part in turn (interleaved, so the parts'
    ratios do not see the machine's drift)."""
    A, B, data = make_data(n, m, seed=n, substeps=substeps)
    Q, R = torch.eye(n, dtype=T), torch.eye(m, dtype=T)
    Q, R, K0 = _validate(data, Q, R, None, "alg1")
    D = torch.cat([data.dxx, data.Ixx, data.Ixu.flatten(-2)], -1)
    sol = Single(data, R, "alg1")
    Kn, Qn = K0.numpy(), Q.numpy()
    P, K1 = sol.step(Kn.copy(), Qn)
    fac = _Factored(data, R, "alg1")
    # The K-problem formed at a fresh K and solved (one triangular-pentagonal QR and a triangular solve; the torch
    # solver's form: [A_bot, r_bot], (d - f) x (nm + 1), one Householder QR): with the data QR, the floor of a learner
    # that factors the data once and forms and solves one such problem per iteration (no back-substitution for P,
    # rank check, error estimate, convergence or definiteness test, validation).
    # Every part with a fresh K each call (so the kept matrices and factorisations at the last K do not hide the
    # cost), all interleaved round by round (data QR, factor, rank check, ..., learn, data QR, ...): the
    # machine's drift hits every part alike and cancels in the ratios of the parts.
    parts = {
        "data_qr_s": lambda: torch.geqrf(D),
        "factor_s": lambda: Single(data, R, "alg1"),
        "rank_check_s": lambda: sol.rank_cond(Kn.copy(), Qn),
        "iteration_s": lambda: sol.step(Kn.copy(), Qn),
        "residual_s": lambda: sol.residual(Kn.copy(), Qn, K1),
        "error_estimate_s": lambda: sol.first_order_error(K1.copy(), K1, P, Qn, 1e-9),
        "kproblem_form_solve_s": lambda: _bare_solve_tp(sol, Kn.copy(), Qn),
        "torch_kproblem_form_solve_s": lambda: _bare_solve_aug(fac._bentry(K0.clone(), Q)[4]["aug"], n * m),
        "learn_s": lambda: learn(data, Q, R, algorithm="alg1"),
    }
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tm = best_of_each(parts, 3 * repeat)
    out = {k: v[0] for k, v in tm.items()}
    res = tm["learn_s"][1]
    out["iterations"] = res.iterations
    out["floor_s"] = out["data_qr_s"] + res.iterations * out["kproblem_form_solve_s"]
    print("  " + ", ".join(f"{k[:-2]} {v * 1e3:.2f} ms" if k.endswith("_s") else f"{k} {v}" for k, v in out.items()),
          flush=True)
    return out


def consensus_data(batch, substeps=10, camouflage=True):
    system, s = consensus_network()
    probe = SumOfSines.random(6, n_sines=20, band=(1.0, 100.0), seed=0, batch_shape=(batch,))
    tr = simulate(system, s["x0"], dt=0.01, n_samples=200, substeps=substeps, probe=probe,
                  camouflage=paper_camouflage(6) if camouflage else None)
    return interval_data(tr), s


def _data_matrix(data):
    """The reduced ARRL's data matrix ``D = [dxx w, Ixx, Ixu + Ixpsi]`` (*b, L, d), row-major, as the solver forms it."""
    U = data.Ixu + data.Ixpsi if data.Ixpsi is not None else data.Ixu
    return torch.cat([data.dxx * sym_weights(data.n, dtype=data.dxx.dtype), data.Ixx, U.flatten(-2)], -1)


def bench_batch(batches, repeat):
    """Throughput of ``learn`` (reduced ARRL) on batches of consensus-size explorations, and its limits.

    The batch sizes are timed alternately, round by round (best of the rounds; batch ``b`` runs
    ``max(1, 64 // b)`` times a round), so that a drift of the machine's speed moves them alike; the CPU time
    of the runs is split into user and system time (the latter is page faults of fresh allocations; means over
    the runs) and its best run gives the ratio in CPU time, which other processes' load moves less. In the
    same rounds, per batch: the data QR ``torch.geqrf(D)`` and one bare K-problem least squares, as the solver
    runs them (chunk by chunk for a batch it chunks); ``floor = QR + iterations x solve``. Limits (``limits``):
    the QR's flop count at the machine's GEMM rate (512 x 512 matmul) and at geqrf's measured rate, batch 1
    split into floor and overhead, and the highest throughput ratio each allows."""
    sets, parts = {}, {}
    for b in batches:
        data, s = consensus_data(b)
        Qv, Rv, K0 = _validate(data, s["Q"], s["R"], s["K0"], "reduced")
        fac = _factor(data, Rv, "reduced", data.batch_shape, RANK_RTOL)
        subs = fac.subs if isinstance(fac, _Chunked) else [fac]
        # The data matrix D = [dxx w, Ixx, Ixu + Ixpsi] of each chunk (the solver factors it in place and keeps none).
        D = _data_matrix(data)
        bounds = fac.bounds if isinstance(fac, _Chunked) else [0, D.shape[0]]
        Ds = [D[i0:i1].contiguous() for i0, i1 in zip(bounds[:-1], bounds[1:])]
        A_bots = [sf.matrices(K0.expand(*sf.RD.shape[:-2], *K0.shape[-2:]),
                              Qv.expand(*sf.RD.shape[:-2], *Qv.shape[-2:]))[0][..., sf.f:, :] for sf in subs]
        sets[b] = (data, s)
        parts[b] = (Ds, A_bots, len(subs))
    X = torch.randn(512, 512, dtype=T)
    best = {b: dict(wall=float("inf"), cpu=float("inf"), qr=float("inf"), k=float("inf")) for b in batches}
    cpu = {b: [0.0, 0.0, 0] for b in batches}
    t_gemm = float("inf")
    res = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for b in batches:                                  # warm-up
            data, s = sets[b]
            res[b] = learn(data, s["Q"], s["R"], s["K0"], algorithm="reduced")
        for _ in range(max(3, repeat // 2)):
            for b in batches:
                data, s = sets[b]
                Ds, A_bots, _ = parts[b]
                for _ in range(max(1, 64 // b)):
                    r0 = resource.getrusage(resource.RUSAGE_SELF)
                    t, res[b] = best_of(lambda: learn(data, s["Q"], s["R"], s["K0"], algorithm="reduced"), 1)
                    r1 = resource.getrusage(resource.RUSAGE_SELF)
                    best[b]["wall"] = min(best[b]["wall"], t)
                    best[b]["cpu"] = min(best[b]["cpu"], r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime)
                    cpu[b][0] += r1.ru_utime - r0.ru_utime
                    cpu[b][1] += r1.ru_stime - r0.ru_stime
                    cpu[b][2] += b
                    t, _ = best_of(lambda: [torch.geqrf(D) for D in Ds], 1)
                    best[b]["qr"] = min(best[b]["qr"], t)
                    t, _ = best_of(lambda: [_bare_solve(A) for A in A_bots], 1)
                    best[b]["k"] = min(best[b]["k"], t)
            t, _ = best_of(lambda: X @ X, 3)
            t_gemm = min(t_gemm, t)
    gemm = 2 * 512 ** 3 / t_gemm
    Lr, d = parts[batches[0]][0][0].shape[-2:]
    qr_flops = 2 * Lr * d * d - 2 * d ** 3 / 3
    out = {}
    b1 = min(batches)
    wall1 = best[b1]["wall"] / b1
    for b in batches:
        t, t_qr, t_k, it = best[b]["wall"], best[b]["qr"], best[b]["k"], res[b].iterations
        floor = t_qr + it * t_k
        out[b] = dict(wall_s=t, systems_per_s=b / t, iterations=it, chunks=parts[b][2], data_qr_s=t_qr,
                      kproblem_solve_s=t_k, floor_s=floor,
                      user_s_per_system=cpu[b][0] / cpu[b][2], system_s_per_system=cpu[b][1] / cpu[b][2],
                      geqrf_flops_per_s=qr_flops * b / t_qr,
                      ratio_limit_floor=wall1 / (floor / b), ratio_limit_qr_only=wall1 / (t_qr / b))
        print(f"  batch {b:5d}: {t * 1e3:9.2f} ms, {b / t:10.1f} systems/s in {parts[b][2]} chunk(s) (data QR "
              f"{t_qr / b * 1e3:.3f} ms and K-problem solve {t_k / b * 1e3:.3f} ms per system; floor "
              f"{floor / b * 1e3:.3f} ms per system); CPU per system {cpu[b][0] / cpu[b][2] * 1e3:.3f} ms user, "
              f"{cpu[b][1] / cpu[b][2] * 1e3:.3f} ms system", flush=True)
    floor1 = out[b1]["floor_s"] / b1
    for b in batches:
        # The same ratio in CPU time (user + system, best run): less moved than the wall time by other processes.
        out[b]["cpu_s"] = best[b]["cpu"]
        out[b]["cpu_ratio_over_batch1"] = (best[b1]["cpu"] / b1) / (best[b]["cpu"] / b)
    qr_gemm = qr_flops / gemm
    out["limits"] = dict(
        data_matrix_rows=int(Lr), data_matrix_cols=int(d), qr_flops_per_system=qr_flops, gemm_flops_per_s=gemm,
        qr_at_gemm_rate_s=qr_gemm, batch1_wall_s=wall1, batch1_floor_s=floor1, batch1_overhead_s=wall1 - floor1,
        ratio_limit_qr_at_gemm_rate=wall1 / qr_gemm,
        ratio_limit_floor_best=max(out[b]["ratio_limit_floor"] for b in batches if b != b1),
        ratio_limit_qr_only_best=max(out[b]["ratio_limit_qr_only"] for b in batches if b != b1))
    lim = out["limits"]
    print(f"  limits: the data QR of {Lr} x {d} is {qr_flops / 1e6:.2f} MFLOP per system: "
          f"{qr_gemm * 1e3:.3f} ms at the GEMM rate ({gemm / 1e9:.1f} GFLOP/s), geqrf runs at "
          + ", ".join(f"{out[b]['geqrf_flops_per_s'] / 1e9:.1f}" for b in batches)
          + f" GFLOP/s (batch {', '.join(map(str, batches))}); batch 1 = floor {floor1 * 1e3:.3f} ms + overhead "
          f"{(wall1 - floor1) * 1e3:.3f} ms; highest ratio over batch 1: floor {lim['ratio_limit_floor_best']:.1f}, "
          f"data QR alone {lim['ratio_limit_qr_only_best']:.1f}, data QR at the GEMM rate "
          f"{lim['ratio_limit_qr_at_gemm_rate']:.1f}; in CPU time the ratios are "
          + ", ".join(f"{out[b]['cpu_ratio_over_batch1']:.2f} (batch {b})" for b in batches if b != b1), flush=True)
    return out


def bench_qr_routes(batch, repeat):
    """The data QR of a batch of consensus-size explorations by every route to LAPACK that is reachable here,
    interleaved round by round with ``batch`` batch-1 learns in a row (best per system, one clock): torch's batched
    ``geqrf`` on the column-major copy (what the solver runs), SciPy's ``dgeqrf`` and ``dgeqrt`` (block sizes 8 and
    16) one matrix a call, NumPy's stacked ``qr(mode="r")``; ``ratio_limit_best_qr``, the batch-1 learn over the
    fastest, is the highest throughput ratio over batch 1 that a batch costing only its data QR could reach. Also
    whether a QR from the Gram matrix (Cholesky QR, which would run at the GEMM rate) is possible at all: the count
    of data matrices whose Gram matrix ``D'D`` fails a Cholesky factorisation, and the range of ``cond(D)``."""
    import scipy.linalg.lapack as la
    data, _ = consensus_data(batch)
    one, s = consensus_data(1)
    D = _data_matrix(data)                                                          # (b, 200, 78)
    Dc = D.mT.contiguous().mT
    Dn = [np.asfortranarray(x) for x in D.numpy()]
    routes = {"torch_geqrf": lambda: torch.geqrf(Dc.clone()),
              "scipy_dgeqrf": lambda: [la.dgeqrf(x) for x in Dn],
              "scipy_dgeqrt_nb8": lambda: [la.dgeqrt(8, x) for x in Dn],
              "scipy_dgeqrt_nb16": lambda: [la.dgeqrt(16, x) for x in Dn],
              "numpy_qr_r": lambda: np.linalg.qr(D.numpy(), mode="r")}
    # The batch-1 learn as bench_batch times it: many calls in a row each round (best single call), after the
    # routes' 8 MB of QRs (its first call after them runs with the interpreter's state evicted, a third slower).
    clock = time.process_time if torch.get_num_threads() == 1 else time.perf_counter
    tbest = {k: float("inf") for k in [*routes, "batch1_learn"]}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for _ in range(max(5, repeat)):
            for k, fn in routes.items():
                t = clock()
                fn()
                tbest[k] = min(tbest[k], clock() - t)
            for _ in range(batch):
                t = clock()
                learn(one, s["Q"], s["R"], s["K0"], algorithm="reduced")
                tbest["batch1_learn"] = min(tbest["batch1_learn"], clock() - t)
    t1 = tbest.pop("batch1_learn")
    per = {k: v / batch for k, v in tbest.items()}
    gram_fail = int((torch.linalg.cholesky_ex(D.mT @ D).info != 0).sum())
    sv = torch.linalg.svdvals(D)
    cond = sv[..., 0] / sv[..., -1]
    best = min(per, key=per.get)
    print(f"  data QR of {batch} matrices {tuple(D.shape[-2:])}, per matrix: "
          + ", ".join(f"{k} {v * 1e6:.0f} us" for k, v in per.items())
          + f"; Gram-matrix Cholesky fails for {gram_fail} of {batch} (cond(D) {float(cond.min()):.1e} to "
          f"{float(cond.max()):.1e})", flush=True)
    print(f"  highest ratio over batch 1 (learn {t1 * 1e3:.2f} ms in the same rounds) with the fastest of these QRs "
          f"and nothing else: {t1 / per[best]:.1f}", flush=True)
    return dict(batch=batch, rows=int(D.shape[-2]), cols=int(D.shape[-1]), per_matrix_s=per, best_route=best,
                best_per_matrix_s=per[best], batch1_learn_s=t1, ratio_limit_best_qr=t1 / per[best],
                gram_cholesky_failures=gram_fail, cond_min=float(cond.min()), cond_max=float(cond.max()))


def _vm_kb(field):
    # /proc/self/status VmHWM is the peak RSS of this process image (ru_maxrss survives exec and would
    # report the parent's peak).
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    return -1


def _sim_worker(batch, substeps, threads, q):
    import resource
    set_threads(threads)
    before = _vm_kb("VmRSS")
    r0 = resource.getrusage(resource.RUSAGE_SELF)
    t = time.perf_counter()
    consensus_data(batch, substeps)
    wall = time.perf_counter() - t
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    peak = _vm_kb("VmHWM")
    q.put(dict(wall_s=wall, user_s=r1.ru_utime - r0.ru_utime, sys_s=r1.ru_stime - r0.ru_stime,
               minor_faults=r1.ru_minflt - r0.ru_minflt, peak_rss_mb=peak / 1024, rss_growth_mb=(peak - before) / 1024))


def bench_simulation(batches, substeps, threads):
    """The consensus exploration (``consensus_data``) at each batch size, each in a fresh spawned process (its
    first call: no warm-up, as a study sees it): wall, user and system CPU time, minor page faults (first touches
    of fresh memory) and the process's peak resident memory."""
    out = {}
    ctx = mp.get_context("spawn")
    for b in batches:
        q = ctx.Queue()
        proc = ctx.Process(target=_sim_worker, args=(b, substeps, threads, q))
        proc.start()
        res = q.get()
        proc.join()
        out[b] = res
        print(f"  simulate consensus exploration (200 samples x {substeps} sub-steps), batch {b:5d}: "
              f"{res['wall_s']:.2f} s (user {res['user_s']:.2f} s, system {res['sys_s']:.2f} s, "
              f"{res['minor_faults']} minor page faults), peak RSS {res['peak_rss_mb']:.0f} MB", flush=True)
    if len(out) > 1:
        b_lo, b_hi = min(out), max(out)
        print(f"  batch {b_hi} / batch {b_lo}: {out[b_hi]['wall_s'] / out[b_lo]['wall_s']:.1f}x wall", flush=True)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--quick", action="store_true", help="small sizes, few repeats (smoke test)")
    add_threads_argument(ap)
    args = ap.parse_args(argv)
    set_threads(args.threads)
    warning = load_check()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    repeat = 3 if args.quick else 10
    sizes = [(6, 6), (16, 4)] if args.quick else [(6, 6), (16, 4), (40, 10)]
    substeps = 10  # accurate enough data for P_k > 0 (with 2 sub-steps n = 16 data already fail)
    print("per-iteration time, factored vs re-formed Theta_k + lstsq:", flush=True)
    it_rows = bench_iterations(sizes, substeps, repeat)
    print("learning from data vs scipy.linalg.solve_continuous_are:", flush=True)
    lc = bench_learn_vs_care(substeps, repeat)
    print("learning over the single QR of the data matrix:", flush=True)
    lq = bench_learn_vs_qr([(16, 4), (40, 10)], substeps, repeat, windows=3 if args.quick else 8)
    print("where one learn's time goes (n=16, m=4, Algorithm 1):", flush=True)
    prof = profile_learn(16, 4, substeps, repeat)
    print("batched throughput (consensus-size problems, reduced ARRL):", flush=True)
    batches = [1, 64, 1024]
    bt = bench_batch(batches, repeat)
    qr_routes = bench_qr_routes(64, repeat)
    print("simulation:", flush=True)
    sim = bench_simulation([1, 64] if args.quick else [1, 1024], 10, args.threads)
    n16 = next(r for r in it_rows if r["n"] == 16)
    results = dict(
        torch_version=torch.__version__, threads=torch.get_num_threads(), cpu_count=os.cpu_count(),
        quick=args.quick, load_warning=warning, provenance=bench_provenance(warning),
        per_iteration_speedup_n16=n16["per_iteration_speedup"],
        learn_over_care_n16=lc["learn_over_care"],
        **{f"batch{b}_over_batch1_throughput": bt[b]["systems_per_s"] / bt[1]["systems_per_s"]
           for b in batches if b > 1},
        # The same ratios in CPU time (best run each): a 0.6 s batch-1024 call is descheduled on a loaded machine far
        # more often than a 2.5 ms batch-1 call, which lowers the wall-time ratio above.
        **{f"batch{b}_over_batch1_throughput_cpu": bt[b]["cpu_ratio_over_batch1"] for b in batches if b > 1},
        batch_largest=max(batches), learn_profile_n16=prof,
        # What a factored learner cannot go below (data QR + iterations x the bare K-problem solve), against the
        # same baselines: the limits of the ratios above.
        # (floor over the profile's own data QR, timed in the same rounds: the sections run seconds apart, and the
        # host's speed moves between them)
        floor_over_care_n16=prof["floor_s"] / lc["care_s"], floor_over_qr_n16=prof["floor_s"] / prof["data_qr_s"],
        per_iteration_speedup_floor_n16=n16["per_iteration_speedup_floor"],
        **{f"batch{b}_over_batch1_throughput_floor": (b / bt[b]["floor_s"]) / bt[1]["systems_per_s"]
           for b in batches if b > 1},
        **{f"learn_over_qr_limit_n{k}": v["learn_over_qr"] for k, v in lq.items()},
        learn_vs_qr={str(k): v for k, v in lq.items()},
        iterations=it_rows, learn_vs_care=lc, batch_throughput={str(k): v for k, v in bt.items()},
        batch_qr_routes=qr_routes, batch_ratio_limit_best_qr=qr_routes["ratio_limit_best_qr"],
        simulation={str(k): v for k, v in sim.items()},
    )
    (out / "results.json").write_text(json.dumps(results, indent=2))
    print(json.dumps({k: results[k] for k in ("per_iteration_speedup_n16", "learn_over_care_n16",
                                              "batch64_over_batch1_throughput",
                                              "batch1024_over_batch1_throughput", "batch1024_over_batch1_throughput_cpu",
                                              "per_iteration_speedup_floor_n16",
                                              "floor_over_care_n16",
                                              "floor_over_qr_n16", "batch1024_over_batch1_throughput_floor",
                                              "batch_ratio_limit_best_qr")
                      + tuple(f"learn_over_qr_limit_n{k}" for k in lq)}, indent=2))
    return results


if __name__ == "__main__":
    main()
