"""Start a script's local Ray instance first and do the script's heavy imports meanwhile.

A script run with ``--backend ray`` on a local instance otherwise spends its first seconds importing torch,
the package and matplotlib on one core, and then waits in ``ray.init`` while Ray starts its own processes
(GCS, raylet, agents, workers). Started first, the two overlap: ``ray.init`` must run in the main thread,
so the imports go to a thread. This module imports nothing heavy itself, so a script can call
:func:`boot_local_ray` before its own imports; the script's ``import`` statements then find the modules
loaded. Pass ``shutdown=True`` to :class:`arrl_torch.sweep.RayBackend` so that it stops this instance
when the sweep ends, as it stops an instance it started itself.

The ``ray.init`` arguments are those :class:`arrl_torch.sweep.RayBackend` uses for a local instance
(``--workers`` CPUs, default all cores; no dashboard; worker output not forwarded). As soon as Ray is up,
one warm-up task per CPU imports ``worker_modules`` in the workers, which otherwise import them at their
first task: the workers' imports then overlap with the rest of the driver's. ``--no-early-ray`` turns all
of this off (the backend then starts Ray itself, as with any other script).
"""
from __future__ import annotations

import argparse
import importlib
import os
import threading
import time
from typing import Optional, Sequence


def wants_local_ray(argv: Sequence[str]) -> bool:
    """Whether ``argv`` asks for a sweep on a local Ray instance: ``--backend ray`` and no cluster address
    (``--address`` or ``RAY_ADDRESS``); False for ``--help``."""
    argv = list(argv)
    if "-h" in argv or "--help" in argv or "--no-early-ray" in argv:
        return False
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--backend")
    p.add_argument("--address")
    args, _ = p.parse_known_args(argv)
    return args.backend == "ray" and not args.address and not os.environ.get("RAY_ADDRESS")


def _workers(argv: Sequence[str]) -> Optional[int]:
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--workers", type=int)
    args, _ = p.parse_known_args(list(argv))
    return args.workers


_WARM_UP: list = []        # the warm-up tasks' references (kept so that nothing is collected early)


def boot_local_ray(argv: Sequence[str], modules: Sequence[str],
                   worker_modules: Sequence[str] = ()) -> Optional[dict]:
    """With ``argv`` asking for a local Ray instance (:func:`wants_local_ray`): import ``modules`` in a thread
    while this thread runs ``ray.init``, then start one task per CPU importing ``worker_modules`` in the
    workers; return ``{"ray_init_s", "imports_s", "total_s"}`` (wall seconds of ``ray.init``, of the imports
    in their thread, and until both are done). Otherwise, or without Ray installed, do nothing and return
    None (the script then goes its usual way, and reports a missing Ray through the backend).

    An import that fails in the thread is left to fail again, with its usual traceback, at the script's own
    ``import`` statement.
    """
    if not wants_local_ray(argv):
        return None
    workers = _workers(argv)
    if workers is not None and workers < 1:
        return None                                 # the backend reports the invalid count
    try:
        import ray
    except ImportError:
        return None
    done: dict = {}

    def work():
        t = time.perf_counter()
        for name in modules:
            try:
                importlib.import_module(name)
            except ImportError:
                break                               # raised again by the script's own import statement
        done["imports_s"] = time.perf_counter() - t

    t0 = time.perf_counter()
    thread = threading.Thread(target=work, name="early-imports", daemon=True)
    thread.start()
    ray.init(num_cpus=workers or os.cpu_count() or 1, include_dashboard=False, log_to_driver=False,
             configure_logging=False)
    t1 = time.perf_counter()
    if worker_modules:
        names = list(worker_modules)

        def warm_up():                              # defined here: pickled by value, needs no import path
            import importlib as lib
            for name in names:
                try:
                    lib.import_module(name)
                except ImportError:
                    return False                    # the real task reports it
            return True

        remote = ray.remote(warm_up).options(num_cpus=1, max_retries=0)
        _WARM_UP.extend(remote.remote() for _ in range(workers or os.cpu_count() or 1))
    thread.join()
    return {"ray_init_s": t1 - t0, "imports_s": done.get("imports_s"), "total_s": time.perf_counter() - t0}
