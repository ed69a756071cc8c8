#!/usr/bin/env python3
"""Run the studies of ``tools/reproduce.sh``: every study, one PASS/FAIL line each, non-zero exit on a failure.

    python tools/reproduce.py --out DIR [--quick] [--threads N] [--processes] [--only NAME ...]

By default every study runs in this one Python process, one after the other (torch, matplotlib and the
package are imported once: about 2 s of CPU per study saved, the bulk of a ``--quick`` run's overhead).
Each study is executed exactly as ``python experiments/<script>.py ARGS`` would execute it (the script
run as ``__main__`` with its own ``sys.argv``); what one study could leave behind for the next is reset
before each: torch's default dtype, its global random state, NumPy's and Python's global random state,
matplotlib's rc settings, the warning filters (so each study shows its own warnings) and the open
output-folder list of ``experiments/_common.py``. ``--processes`` runs each study in its own process instead
(the full run's default in ``tools/reproduce.sh``). A study that exits non-zero or raises is reported as
failed (its traceback printed) and the next study runs. Each study sets glibc's allocator to keep freed
memory itself (``keep_freed_memory`` of ``experiments/_common.py``, called by every study's ``main()``): the
same allocator settings whether a study runs here, in its own process or on its own.
"""
from __future__ import annotations

import argparse
import os
import pathlib
import random
import runpy
import subprocess
import sys
import time
import traceback
import warnings

ROOT = pathlib.Path(__file__).resolve().parents[1]
EXPERIMENTS = ROOT / "experiments"

# (name, script, extra arguments): the studies of the reproduction, in order.
STUDIES = (
    ("k_table_investigation", "k_table_investigation.py", ()),
    ("consensus", "consensus.py", ()),
    ("kundur", "kundur.py", ()),
    ("camouflage_design", "camouflage_design.py", ("--system", "consensus")),
    ("camouflage_design_kundur", "camouflage_design.py", ("--system", "kundur")),
    ("noise_study", "noise_study.py", ()),
    ("defences", "defences.py", ()),
    ("random_plants", "random_plants.py", ()),
    ("ne39", "ne39.py", ()),
)


def study_argv(name: str, script: str, extra, out: pathlib.Path, threads: int, quick: bool) -> list:
    """The command-line arguments of one study (after the script)."""
    return [*extra, "--out", str(out / name), "--threads", str(threads), *(["--quick"] if quick else [])]


def _cpu_seconds() -> float:
    """User + system CPU seconds of this process and of its finished children."""
    import resource
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _exit_status(code) -> int:
    """``SystemExit.code`` as an exit status (``None`` is 0, a message is 1, as the interpreter does)."""
    if code is None:
        return 0
    if isinstance(code, int):
        return code
    print(code, file=sys.stderr)
    return 1


class _Baseline:
    """The process-wide state a study may change, captured once before the first study and restored
    before every study."""

    def __init__(self):
        import numpy as np
        import torch
        import matplotlib
        matplotlib.use("Agg")
        self.np, self.torch, self.mpl = np, torch, matplotlib
        self.dtype = torch.get_default_dtype()
        self.torch_rng = torch.get_rng_state()
        self.np_rng = np.random.get_state()
        self.py_rng = random.getstate()
        self.rc = dict(matplotlib.rcParams)
        self.path = list(sys.path)
        self.threads = torch.get_num_threads()

    def restore(self) -> None:
        torch, mpl = self.torch, self.mpl
        torch.set_default_dtype(self.dtype)
        torch.set_rng_state(self.torch_rng)
        self.np.random.set_state(self.np_rng)
        random.setstate(self.py_rng)
        import matplotlib.pyplot as plt
        plt.close("all")
        dict.update(mpl.rcParams, self.rc)    # the validated values back, as matplotlib.rc_context does
        sys.path[:] = self.path
        torch.set_num_threads(self.threads)
        common = sys.modules.get("_common")
        if common is not None and getattr(common, "_OPEN_FOLDERS", None):
            common._OPEN_FOLDERS.clear()      # a study that raised leaves its folders INCOMPLETE, not the next's


def run_in_process(script: pathlib.Path, argv: list, baseline: _Baseline) -> int:
    """Execute ``script`` as ``__main__`` with ``sys.argv = [script, *argv]``; return its exit status."""
    baseline.restore()
    saved_argv = sys.argv
    sys.argv = [str(script), *argv]
    try:
        with warnings.catch_warnings():       # the study's own filters; warnings already shown are shown again
            runpy.run_path(str(script), run_name="__main__")
        return 0
    except SystemExit as exc:
        return _exit_status(exc.code)
    except KeyboardInterrupt:
        raise
    except BaseException:                     # the study failed: report it and go on with the next
        traceback.print_exc()
        return 1
    finally:
        sys.argv = saved_argv
        sys.stdout.flush()
        sys.stderr.flush()


def run_in_subprocess(script: pathlib.Path, argv: list) -> int:
    """``python script ARGS`` in a child process; return its exit status."""
    sys.stdout.flush()
    sys.stderr.flush()
    return subprocess.run([sys.executable, str(script), *argv], cwd=ROOT).returncode


def summary(names: list, status: list, stream=None) -> int:
    """Print one PASS/FAIL line per study and the count; return the exit status (1 if any failed)."""
    stream = stream or sys.stdout
    print("== summary", file=stream)
    failed = 0
    for name, rc in zip(names, status):
        if rc == 0:
            print(f"PASS  {name}", file=stream)
        else:
            print(f"FAIL  {name} (exit status {rc}; its output above says why)", file=stream)
            failed += 1
    if failed:
        print(f"{failed} of {len(names)} studies failed", file=stream)
        return 1
    print(f"all {len(names)} studies passed", file=stream)
    return 0


def main(argv=None, studies=STUDIES, experiments: pathlib.Path = EXPERIMENTS) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=pathlib.Path, default=ROOT / "results", help="results folder (default results/)")
    p.add_argument("--quick", action="store_true", help="every study's smoke-test configuration")
    p.add_argument("--threads", type=int, default=1, help="every study's --threads (default 1)")
    p.add_argument("--processes", action="store_true", help="each study in its own Python process")
    p.add_argument("--only", nargs="+", metavar="NAME", help="run only these studies (names as in the summary)")
    args = p.parse_args(argv)
    known = [s[0] for s in studies]
    if args.only:
        unknown = sorted(set(args.only) - set(known))
        if unknown:
            p.error(f"--only: unknown studies {unknown}; expected some of {known}")
    args.out = args.out.resolve()
    args.out.mkdir(parents=True, exist_ok=True)
    cwd = os.getcwd()
    os.chdir(ROOT)                            # the scripts run from the checkout, as tools/reproduce.sh runs them
    baseline = None if args.processes else _Baseline()
    names, status = [], []
    try:
        for name, script, extra in studies:
            if args.only and name not in args.only:
                continue
            print(f"== {name}", flush=True)
            path = experiments / script
            sargv = study_argv(name, script, extra, args.out, args.threads, args.quick)
            t0, c0 = time.perf_counter(), _cpu_seconds()
            rc = run_in_subprocess(path, sargv) if args.processes else run_in_process(path, sargv, baseline)
            print(f"[{name}: {time.perf_counter() - t0:.1f} s wall, {_cpu_seconds() - c0:.1f} s CPU (user + sys)]",
                  file=sys.stderr, flush=True)
            names.append(name)
            status.append(rc)
    finally:                                  # the caller gets back the state it had (a test session, say)
        if baseline is not None:
            baseline.restore()
        os.chdir(cwd)
    print(f"results written to {args.out} (each folder: results.json, report.md, figures)")
    return summary(names, status)


if __name__ == "__main__":
    sys.exit(main())
