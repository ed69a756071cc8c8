"""The camouflage design over seeds and budgets, through arrl_torch.sweep (``camouflage_design.py --sweep``).

One cell = (system, gamma_scale, draw): the design problem of ``system`` with ISS bound ``gamma_scale``
times the paper's, every design of the study (the optimisers and the game seeded from the cell's
SeedSequence seed) assessed at evaluation accuracy; the cell function is the study's own
(``camouflage_design.design_cell``), this module holds the grid, summary, figure and report.
The row holds, per design, the covert damage against the trained learning attacker and the exact one on
the LS eavesdropper's model, both attacker identification errors, the learner's error, the exploration
energy ratio and the detection time. Cells are independent (one per task); re-running the same sweep in
the same DIR computes only the missing cells.
"""
from __future__ import annotations

import pathlib
import statistics

from _common import check, pyplot
from _plots import tight_layout

from arrl_torch.sweep import Grid, Sweep, make_backend, run_sweep, write_table

METRICS = ("covert_damage", "covert_damage_trained", "attacker_id_error_ls", "attacker_id_error_aware",
           "arrl_rel_error", "energy_ratio", "sup_norm_F", "detection_time")


def make_sweep(cell, system: str, gamma_scales, draws: int, quick: bool, eps: float, seed: int) -> Sweep:
    """The grid (system, gamma_scale, draw) with ``cell(params, seed) -> {metric__design: number}``."""
    grid = Grid.product(system=(system,), gamma_scale=tuple(float(g) for g in gamma_scales), draw=range(draws),
                        quick=(bool(quick),), eps=(float(eps),))
    return Sweep("camouflage_design_sweep", grid, cell=cell, task_size=1, root_seed=seed, version="1",
                 volatile=("seconds",), cost=lambda q: q["gamma_scale"])


def summarize(rows: list, designs) -> dict:
    """Per gamma_scale and design: median, min and max over the seeds of each metric."""
    out: dict = {}
    for gs in sorted({r["gamma_scale"] for r in rows}):
        rs = [r for r in rows if r["gamma_scale"] == gs]
        entry = {"gamma": rs[0]["gamma"], "draws": len(rs), "designs": {}}
        for d in designs:
            per = {}
            for k in METRICS:
                vals = [r[f"{k}__{d}"] for r in rs if r.get(f"{k}__{d}") is not None]
                per[k] = None if not vals else dict(median=statistics.median(vals), min=min(vals), max=max(vals),
                                                    n=len(vals))
            entry["designs"][d] = per
        out[f"{gs:g}"] = entry
    return out


def plot(summary: dict, designs, system: str, path: pathlib.Path) -> str:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for d in designs:
        xs, med, lo, hi = [], [], [], []
        for e in summary.values():
            s = e["designs"][d]["covert_damage_trained"]
            if s is None:
                continue
            xs.append(e["gamma"]), med.append(s["median"]), lo.append(s["min"]), hi.append(s["max"])
        if xs:
            ax.plot(xs, med, marker="o", label=d)
            ax.fill_between(xs, lo, hi, alpha=0.15)
    ax.set_xlabel("camouflage budget gamma (ISS bound on sup ||F(t)||_2)")
    ax.set_ylabel("covert damage, trained learning attacker (cost units)")
    ax.set_yscale("log")
    ax.set_title(f"{system}: covert damage vs budget (median, range over seeds)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    tight_layout(fig)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return (f"Covert damage of the trained learning attacker against each design, median over the seeds with "
            f"the min-max band, against the camouflage budget gamma ({system}).")


def sweep_main(args, out: pathlib.Path, log, *, cell, designs, arrl_tol: float) -> dict:
    """Run the seed x budget sweep of ``camouflage_design.py --sweep`` with the study's ``cell``, its
    ``designs`` and its learner tolerance ``arrl_tol``; returns the results payload."""
    scales = args.sweep_gammas or (1.0,)
    sweep = make_sweep(cell, args.system, scales, args.sweep_seeds, args.quick, args.eps, args.seed)
    backend = make_backend(args.backend, workers=args.workers, address=args.address, threads=args.threads)
    log(f"sweep: {len(sweep.grid)} cells ({len(scales)} budgets x {args.sweep_seeds} seeds), backend {args.backend}")
    res = run_sweep(sweep, out / "sweep", backend=backend, progress=not args.no_progress)
    write_table(out / "table.jsonl", res.table())
    if res.failures:
        write_table(out / "failures.jsonl", res.failures)
    rows = res.rows
    summary = summarize(rows, designs)
    caption = plot(summary, designs, args.system, out / "sweep_damage_vs_gamma.png") if rows else None
    worst_arrl = max((r[f"arrl_rel_error__{d}"] for r in rows for d in designs
                      if r.get(f"arrl_rel_error__{d}") is not None), default=None)
    checks = {
        "no_failed_cells": check(not res.failures, f"{len(res.failures)} failed cells of {len(sweep.grid)}"),
        "arrl_exact": check(worst_arrl is not None and worst_arrl <= arrl_tol,
                            f"largest learner error over every cell and design: "
                            + ("none" if worst_arrl is None else f"{worst_arrl:.2e}") + f", required <= {arrl_tol:g}"),
    }
    stats = {k: res.stats[k] for k in ("backend", "workers", "cells_total", "cells_computed", "cells_reused",
                                       "failures", "tasks_total", "tasks_run", "startup_s", "elapsed_s")}
    return dict(study="camouflage_design_sweep", system=args.system, quick=args.quick, seed=args.seed,
                gamma_scales=list(scales), seeds=args.sweep_seeds, summary=summary, sweep=stats,
                figures={"sweep_damage_vs_gamma.png": caption} if caption else {}, acceptance_checks=checks)


def report(payload: dict) -> str:
    L = [f"# Camouflage design sweep: {payload['system']}", "",
         f"{payload['seeds']} seeds x {len(payload['gamma_scales'])} budgets (gamma = scale x the paper's bound); "
         f"backend {payload['sweep']['backend']}, {payload['sweep']['cells_computed']} cells computed, "
         f"{payload['sweep']['cells_reused']} reused, {payload['sweep']['failures']} failed.", "",
         "Covert damage of the trained learning attacker, median [min, max] over seeds:", "",
         "| gamma | " + " | ".join(payload["summary"][next(iter(payload["summary"]))]["designs"]) + " |",
         "|---" * (1 + len(payload["summary"][next(iter(payload["summary"]))]["designs"])) + "|"]
    for e in payload["summary"].values():
        cells = []
        for d, per in e["designs"].items():
            s = per["covert_damage_trained"]
            cells.append("n/a" if s is None else f"{s['median']:.4g} [{s['min']:.4g}, {s['max']:.4g}]")
        L.append(f"| {e['gamma']:.4g} | " + " | ".join(cells) + " |")
    L += ["", "## Acceptance", ""]
    for k, c in payload["acceptance_checks"].items():
        L.append(f"- {k}: {'PASS' if c['passed'] else 'FAIL'} ({c['detail']})")
    if payload["figures"]:
        L += ["", "## Figures", ""] + [f"- `{k}`: {v}" for k, v in payload["figures"].items()]
    return "\n".join(L) + "\n"
