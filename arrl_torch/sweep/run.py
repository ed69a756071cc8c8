"""Run a sweep: skip what the store already has, compute the rest on a backend, record every cell as it
finishes, retry and isolate failures, and report."""
from __future__ import annotations

import sys
import time
import uuid
from dataclasses import dataclass, field
from typing import Any, Callable, Optional, Union

from ..errors import ParameterError
from .backends import Outcome, SerialBackend
from .provenance import provenance as _provenance
from .spec import Sweep, Task
from .store import ResultStore, write_table

__all__ = ["run_sweep", "SweepResult"]


@dataclass
class SweepResult:
    """Outcome of :func:`run_sweep`.

    Attributes
    ----------
    sweep : Sweep
    rows : list of dict, one per finished cell in grid order: the cell's parameters, ``seed``, and its
        result columns
    failures : list of dict, one per cell of the grid that failed after its retries: parameters,
        ``seed``, ``error_type``, ``error_message``, ``attempts``, ``traceback``
    stats : dict, ``backend``, ``workers``, ``cells_total``, ``cells_computed``, ``cells_reused``,
        ``failures``, ``tasks_total``, ``tasks_run``, ``elapsed_s``, ``startup_s``, ``driver_tasks`` (tasks the
        driver ran while Ray started)
    provenance : dict, see :func:`arrl_torch.sweep.provenance`
    """

    sweep: Sweep
    rows: list
    failures: list
    stats: dict
    provenance: dict
    store: Optional[ResultStore] = None
    meta: dict = field(default_factory=dict)

    def table(self, *, volatile: bool = True) -> list[dict]:
        """The rows; with ``volatile=False`` without the sweep's volatile columns (timings), so that two
        runs of the same sweep compare equal."""
        if volatile:
            return [dict(r) for r in self.rows]
        drop = set(self.sweep.volatile)
        return [{k: v for k, v in r.items() if k not in drop} for r in self.rows]

    def write_table(self, path, *, volatile: bool = True):
        """Write :meth:`table` atomically as ``.jsonl`` or ``.parquet``."""
        return write_table(path, self.table(volatile=volatile))


class _Progress:
    def __init__(self, spec, total: int, initial: int, name: str):
        self.total, self.done, self.failed = total, initial, 0
        self.callback: Optional[Callable] = spec if callable(spec) else None
        self.bar = None
        self.t0 = time.perf_counter()
        self.initial = initial
        self.last_print = 0.0
        self.quiet = spec is False or spec is None
        if spec is True:
            try:
                from tqdm.auto import tqdm
            except ImportError:
                tqdm = None
            if tqdm is not None:
                self.bar = tqdm(total=total, initial=initial, desc=name, unit="cell", file=sys.stderr,
                                dynamic_ncols=True, mininterval=0.5)
                self.bar.set_postfix(failed=0, refresh=False)

    def update(self, done: int = 0, failed: int = 0) -> None:
        self.done += done
        self.failed += failed
        if self.bar is not None:
            self.bar.update(done + failed)
            if failed:
                self.bar.set_postfix(failed=self.failed, refresh=False)
        elif self.callback is not None:
            self.callback({"done": self.done, "failed": self.failed, "total": self.total,
                           "elapsed_s": time.perf_counter() - self.t0})
        elif not self.quiet:
            now = time.perf_counter()
            finished = self.done + self.failed
            if now - self.last_print > 5.0 or finished == self.total:
                self.last_print = now
                rate = (finished - self.initial) / max(now - self.t0, 1e-9)
                eta = (self.total - finished) / rate if rate > 0 else float("inf")
                print(f"[sweep] {finished}/{self.total} cells, {self.failed} failed, ETA {eta:.0f} s",
                      file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _failure_row(rec: dict) -> dict:
    return {**rec["params"], "seed": rec["seed"], "error_type": rec["error"]["type"],
            "error_message": rec["error"]["message"], "attempts": rec.get("attempts"),
            "traceback": rec["error"].get("traceback")}


def run_sweep(sweep: Sweep, store: Union[str, "ResultStore", Any], *, backend=None,
              progress: Union[bool, Callable, None] = True, retry_failed: bool = True,
              provenance_extra: Optional[dict] = None) -> SweepResult:
    """Compute every cell of ``sweep`` that ``store`` does not hold yet.

    Parameters
    ----------
    sweep : Sweep
    store : ResultStore or directory path
    backend : SerialBackend (default) or RayBackend
    progress : True (tqdm bar on stderr: done/total, failures, ETA; plain lines without tqdm), False, or a
        callable receiving ``{"done", "failed", "total", "elapsed_s"}`` after every task
    retry_failed : re-run cells recorded as failed by an earlier run (default); with False they stay failed
    provenance_extra : dict merged into the run's provenance record

    Returns
    -------
    SweepResult

    Notes
    -----
    The grid is cut into tasks by :meth:`Sweep.tasks` (a function of the grid alone). A task with any
    missing cell is run whole, so every cell is computed in the same batch as in an uninterrupted run;
    only its missing cells are written. Each finished task's cells are appended to the store before the
    next result is awaited. A task that fails after its retries is split: each of its cells is re-run
    alone (with retries), and a cell that still fails is written to the failures table with its
    exception; the rest of the sweep goes on.
    """
    if not isinstance(sweep, Sweep):
        raise ParameterError(f"sweep: expected a Sweep, got {type(sweep).__name__}")
    store = store if isinstance(store, ResultStore) else ResultStore(store)
    backend = backend if backend is not None else SerialBackend()
    t_start = time.perf_counter()
    store.lock()
    try:
        return _run(sweep, store, backend, progress, retry_failed, provenance_extra, t_start)
    finally:
        store.unlock()


def _run(sweep, store, backend, progress, retry_failed, provenance_extra, t_start) -> SweepResult:
    store.bind(sweep.describe())
    grid_keys = sweep.grid.keys
    in_grid = set(grid_keys)
    finished = store.finished()
    failed_before = {r["key"] for r in store.failures()} - set(finished)
    skip = set(finished) | (set() if retry_failed else failed_before)
    reused = sum(1 for k in grid_keys if k in finished)
    tasks = sweep.tasks()
    todo = [t for t in tasks if any(k not in skip for k in t.keys)]
    todo.sort(key=lambda t: -t.cost)           # largest first: better packing, same results
    run_id = uuid.uuid4().hex[:12]
    threads = getattr(backend, "threads", None)
    prov = _provenance(spec=sweep.describe(), threads=threads,
                       extra={"run": run_id, **(provenance_extra or {})})
    cells_todo = sum(1 for t in todo for k in t.keys if k not in skip)
    store.add_run_event({"event": "start", "run": run_id, "time": prov["time"], "cells_total": len(grid_keys),
                         "cells_reused": reused, "cells_todo": cells_todo, "tasks": len(todo),
                         "backend": backend.name, "provenance": prov})
    bar = _Progress(progress, len(grid_keys), reused + sum(1 for k in grid_keys if k in skip and k not in finished),
                    sweep.name)
    computed, new_failures, tasks_run = 0, 0, 0
    interrupted = True
    try:
        backend.start(sweep.cell, sweep.cell_batch)
        prov["backend"] = backend.describe()
        store.write_provenance(prov)
        for t in todo:
            backend.submit(t)
        while backend.pending():
            task, out = backend.next_done()
            tasks_run += 1
            missing = [i for i, k in enumerate(task.keys) if k not in finished]
            if out.ok:
                recs = [_cell_record(task, i, out, run_id) for i in missing]
                store.add_cells(recs)
                for r in recs:
                    finished[r["key"]] = r
                computed += len(recs)
                bar.update(done=len(recs))
            elif len(task) > 1:
                # Find the culprit: every missing cell of the failed task on its own.
                for i in missing:
                    backend.submit(Task(index=task.index, keys=(task.keys[i],), params=(task.params[i],),
                                        seeds=(task.seeds[i],), shape=task.shape, cost=task.cost / len(task),
                                        isolated=True))
            else:
                store.add_failures([{"key": task.keys[0], "params": task.params[0], "seed": task.seeds[0],
                                     "error": out.error, "attempts": out.attempts,
                                     "meta": {"run": run_id, "task": task.index, "isolated": task.isolated}}])
                new_failures += 1
                bar.update(failed=1)
        interrupted = False
    finally:
        bar.close()
        backend.stop()
        elapsed = time.perf_counter() - t_start
        store.add_run_event({"event": "end", "run": run_id, "interrupted": interrupted, "cells_computed": computed,
                             "failures": new_failures, "tasks_run": tasks_run, "elapsed_s": elapsed})
    latest_failure: dict = {}
    for r in store.failures():
        if r["key"] in in_grid and r["key"] not in finished:
            latest_failure[r["key"]] = r
    rows = [_row(finished[k]) for k in grid_keys if k in finished]
    failures = [_failure_row(latest_failure[k]) for k in grid_keys if k in latest_failure]
    desc = backend.describe()
    stats = {"backend": backend.name, "workers": desc.get("workers"), "cells_total": len(grid_keys),
             "cells_computed": computed, "cells_reused": reused, "failures": len(failures),
             "tasks_total": len(tasks), "tasks_run": tasks_run, "elapsed_s": elapsed,
             "startup_s": desc.get("startup_s"), "driver_tasks": desc.get("driver_tasks", 0)}
    return SweepResult(sweep=sweep, rows=rows, failures=failures, stats=stats, provenance=prov, store=store)


def _cell_record(task: Task, i: int, out: Outcome, run_id: str) -> dict:
    return {"key": task.keys[i], "params": task.params[i], "seed": task.seeds[i], "result": out.results[i],
            "meta": {"run": run_id, "task": task.index, "task_cells": len(task), "isolated": task.isolated,
                     "task_elapsed_s": out.elapsed_s, "worker": out.worker, "attempts": out.attempts}}


def _row(rec: dict) -> dict:
    return {**rec["params"], "seed": rec["seed"], **rec["result"]}
