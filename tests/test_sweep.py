"""The sweep API: stable keys and seeds, serial vs Ray, resume after a killed driver, retries and failure
records, provenance, atomic files and the experiment folder's completion marker."""
import hashlib
import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from arrl_torch import ParameterError, lqr
from arrl_torch.sweep import (COMPLETE, INCOMPLETE, Grid, RayBackend, ResultStore, RunFolder, SerialBackend, Sweep,
                              append_jsonl, atomic_open, atomic_write_text, cell_key, cell_seed, folder_status,
                              read_jsonl, read_table, run_sweep, write_table)

TESTS = pathlib.Path(__file__).resolve().parent
ROOT = TESTS.parent
KILL_AFTER = 4                  # cells in the store before the driver is killed
SLOW_CELL_S = 0.25              # per cell in the resume test: long enough to kill the driver mid-sweep
RESUME_TIMEOUT_S = 120          # guards the polling loop only


# ---------------------------------------------------------------------------------------------------
# Cells used by the tests (module level: the Ray workers and the subprocess import them by name).

def lqr_cells(params, seeds):
    """Batched: LQR of a seeded random plant per cell (torch, float64); numbers that show any bit change."""
    n = params[0]["n"]
    A = torch.tensor(np.stack([np.random.default_rng(s).standard_normal((n, n)) for s in seeds]))
    B = torch.tensor(np.stack([np.random.default_rng([s, 1]).standard_normal((n, 1)) for s in seeds]))
    q = torch.tensor([p["q"] for p in params], dtype=torch.float64)
    Q = q[:, None, None] * torch.eye(n, dtype=torch.float64)
    sol = lqr(A, B, Q, torch.eye(1, dtype=torch.float64).expand(len(params), 1, 1))
    return [{"K_norm": float(torch.linalg.matrix_norm(sol.K[i])), "P_trace": float(sol.P[i].trace()),
             "K00": float(sol.K[i, 0, 0]), "wall_s": 0.0} for i in range(len(params))]


def lqr_sweep(root_seed=0):
    grid = Grid.product(n=[2, 3], q=[0.5, 1.0, 2.0], draw=range(3))
    return Sweep("lqr_test", grid, cell_batch=lqr_cells, shape=("n",), task_size=4, root_seed=root_seed,
                 volatile=("wall_s",))


def slow_cell(params, seed):
    time.sleep(SLOW_CELL_S)
    return {"value": float(np.random.default_rng(seed).standard_normal()), "x2": params["x"] ** 2}


def slow_sweep():
    return Sweep("slow_test", Grid.product(x=range(12)), cell=slow_cell, task_size=1)


def _run_slow_in_subprocess(store):       # entry point of the killed driver
    run_sweep(slow_sweep(), store, backend=SerialBackend(), progress=False)


def flaky_cells(params, seeds):
    """Raises for cell x == 3 on every attempt; for x == 5 only on the first attempt. Attempts are logged in
    files (the workers are other processes)."""
    log = pathlib.Path(params[0]["log"])
    out = []
    for p, s in zip(params, seeds):
        with open(log / f"attempt_{p['x']}", "a") as f:
            f.write("x\n")
        if p["x"] == 3:
            raise ZeroDivisionError(f"cell x={p['x']} always fails")
        if p["x"] == 5 and len((log / "attempt_5").read_text().split()) == 1:
            raise OSError("cell x=5 fails once")
        out.append({"y": float(p["x"]) + 0.5})
    return out


def flaky_sweep(log):
    return Sweep("flaky_test", Grid.product(log=[str(log)], x=range(8)), cell_batch=flaky_cells, shape=("log",),
                 task_size=4)


# ---------------------------------------------------------------------------------------------------
# Keys and seeds

def test_cell_key_is_sha256_of_canonical_json_and_order_free():
    p = {"n": 4, "sigma": 0.001, "alg": "alg1", "flag": True, "band": (0.1, 10.0)}
    text = '{"alg":"alg1","band":[0.1,10.0],"flag":true,"n":4,"sigma":0.001}'
    assert cell_key(p) == hashlib.sha256(text.encode()).hexdigest()[:32]
    assert cell_key(dict(reversed(list(p.items())))) == cell_key(p)
    assert cell_key({**p, "n": 4.0}) != cell_key(p)             # 4 and 4.0 are different parameters


def test_cell_seed_is_seedsequence_of_root_and_digest_and_process_independent():
    p = {"n": 3, "q": 1.0}
    digest = hashlib.sha256(b'{"n":3,"q":1.0}').digest()
    words = [int.from_bytes(digest[i:i + 4], "little") for i in range(0, 32, 4)]
    ref = int(np.random.SeedSequence([7] + words).generate_state(1, dtype=np.uint64)[0]) >> 1
    assert cell_seed(p, 7) == ref and cell_seed(p, 8) != ref
    code = "from arrl_torch.sweep import cell_seed; print(cell_seed({'q': 1.0, 'n': 3}, 7))"
    env = {**os.environ, "PYTHONHASHSEED": "123", "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    assert int(out.stdout) == ref


def test_grid_product_dependent_axis_filter_and_duplicates():
    g = Grid.product(n=[2, 4], m=lambda c: (1, c["n"] // 2, c["n"]), k=["a"])
    assert [(c["n"], c["m"]) for c in g] == [(2, 1), (2, 2), (4, 1), (4, 2), (4, 4)]   # (2, 1) deduplicated
    assert len(g.where(lambda c: c["m"] > 1)) == 3
    with pytest.raises(ParameterError, match="appears twice"):
        Grid.of([{"a": 1}, {"a": 1}])
    with pytest.raises(ParameterError, match="JSON scalar"):
        Grid.of([{"a": object()}])


def test_partition_is_a_function_of_the_grid_only():
    sw = lqr_sweep()
    tasks = sw.tasks()
    assert [len(t) for t in tasks] == [4, 4, 1, 4, 4, 1]          # groups n = 2, n = 3 of 9 cells, chunks of 4
    assert all(len({json.dumps(p["n"]) for p in t.params}) == 1 for t in tasks)
    assert [t.keys for t in tasks] == [t.keys for t in lqr_sweep().tasks()]


def test_order_of_the_grid_does_not_change_a_cell_computed_alone(tmp_path):
    """With single-cell tasks the grid's order is irrelevant. (In a batch a cell may depend in the last bits on
    its companions, e.g. a batched Newton iteration stopping when the whole batch has converged; the partition
    is a function of the sweep, so runs, backends and resumes still agree bit for bit.)"""
    sw = lqr_sweep()
    forward = Sweep("lqr_test", sw.grid, cell=lambda p, s: lqr_cells([p], [s])[0], task_size=1)
    backward = Sweep("lqr_test", Grid.of(reversed(list(sw.grid))), cell_batch=lqr_cells, shape=("n",), task_size=1)
    a = run_sweep(forward, tmp_path / "a", progress=False).table()
    b = run_sweep(backward, tmp_path / "b", progress=False).table()
    key = lambda r: (r["n"], r["q"], r["draw"])  # noqa: E731
    assert sorted(a, key=key) == sorted(b, key=key)


# ---------------------------------------------------------------------------------------------------
# Store, resume

def test_second_run_reuses_everything(tmp_path):
    first = run_sweep(lqr_sweep(), tmp_path, progress=False)
    assert first.stats["cells_computed"] == 18 and first.stats["cells_reused"] == 0
    second = run_sweep(lqr_sweep(), tmp_path, progress=False)
    assert second.stats["cells_computed"] == 0 and second.stats["cells_reused"] == 18
    assert second.table() == first.table()


def test_store_refuses_another_version_or_seed(tmp_path):
    run_sweep(lqr_sweep(), tmp_path, progress=False)
    other = lqr_sweep()
    other.version = "2"
    with pytest.raises(ParameterError, match="version"):
        run_sweep(other, tmp_path, progress=False)
    with pytest.raises(ParameterError, match="root seed"):
        run_sweep(lqr_sweep(root_seed=1), tmp_path, progress=False)


def test_resume_after_killed_driver_computes_only_the_missing_cells(tmp_path):
    store = tmp_path / "store"
    code = (f"import sys; sys.path.insert(0, {str(TESTS)!r}); import test_sweep as t; "
            f"t._run_slow_in_subprocess({str(store)!r})")
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    t0 = time.monotonic()
    try:
        while len(read_jsonl(store / "cells.jsonl")) < KILL_AFTER:
            assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
            assert time.monotonic() - t0 < RESUME_TIMEOUT_S
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
        proc.stderr.close()
    done = len(read_jsonl(store / "cells.jsonl"))
    assert KILL_AFTER <= done < 12
    runs = read_jsonl(store / "runs.jsonl")
    assert [r["event"] for r in runs] == ["start"]                # the killed run never ended
    with open(store / "cells.jsonl", "ab") as f:                   # and a torn last line, as a crash mid-write
        f.write(b'{"key": "0123", "params": {"x"')
    resumed = run_sweep(slow_sweep(), store, progress=False)
    assert resumed.stats["cells_reused"] == done
    assert resumed.stats["cells_computed"] == 12 - done
    fresh = run_sweep(slow_sweep(), tmp_path / "fresh", progress=False)
    assert resumed.table() == fresh.table()
    assert len(read_jsonl(store / "cells.jsonl")) == 12           # torn line cut off before appending


def test_jsonl_ignores_torn_last_line_and_atomic_write_keeps_old_file(tmp_path):
    f = tmp_path / "t.jsonl"
    append_jsonl(f, [{"a": 1}, {"a": 2}])
    with open(f, "ab") as h:
        h.write(b'{"a": 3')
    assert read_jsonl(f) == [{"a": 1}, {"a": 2}]
    append_jsonl(f, [{"a": 4}])
    assert read_jsonl(f) == [{"a": 1}, {"a": 2}, {"a": 4}]
    g = tmp_path / "x.txt"
    atomic_write_text(g, "old")
    with pytest.raises(KeyError):
        with atomic_open(g) as h:
            h.write("half of the new")
            raise KeyError("interrupted")
    assert g.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["t.jsonl", "x.txt"]


def test_tables_jsonl_and_parquet_round_trip(tmp_path):
    rows = run_sweep(lqr_sweep(), tmp_path / "s", progress=False).table()
    assert read_table(write_table(tmp_path / "t.jsonl", rows)) == rows
    pytest.importorskip("pyarrow")
    assert read_table(write_table(tmp_path / "t.parquet", rows)) == rows


# ---------------------------------------------------------------------------------------------------
# Failures

def _check_flaky(res, log):
    assert [f["x"] for f in res.failures] == [3]
    f = res.failures[0]
    assert f["error_type"] == "ZeroDivisionError" and "always fails" in f["error_message"]
    assert f["attempts"] == 3 and "flaky_cells" in f["traceback"]
    assert sorted(r["x"] for r in res.rows) == [0, 1, 2, 4, 5, 6, 7]
    assert all(r["y"] == r["x"] + 0.5 for r in res.rows)
    # The batch (cells 0-3) was tried 1 + 2 times, then cell 3 alone 1 + 2 times.
    assert len((log / "attempt_3").read_text().split()) == 6
    assert len((log / "attempt_5").read_text().split()) >= 2      # failed once, then succeeded on a retry


def test_serial_failing_task_is_retried_then_reported_with_its_cell(tmp_path):
    log = tmp_path / "log"
    log.mkdir()
    res = run_sweep(flaky_sweep(log), tmp_path / "store", backend=SerialBackend(retries=2), progress=False)
    _check_flaky(res, log)
    rec = read_jsonl(tmp_path / "store" / "failures.jsonl")
    assert len(rec) == 1 and rec[0]["params"]["x"] == 3 and rec[0]["error"]["type"] == "ZeroDivisionError"
    assert res.stats["failures"] == 1 and res.stats["cells_computed"] == 7


def test_provenance_is_written(tmp_path):
    res = run_sweep(lqr_sweep(), tmp_path, backend=SerialBackend(threads=1), progress=False)
    prov = json.loads((tmp_path / "provenance.json").read_text())
    for k in ("package", "git_commit", "torch", "numpy", "scipy", "threads", "device", "spec", "time"):
        assert k in prov
    assert prov["torch"] == torch.__version__ and prov["numpy"] == np.__version__ and prov["threads"] == 1
    assert prov["spec"]["grid_digest"] == lqr_sweep().grid.digest() and prov["backend"]["backend"] == "serial"
    assert [r["event"] for r in read_jsonl(tmp_path / "runs.jsonl")] == ["start", "end"]
    assert res.provenance["run"] == read_jsonl(tmp_path / "runs.jsonl")[0]["run"]


def test_serial_backend_restores_the_thread_count(tmp_path):
    before = torch.get_num_threads()
    run_sweep(lqr_sweep(), tmp_path, backend=SerialBackend(threads=1), progress=False)
    assert torch.get_num_threads() == before


# ---------------------------------------------------------------------------------------------------
# Experiment folder

def test_interrupted_experiment_folder_is_marked_incomplete(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        with RunFolder(out, command=["study"], log=None) as run:
            run.write_json("results.json", {"partial": True})
            raise KeyboardInterrupt
    st = folder_status(out)
    assert st["state"] == "incomplete" and "KeyboardInterrupt" in st["marker"]["error"]
    assert not (out / COMPLETE).exists()
    messages = []
    with RunFolder(out, command=["study"], spec={"a": 1}, log=messages.append, keep=("sweep",)) as run:
        assert (out / INCOMPLETE).exists()
        run.write_json("results.json", {"partial": False})
    assert "replacing an INCOMPLETE run" in messages[0] and "results.json" in messages[0]
    st = folder_status(out)
    assert st["state"] == "complete" and not (out / INCOMPLETE).exists()
    assert st["marker"]["replaced"]["previous_state"] == "incomplete"
    assert st["marker"]["files"] == ["results.json"] and st["marker"]["provenance"]["spec"] == {"a": 1}


def test_killed_experiment_leaves_incomplete_marker(tmp_path):
    out = tmp_path / "out"
    code = ("import time; from arrl_torch.sweep import RunFolder\n"
            f"with RunFolder({str(out)!r}, log=None) as run:\n"
            "    run.write_text('a.txt', 'x'); print('ready', flush=True); time.sleep(60)\n")
    proc = subprocess.Popen([sys.executable, "-c", code], env={**os.environ, "PYTHONPATH": str(ROOT)},
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    proc.kill()
    proc.wait()
    proc.stdout.close()
    assert folder_status(out)["state"] == "incomplete"


# ---------------------------------------------------------------------------------------------------
# Ray (skipped when Ray is not installed)

@pytest.fixture(scope="module")
def ray_local():
    ray = pytest.importorskip("ray")
    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield ray
    if started:
        ray.shutdown()


def test_serial_and_ray_two_workers_give_identical_tables(tmp_path, ray_local):
    serial = run_sweep(lqr_sweep(), tmp_path / "serial", backend=SerialBackend(threads=1), progress=False)
    backend = RayBackend(threads=1)
    ray_res = run_sweep(lqr_sweep(), tmp_path / "ray", backend=backend, progress=False)
    assert ray_res.stats["backend"] == "ray" and ray_res.stats["workers"] == 2
    assert ray_res.table() == serial.table()                        # bit for bit (JSON floats round-trip)
    workers = {r["meta"]["worker"] for r in read_jsonl(tmp_path / "ray" / "cells.jsonl")}
    assert all(w.split(":")[1] != str(os.getpid()) for w in workers)   # computed in worker processes
    assert ray_local.is_initialized()                                # a Ray it did not start is left running


def test_ray_failing_task_is_retried_then_reported_with_its_cell(tmp_path, ray_local):
    log = tmp_path / "log"
    log.mkdir()
    res = run_sweep(flaky_sweep(log), tmp_path / "store", backend=RayBackend(retries=2), progress=False)
    _check_flaky(res, log)


_FRESH_RAY = r"""
import json, os, sys
sys.path.insert(0, sys.argv[1])
import torch
torch.set_num_threads(2)
from arrl_torch.sweep import RayBackend, SerialBackend, run_sweep
from test_sweep import lqr_sweep
serial = run_sweep(lqr_sweep(), sys.argv[2] + "/serial", backend=SerialBackend(threads=1), progress=False)
backend = RayBackend(workers=2, threads=1)
res = run_sweep(lqr_sweep(), sys.argv[2] + "/ray", backend=backend, progress=False)
import ray
print("RESULT", json.dumps({"same": res.table() == serial.table(), "driver_tasks": res.stats["driver_tasks"],
                  "threads_after": torch.get_num_threads(),
                  "tasks": res.stats["tasks_run"], "workers": res.stats["workers"],
                  "pids": sorted({int(r["meta"]["worker"].split(":")[1]) == os.getpid()
                                  for r in res.store.finished().values()})}))
"""


def test_ray_started_by_the_backend_lets_the_driver_work_and_gives_the_same_table(tmp_path):
    """A Ray the backend starts itself: the driver runs the smallest tasks while ``ray.init`` runs, the table
    is bit-identical to the serial one, and the background shutdown finishes before the interpreter exits."""
    pytest.importorskip("ray")
    proc = subprocess.run([sys.executable, "-c", _FRESH_RAY, str(pathlib.Path(__file__).parent), str(tmp_path)],
                          capture_output=True, text=True, timeout=300,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads([l for l in proc.stdout.splitlines() if l.startswith("RESULT ")][-1][7:])
    assert out["same"] and out["workers"] == 2
    assert out["tasks"] == len(lqr_sweep().tasks())
    assert 1 <= out["driver_tasks"] <= out["tasks"]          # ray.init takes seconds; these tasks milliseconds
    assert out["threads_after"] == 2                          # the driver's torch threads are restored



_EARLY_RAY = r"""
import json, os, sys
sys.path.insert(0, sys.argv[1])
sys.path.insert(0, sys.argv[3])
from _ray_early import boot_local_ray
early = boot_local_ray(["--backend", "ray", "--workers", "2"], ["torch", "arrl_torch.sweep", "test_sweep"],
                       ["arrl_torch.sweep.backends"])
import ray
from arrl_torch.sweep import RayBackend, SerialBackend, run_sweep
from arrl_torch.sweep.backends import _join_shutdown
from test_sweep import lqr_sweep
started = ray.is_initialized()
from _ray_early import _WARM_UP
ray_warmed = ray.get(_WARM_UP)
serial = run_sweep(lqr_sweep(), sys.argv[2] + "/serial", backend=SerialBackend(threads=1), progress=False)
res = run_sweep(lqr_sweep(), sys.argv[2] + "/ray", backend=RayBackend(threads=1, shutdown=True), progress=False)
_join_shutdown()
print("RESULT", json.dumps({"started": started, "same": res.table() == serial.table(),
                            "workers": res.stats["workers"], "driver_tasks": res.stats["driver_tasks"],
                            "stopped": not ray.is_initialized(), "early": sorted(early),
                            "warmed": ray_warmed}))
"""


def test_ray_started_before_the_imports_is_used_and_stopped_with_shutdown_true(tmp_path):
    """experiments/_ray_early.py starts Ray while the imports run; RayBackend(shutdown=True) uses that instance
    (same table as serial) and stops it when the sweep ends."""
    pytest.importorskip("ray")
    experiments = pathlib.Path(__file__).resolve().parents[1] / "experiments"
    proc = subprocess.run([sys.executable, "-c", _EARLY_RAY, str(pathlib.Path(__file__).parent), str(tmp_path),
                           str(experiments)], capture_output=True, text=True, timeout=300,
                          env={**{k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads([l for l in proc.stdout.splitlines() if l.startswith("RESULT ")][-1][7:])
    assert out["started"] and out["same"] and out["workers"] == 2
    assert out["driver_tasks"] == 0                      # Ray was up before the sweep: nothing to bridge
    assert out["stopped"]
    assert out["early"] == ["imports_s", "ray_init_s", "total_s"]
    assert out["warmed"] == [True, True]                 # one warm-up per CPU, each imported the package


def test_ray_backend_shutdown_argument_is_checked():
    with pytest.raises(ParameterError):
        RayBackend(shutdown="yes")
