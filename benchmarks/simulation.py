"""Throughput of the consensus exploration: a batch of 1024 systems against one, side by side in one process.

    python benchmarks/simulation.py --out DIR [--threads 1] [--batch 1024] [--substeps 10] [--repeat 3] [--profile]

The exploration of the consensus study: the consensus plant, x0 of the set-up (the batch: x0 plus seeded
perturbations), a 20-sine probe per system (1-100 rad/s, its own seed each), the paper's camouflage,
0.01 s samples, 200 samples, ``--substeps`` RK4 substeps (default 10, the study's quick run; its full run uses 40), every interval
integral recorded. Times are wall-clock (``*_s``) and process CPU (``*_cpu_s``, robust on a loaded machine), best of ``--repeat``, after one warm-up run
(``*_cpu_split``: user and system time and minor page faults of the run with the least CPU time); ``peak_rss_mb_*`` is the
process's peak resident memory after each size (monotone: the larger batch runs last), ``rss_before_mb`` the
resident memory before the first run. ``ratio`` = time(batch) / time(1): the target is at most 3.

Writes ``DIR/results.json`` and prints it; ``--profile`` also prints the operators that take the time of one
run of the large batch (torch.profiler, self CPU time, grouped by input shape) and writes ``DIR/profile.txt``.
Where the time goes and what arithmetic remains: docs/theory.md, section 4.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import resource
import time

import torch

from _bench import add_threads_argument, bench_provenance, load_check, set_threads


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def exploration(batch: int, substeps: int):
    """The inputs of one batched exploration: (system, x0, keyword arguments of simulate)."""
    from arrl_torch import SumOfSines, consensus_network, paper_camouflage
    system, su = consensus_network("printed")
    g = torch.Generator().manual_seed(batch)
    x0 = su["x0"] + 0.1 * torch.randn(batch, system.n, generator=g, dtype=system.dtype)
    probe = SumOfSines.random(system.m, n_sines=20, band=(1.0, 100.0), seed=1, batch_shape=(batch,))
    kw = dict(dt=su["dt"], n_samples=su["n_samples"], substeps=substeps, probe=probe,
              camouflage=paper_camouflage(system.n, system.m))
    return system, x0, kw


def time_batch(batch: int, substeps: int, repeat: int):
    """Best wall and CPU time of ``repeat`` runs after a warm-up, with the user / system split and the minor page
    faults (first touches of fresh memory) of the run with the least CPU time."""
    from arrl_torch import simulate
    system, x0, kw = exploration(batch, substeps)
    simulate(system, x0, **kw)
    best, cpu, split = float("inf"), float("inf"), None
    for _ in range(repeat):
        r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
        traj = simulate(system, x0, **kw)
        wall, r1 = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF)
        c = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
        best = min(best, wall)
        if c < cpu:
            cpu, split = c, dict(user_s=r1.ru_utime - r0.ru_utime, sys_s=r1.ru_stime - r0.ru_stime,
                                 minor_faults=r1.ru_minflt - r0.ru_minflt)
    assert traj.Ixx.shape == (batch, kw["n_samples"], system.n * (system.n + 1) // 2)
    assert bool(torch.isfinite(traj.Ixpsi).all())
    return best, cpu, split


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=pathlib.Path, default=pathlib.Path("results/bench_simulation"))
    add_threads_argument(ap)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--substeps", type=int, default=10)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--profile", action="store_true", help="profile one run of the large batch")
    args = ap.parse_args(argv)
    set_threads(args.threads)
    warning = load_check()
    import os
    res = dict(benchmark="simulation", batch=args.batch, substeps=args.substeps, threads=args.threads,
               torch=torch.__version__, load_average=list(os.getloadavg()), rss_before_mb=_rss_mb())
    res["batch1_s"], res["batch1_cpu_s"], res["batch1_cpu_split"] = time_batch(1, args.substeps, args.repeat)
    res["peak_rss_mb_batch1"] = _rss_mb()
    res[f"batch{args.batch}_s"], res[f"batch{args.batch}_cpu_s"], res[f"batch{args.batch}_cpu_split"] = time_batch(
        args.batch, args.substeps, args.repeat)
    res[f"peak_rss_mb_batch{args.batch}"] = _rss_mb()
    res["ratio"] = res[f"batch{args.batch}_s"] / res["batch1_s"]
    res["ratio_cpu"] = res[f"batch{args.batch}_cpu_s"] / res["batch1_cpu_s"]
    res["systems_per_s"] = args.batch / res[f"batch{args.batch}_s"]
    res["provenance"] = bench_provenance(warning)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(res, indent=2) + "\n")
    print(json.dumps({k: v for k, v in res.items() if k != "provenance"}, indent=2))
    if args.profile:
        table = profile_batch(args.batch, args.substeps)
        (args.out / "profile.txt").write_text(table + "\n")
        print(table)
    return res


def profile_batch(batch: int, substeps: int, rows: int = 25) -> str:
    """The operators of one exploration of ``batch`` systems by self CPU time (torch.profiler)."""
    from torch.profiler import ProfilerActivity, profile
    from arrl_torch import simulate
    system, x0, kw = exploration(batch, substeps)
    simulate(system, x0, **kw)
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        simulate(system, x0, **kw)
    return prof.key_averages(group_by_input_shape=True).table(sort_by="self_cpu_time_total", row_limit=rows,
                                                              max_name_column_width=24, max_shapes_column_width=60)


if __name__ == "__main__":
    main()
