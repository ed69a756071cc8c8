"""Helpers shared by the experiment scripts: arguments, atomic output files, progress, acceptance checks,
and the detector Monte Carlo of the consensus and Kundur studies.

    from _common import make_parser, write_json, Progress, check, finish, detector_monte_carlo
"""
from __future__ import annotations

import argparse
import contextlib
import functools
import json
import math
import os
import pathlib
import platform
import subprocess
import sys
import time
from typing import Any

import numpy as np
import torch

from arrl_torch.detect import ResidualDetector, SetPointDetector, add_measurement_noise
from arrl_torch.metrics import detection_time

__all__ = ["make_parser", "add_sweep_arguments", "importable", "prepare_out", "to_jsonable", "atomic_path", "write_text", "write_json", "Progress",
           "pyplot", "add_threads_argument", "set_threads", "blas_threads", "blas_thread_counts", "keep_freed_memory",
           "single_thread", "provenance",
           "machine_load_warning", "rel_fro", "check", "finish", "run", "complete_folders", "detector_monte_carlo"]


THREADS_HELP = ("torch intra-op threads of this process, and of the OpenBLAS pools NumPy and SciPy use (default 1: "
                "the problems are small, and on a busy machine torch's default thread pool made learning 256 random "
                "4x2 systems 40-100 times slower)")


def add_threads_argument(parser: argparse.ArgumentParser, default: int = 1) -> argparse.ArgumentParser:
    """Add ``--threads N`` (torch intra-op threads, default ``default``) to ``parser``; return it."""
    parser.add_argument("--threads", type=int, default=default, metavar="N", help=THREADS_HELP)
    return parser


def add_sweep_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the sweep options (``--backend serial|ray``, ``--workers N``, ``--address ADDR``,
    ``--no-progress``) of a study that runs its grid through :mod:`arrl_torch.sweep`; return the parser."""
    parser.add_argument("--backend", choices=("serial", "ray"), default="serial",
                        help="where the grid's cells run (default serial: this process, no Ray)")
    parser.add_argument("--workers", type=int, default=None,
                        help="Ray, local mode: CPUs of the local instance (default: all cores)")
    parser.add_argument("--address", default=None,
                        help="Ray cluster address (default: RAY_ADDRESS, else a local instance)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar over the cells")
    return parser


def importable(fn):
    """``fn`` taken from its script imported as a module when the script runs as ``__main__``.

    Ray workers then import the cell function by name (the driver ships its ``sys.path``) instead of
    unpickling a copy of it, which cannot carry the module-level caches (``functools.lru_cache``) it uses."""
    if getattr(fn, "__module__", None) != "__main__":
        return fn
    import importlib
    name = pathlib.Path(sys.modules["__main__"].__file__).stem
    return getattr(importlib.import_module(name), fn.__name__)


def make_parser(description: str, *, default_out: str) -> argparse.ArgumentParser:
    """An ``ArgumentParser`` with ``--out DIR``, ``--quick``, ``--seed`` and ``--threads``; add study options
    to it, and call ``set_threads(args.threads)`` after parsing."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--out", type=pathlib.Path, default=pathlib.Path(default_out),
                   help=f"output directory (default {default_out})")
    p.add_argument("--quick", action="store_true", help="smoke-test configuration (seconds, for CI)")
    p.add_argument("--seed", type=int, default=0, help="seed of every random draw (default 0)")
    add_threads_argument(p)
    return p


_OPEN_FOLDERS: list = []


def prepare_out(path) -> pathlib.Path:
    """Create the output directory (and parents) with an ``INCOMPLETE`` marker; return it as a Path.

    The folder is an :class:`arrl_torch.sweep.RunFolder`: the marker records the command and what this
    run replaces (one line on stderr says so), and :func:`run` swaps it for ``COMPLETE`` (with provenance,
    the files written and the PASS/FAIL verdict) when the study returns. A study that raises, is
    interrupted or killed leaves ``INCOMPLETE``, so a half-written folder is recognisable
    (``arrl_torch.sweep.folder_status``)."""
    from arrl_torch.sweep import RunFolder
    folder = RunFolder(path, command=["python"] + list(sys.argv))
    folder.__enter__()
    _OPEN_FOLDERS.append(folder)
    return folder.path


def to_jsonable(obj: Any) -> Any:
    """Tensors and arrays to (nested) lists, numpy/torch scalars to Python numbers, NaN/inf to None,
    tuples to lists, Paths to strings; dict keys to strings."""
    if isinstance(obj, torch.Tensor):
        return to_jsonable(obj.detach().cpu().numpy())
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, pathlib.Path):
        return str(obj)
    return obj


@contextlib.contextmanager
def atomic_path(path):
    """Yield a temporary path next to ``path``; on success move it onto ``path`` with ``os.replace`` (a
    reader never sees a half-written file), on error remove it."""
    path = pathlib.Path(path)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_text(path, text: str) -> pathlib.Path:
    """Write ``text`` to ``path`` atomically; return the path."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return pathlib.Path(path)


def write_json(path, obj: Any) -> pathlib.Path:
    """Write ``to_jsonable(obj)`` with indentation, atomically; return the path."""
    return write_text(path, json.dumps(to_jsonable(obj), indent=2, allow_nan=False) + "\n")


class Progress:
    """Timestamped progress lines on stderr: ``Progress()("learning")`` prints ``[  1.2 s] learning``."""

    def __init__(self, stream=None):
        self.t0 = time.perf_counter()
        self.stream = stream or sys.stderr

    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def __call__(self, message: str) -> None:
        print(f"[{self.elapsed():6.1f} s] {message}", file=self.stream, flush=True)


def pyplot():
    """``matplotlib.pyplot`` on the non-interactive Agg backend."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def set_threads(threads: int) -> int:
    """Set torch's intra-op threads of this process, and those of the OpenBLAS libraries NumPy and SciPy have
    loaded (:func:`blas_threads`; the scripts call it; the package never does); return it. The experiments'
    matrices are small: on a loaded 2-core machine torch's default thread pool made learning 256 random 4x2
    systems take 5.8-13.6 s against 0.14 s with one thread (measured); one learn at n = 16 on the single-problem
    path (NumPy and SciPy's BLAS) took 4.8 ms with OpenBLAS's default 2 threads against 4.3 ms with one (2 cores,
    load 1.6)."""
    if int(threads) < 1:
        raise SystemExit(f"--threads: expected a positive integer, found {threads}")
    torch.set_num_threads(int(threads))
    blas_threads(int(threads))
    return int(threads)


# The C entry point openblas_set_num_threads(int) under the names of the OpenBLAS builds NumPy and SciPy ship (the
# symbol prefix and suffix of NumPy's 64-bit-integer build and of SciPy's, a plain OpenBLAS).
_OPENBLAS_SETTERS = ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads", "openblas_set_num_threads64_",
                     "openblas_set_num_threads")


def _openblas_libraries():
    try:
        with open("/proc/self/maps") as fh:
            return sorted({line.split()[-1] for line in fh if "openblas" in line.rsplit("/", 1)[-1].lower()})
    except OSError:
        return []


def _openblas_entries(names) -> list:
    """``(library file name, function)``: the first of the entry points ``names`` that each OpenBLAS library
    mapped into this process has (through ctypes; the argument and result types are the caller's to set)."""
    import ctypes
    out = []
    for path in _openblas_libraries():
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        fns = [getattr(lib, name, None) for name in names]
        fn = next((f for f in fns if f is not None), None)
        if fn is not None:
            out.append((path.rsplit("/", 1)[-1], fn))
    return out


def blas_thread_counts() -> dict:
    """``{library file name: threads}`` of every OpenBLAS library mapped into this process (for provenance)."""
    import ctypes
    out = {}
    for lib, fn in _openblas_entries([name.replace("set_num", "get_num") for name in _OPENBLAS_SETTERS]):
        fn.argtypes, fn.restype = [], ctypes.c_int
        out[lib] = int(fn())
    return out


def blas_threads(threads: int) -> list:
    """Set the threads of every OpenBLAS library mapped into this process (NumPy's and SciPy's: they are loaded by
    the package's import) to ``threads``, through its own set-num-threads entry point; return the libraries set.
    On a system without ``/proc/self/maps`` or without OpenBLAS, nothing is set (the environment variable
    ``OPENBLAS_NUM_THREADS``, read when the library loads, still applies)."""
    import ctypes
    done = []
    for lib, fn in _openblas_entries(_OPENBLAS_SETTERS):
        fn.argtypes, fn.restype = [ctypes.c_int], None
        fn(threads)
        done.append(lib)
    return done


@functools.lru_cache(maxsize=None)
def keep_freed_memory() -> bool:
    """Tell glibc's allocator to keep freed memory for reuse in this process (every study's ``main()`` calls it,
    as it calls :func:`set_threads`, and so do the cells that a sweep may run in Ray workers, whose processes run
    no ``main()``; the package never does: ``mallopt`` is process-wide): every block from the heap, none from fresh
    ``mmap`` pages, and no trimming of the heap top below 1 GiB. Once per process (the result is kept).

    The studies allocate and free trajectories, records and data matrices of tens to hundreds of MB (a Monte
    Carlo batch) again and again. With glibc's defaults each block above the mmap threshold (dynamic, at most
    32 MiB) is a fresh ``mmap`` returned by ``munmap`` on free, so every reallocation faults its pages in anew,
    in kernel time; raising the threshold to its maximum (32 MiB) still leaves the larger blocks to ``mmap``,
    so ``mmap`` is switched off (``M_MMAP_MAX = 0``). Measured with ``/usr/bin/time -v``, one full run each
    (glibc defaults; 32 MiB threshold only; mmap off): ``experiments/defences.py`` 19.1 M / 15.7 M / 3.7 M
    minor faults, 36 / 31 / 7.5 s system CPU, peak RSS 4.32 / 4.32 / 4.42 GB; ``experiments/noise_study.py``
    (measurement a few draws at a time) 5.1 M (32 MiB) / 1.1 M faults, 10.1 / 2.8 s system, 2.65 / 3.03 GB.
    The results are the same bit for bit (allocation does not change what is computed). Returns whether the
    settings took (False off glibc: nothing is changed)."""
    import ctypes
    import ctypes.util
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD, M_MMAP_MAX = -1, -2, -3, -4
    ok = [mallopt(M_MMAP_THRESHOLD, 32 * 1024 * 1024), mallopt(M_MMAP_MAX, 0),
          mallopt(M_TRIM_THRESHOLD, 1024 * 1024 * 1024), mallopt(M_TOP_PAD, 64 * 1024 * 1024)]
    return all(ok)


def single_thread() -> None:
    """``set_threads(1)``."""
    set_threads(1)


def _cpu_model() -> str:
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith(("model name", "hardware", "cpu model")):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _git_commit() -> str | None:
    root = pathlib.Path(__file__).resolve().parents[1]
    try:
        proc = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    if proc.returncode != 0:
        return None
    commit = proc.stdout.strip()
    dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True, timeout=10)
    return commit + ("-dirty" if dirty.returncode == 0 and dirty.stdout.strip() else "")


def machine_load_warning() -> str | None:
    """A warning when the 1-minute load average exceeds the number of CPUs (timings are then unreliable),
    else None."""
    try:
        load = os.getloadavg()[0]
    except (OSError, AttributeError):
        return None
    cpus = os.cpu_count() or 1
    if load > cpus:
        return (f"machine loaded: 1-minute load average {load:.2f} above {cpus} CPUs; timings and their ratios "
                "are unreliable")
    return None


def provenance() -> dict:
    """Where a result came from, for results.json: torch threads (and NumPy's and SciPy's OpenBLAS threads), torch /
    Python / package versions, git
    commit of the checkout (``-dirty`` when it has uncommitted changes), CPU model and count, load average."""
    import arrl_torch
    try:
        load = [round(v, 2) for v in os.getloadavg()]
    except (OSError, AttributeError):
        load = None
    return {"threads": torch.get_num_threads(), "interop_threads": torch.get_num_interop_threads(),
            "blas_threads": blas_thread_counts(),
            "torch": torch.__version__, "python": platform.python_version(),
            "arrl_torch": getattr(arrl_torch, "__version__", None), "git_commit": _git_commit(),
            "cpu_model": _cpu_model(), "cpu_count": os.cpu_count(), "platform": platform.platform(),
            "load_average": load}


def rel_fro(K, K_ref) -> float:
    """``||K - K_ref||_F / ||K_ref||_F``."""
    K_ref = torch.as_tensor(K_ref)
    return float(torch.linalg.matrix_norm(torch.as_tensor(K) - K_ref) / torch.linalg.matrix_norm(K_ref))


# ----------------------------------------------------------------------------------------------- checks
def check(passed, detail: str) -> dict:
    """One acceptance check: ``{"passed": bool, "detail": what was measured against what was required}``."""
    return {"passed": bool(passed), "detail": detail}


def finish(study: str, checks: dict, stream=None) -> int:
    """Print one ``PASS <study>`` line, or one ``FAIL <study>`` line naming every failed check; return the
    exit status (0 or 1)."""
    stream = stream or sys.stdout
    failed = {k: c for k, c in checks.items() if not c["passed"]}
    n = len(checks)
    if not failed:
        what = "the acceptance check holds" if n == 1 else f"all {n} acceptance checks hold"
        print(f"PASS {study}: {what} ({', '.join(checks)})", file=stream, flush=True)
        return 0
    text = "; ".join(f"{k} ({c['detail']})" for k, c in failed.items())
    print(f"FAIL {study}: {len(failed)} of {n} acceptance check{'s' if n > 1 else ''} failed: {text}", file=stream,
          flush=True)
    return 1


def run(main, study) -> None:
    """``python experiments/<study>.py``: run ``main()``, print PASS or FAIL from its
    ``results["acceptance_checks"]`` and exit with the status. ``study``: the name, or a function of the
    results that returns it."""
    try:
        results = main()
    except BaseException as exc:                    # leave INCOMPLETE, saying why the run stopped
        for folder in _OPEN_FOLDERS:
            folder.__exit__(type(exc), exc, exc.__traceback__)
        raise
    status = finish(study(results) if callable(study) else study, results["acceptance_checks"])
    complete_folders(verdict="PASS" if status == 0 else "FAIL")
    sys.exit(status)


def complete_folders(verdict: str | None = None) -> None:
    """Mark every folder opened by :func:`prepare_out` ``COMPLETE`` (files listed, ``verdict`` recorded)."""
    from arrl_torch.sweep.folder import _listing
    while _OPEN_FOLDERS:
        folder = _OPEN_FOLDERS.pop()
        folder.written = _listing(folder.path)
        if verdict is not None:
            folder.extra["acceptance"] = verdict
        folder.__exit__(None, None, None)


# ----------------------------------------------------------------------------------------------- detectors
DETECTORS = (("chi2", ""), ("cusum", "cusum_"), ("setpoint", "setpoint_"))


def design_detectors(cl, designer, K, x_expl, cfg: dict, *, window):
    """The detector Monte Carlo of one design of a grid study (docs/theory.md, section 8): measurement noise
    ``cfg["noise_level"]`` times each state's RMS over its exploration ``x_expl : (S, n)``, the set-point band
    from one second before the attack; ``cl`` is the closed-loop record of the attack."""
    sigma = cfg["noise_level"] * torch.sqrt((x_expl.detach() ** 2).mean(0)).clamp_min(1e-300)
    return detector_monte_carlo(cl.t, cl.x_attack_free, cl.xbar, designer.A, designer.B, K, dt=cfg["dt"], sigma=sigma,
                                window=window, setpoint_window=(cfg["T_attack"] - 1.0, window[1]),
                                T_attack=cfg["T_attack"], false_alarm=cfg["false_alarm"],
                                n_calibration_runs=cfg["n_calibration_runs"], n_test_runs=cfg["n_test_runs"],
                                seed=cfg["seed"])


def detector_monte_carlo(t, x_attack_free, xbar, A_model, B_model, K, *, dt: float, sigma, window, setpoint_window,
                         T_attack: float, false_alarm: float, n_calibration_runs: int, n_test_runs: int, seed: int):
    """Residual (chi-square, CUSUM) and set-point detectors of one design over noisy Monte Carlo runs
    (docs/theory.md, section 8).

    The residual detector is the one-step predictor of the measured closed loop under the designer's
    model ``(A_model, B_model)`` and gain ``K``, monitoring ``window``; its chi-square threshold gives the
    false-alarm probability ``false_alarm`` per run, its CUSUM threshold comes from ``n_calibration_runs``
    attack-free noisy runs (seed ``seed + 100``), as does the set-point band over ``setpoint_window``.
    The ``n_test_runs`` attack-free test runs (seed ``seed + 200``) and the attacked runs share their noise
    draws; draw 0 is the reported run. A detection counts from ``T_attack``.

    Parameters
    ----------
    t : (T,) tensor; x_attack_free, xbar : (T, n) tensors (noise-free attack-free and attacked measurements)
    sigma : float or (n,) tensor, measurement noise standard deviation per state

    Returns
    -------
    summary : dict of numbers (thresholds; per detector ``detected``, ``detection_time``, ``detection_rate``,
        ``median_detection_time``, ``false_alarm_rate``; ``attack_free`` flags of draw 0), for results.json
    traces : dict of tensors for the figures (draw 0: statistics attacked / attack-free, noise, thresholds)
    """
    det = ResidualDetector.design(A_model, B_model, K, dt, sigma, window, false_alarm=false_alarm)
    cal = add_measurement_noise(x_attack_free, sigma, n_runs=n_calibration_runs, seed=seed + 100)
    det = det.calibrate_cusum(t, cal)
    sp = SetPointDetector.calibrate(t, cal, setpoint_window)
    test_free = add_measurement_noise(x_attack_free, sigma, n_runs=n_test_runs, seed=seed + 200)
    test_att = xbar + (test_free - x_attack_free)
    a_free, a_att = det.alarms(t, test_free), det.alarms(t, test_att)
    a_free["setpoint"], a_att["setpoint"] = sp.alarm(t, test_free), sp.alarm(t, test_att)
    out = {"sigma": sigma, "chi2_threshold": det.chi2_threshold, "cusum_drift": det.cusum_drift,
           "cusum_threshold": det.cusum_threshold, "setpoint_threshold": sp.threshold,
           "monitor_window_s": list(window), "setpoint_window_s": list(setpoint_window)}
    for key, prefix in DETECTORS:
        d_time = detection_time(t, a_att[key], T_attack)
        # An alarm in the attacked run before T_attack is a false alarm; detection counts from T_attack.
        out[f"{prefix}detected"] = bool(not math.isnan(float(d_time[0])))
        out[f"{prefix}detection_time"] = float(d_time[0])
        out[f"{prefix}detection_rate"] = float((~torch.isnan(d_time)).double().mean())
        finite = d_time[~torch.isnan(d_time)]
        out[f"{prefix}median_detection_time"] = float(finite.median()) if finite.numel() else math.nan
        fa = a_free[key].any(-1)
        out[f"{prefix}false_alarm_rate"] = float(fa.double().mean())
        out.setdefault("attack_free", {})[f"{prefix}detected"] = bool(fa[0])
    traces = {"t": t, "chi2_attacked": det.chi2_statistic(t, test_att[0]),
              "chi2_attack_free": det.chi2_statistic(t, test_free[0]),
              "cusum_attacked": det.cusum_statistic(t, test_att[0]),
              "cusum_attack_free": det.cusum_statistic(t, test_free[0]),
              "noise_norm": torch.linalg.vector_norm(test_free[0] - x_attack_free, dim=-1),
              "chi2_threshold": det.chi2_threshold, "cusum_threshold": det.cusum_threshold,
              "window": tuple(window)}
    return out, traces
