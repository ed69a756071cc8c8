"""Where tasks run: in this process (:class:`SerialBackend`) or on Ray workers (:class:`RayBackend`).

Both run the same task function (:func:`run_task`) on the same task partition, so with the same
thread count they give bit-identical results. Both retry a failed task ``retries`` times (Ray:
``max_retries`` and ``retry_exceptions=True``) before reporting it.

A backend is a small pool: :meth:`start`, :meth:`submit` tasks, :meth:`next_done` returns the next
finished ``(task, Outcome)`` (blocking), :meth:`stop`. Ray is imported only by :class:`RayBackend`.
"""
from __future__ import annotations

import collections
import hashlib
import os
import socket
import sys
import time
import traceback
from dataclasses import dataclass, field
from typing import Any, Callable, Optional

from ..errors import ParameterError, ShapeError
from .spec import Task, normalize_result

__all__ = ["Outcome", "run_task", "SerialBackend", "RayBackend", "make_backend"]


@dataclass
class Outcome:
    """What a task gave: ``results`` (one dict per cell) or ``error`` (``type``, ``message``, ``traceback``)."""

    results: Optional[list] = None
    error: Optional[dict] = None
    elapsed_s: Optional[float] = None
    worker: Optional[str] = None
    attempts: Optional[int] = None
    extra: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.error is None


def run_task(cell: Optional[Callable], cell_batch: Optional[Callable], params, seeds,
             threads: Optional[int] = None) -> dict:
    """Compute one task's cells; returns ``{"results": [...], "elapsed_s", "worker"}``.

    Uses ``cell_batch(params, seeds)`` when given, else ``cell`` per cell. ``threads`` sets torch's
    intra-op threads of *this* process (used in worker processes; the serial backend passes None).
    """
    if threads is not None:
        import torch
        if torch.get_num_threads() != threads:
            torch.set_num_threads(threads)
    params, seeds = [dict(p) for p in params], [int(s) for s in seeds]
    t0 = time.perf_counter()
    if cell_batch is not None:
        results = cell_batch(params, seeds)
        if not isinstance(results, (list, tuple)) or len(results) != len(params):
            n = len(results) if isinstance(results, (list, tuple)) else type(results).__name__
            raise ShapeError(f"cell_batch: expected a list of {len(params)} result dicts (one per cell), got {n}")
    else:
        results = [cell(p, s) for p, s in zip(params, seeds)]
    results = [normalize_result(r, f"result of cell {p}") for r, p in zip(results, params)]
    for r, p in zip(results, params):
        clash = sorted(set(r) & (set(p) | {"seed"}))
        if clash:
            raise ParameterError(f"result of cell {p}: columns {clash} clash with the cell's parameters or 'seed'; "
                                 f"rename them")
    return {"results": results, "elapsed_s": time.perf_counter() - t0,
            "worker": f"{socket.gethostname()}:{os.getpid()}"}


def _run_here(payload, task: Task, retries: int, driver: bool = False) -> Outcome:
    """Run ``task`` in this process with ``retries`` re-runs: its Outcome (results, or the last error)."""
    cell, cell_batch = payload
    last = None
    for attempt in range(1, retries + 2):
        try:
            out = run_task(cell, cell_batch, task.params, task.seeds)
        # The sweep's supervisor boundary: any exception of a user's cell is recorded (and retried),
        # never allowed to stop the other cells. KeyboardInterrupt and SystemExit still propagate.
        except Exception as exc:  # noqa: BLE001
            last = _error_record(exc)
            continue
        return Outcome(results=out["results"], elapsed_s=out["elapsed_s"], worker=out["worker"], attempts=attempt,
                       extra={"driver": True} if driver else {})
    return Outcome(error=last, attempts=retries + 1)


def _error_record(exc: BaseException, tb: Optional[str] = None) -> dict:
    t = type(exc)
    return {"type": f"{t.__module__}.{t.__qualname__}" if t.__module__ != "builtins" else t.__qualname__,
            "message": str(exc)[:2000], "traceback": (tb or "".join(traceback.format_exception(t, exc, exc.__traceback__)))[-8000:]}


class SerialBackend:
    """Run tasks one after the other in this process (no Ray): for tests, debugging and small sweeps.

    Parameters
    ----------
    retries : int, re-runs of a failing task before it is reported
    threads : int, optional; torch intra-op threads while the sweep runs (restored afterwards).
        Default: leave the process's setting alone. Ray workers use one thread each, so pass
        ``threads=1`` to get the same numbers as :class:`RayBackend`.
    """

    name = "serial"

    def __init__(self, *, retries: int = 2, threads: Optional[int] = None):
        if not isinstance(retries, int) or retries < 0:
            raise ParameterError(f"retries: expected an integer >= 0, got {retries!r}")
        if threads is not None and (not isinstance(threads, int) or threads < 1):
            raise ParameterError(f"threads: expected an integer >= 1 or None, got {threads!r}")
        self.retries, self.threads = retries, threads
        self.workers = 1
        self._queue: collections.deque = collections.deque()
        self._old_threads: Optional[int] = None
        self._payload = None

    def start(self, cell, cell_batch) -> None:
        self._payload = (cell, cell_batch)
        if self.threads is not None:
            import torch
            self._old_threads = torch.get_num_threads()
            torch.set_num_threads(self.threads)

    def submit(self, task: Task) -> None:
        self._queue.append(task)

    def pending(self) -> int:
        return len(self._queue)

    def next_done(self) -> tuple:
        task = self._queue.popleft()
        return task, _run_here(self._payload, task, self.retries)

    def stop(self) -> None:
        self._queue.clear()
        if self._old_threads is not None:
            import torch
            torch.set_num_threads(self._old_threads)
            self._old_threads = None

    def describe(self) -> dict:
        return {"backend": self.name, "workers": 1, "retries": self.retries, "threads": self.threads}


# Worker side of the Ray backend: the payload (the study's cell functions) arrives as cloudpickle bytes and
# is unpickled once per worker process, after the driver's extra import paths are added.
_PAYLOADS: dict = {}


def _ray_entry(blob: bytes, digest: str, sys_path: list, params, seeds, threads: int) -> dict:
    payload = _PAYLOADS.get(digest)
    if payload is None:
        for p in sys_path:
            if p not in sys.path:
                sys.path.append(p)
        from ray import cloudpickle
        payload = _PAYLOADS[digest] = cloudpickle.loads(blob)
    return run_task(payload[0], payload[1], params, seeds, threads)


def _driver_paths() -> list:
    """The driver's import paths outside the Python installation (script folders, PYTHONPATH)."""
    roots = {os.path.realpath(p) for p in (sys.prefix, sys.base_prefix, sys.exec_prefix)}
    out = []
    for p in sys.path:
        q = os.path.realpath(p or os.getcwd())
        if os.path.isdir(q) and not any(q == r or q.startswith(r + os.sep) for r in roots) and q not in out:
            out.append(q)
    return out


_SHUTDOWN: list = []     # the background thread of the last ray.shutdown, if any


def _shutdown_in_background() -> None:
    """``ray.shutdown()`` in a thread (it takes a second or more); :func:`_join_shutdown` waits for it, and
    so does the interpreter's exit (the thread is not a daemon)."""
    import threading
    import ray
    _join_shutdown()
    thread = threading.Thread(target=ray.shutdown, name="arrl-sweep-ray-shutdown", daemon=False)
    thread.start()
    _SHUTDOWN.append(thread)


def _join_shutdown() -> None:
    """Wait for a background ``ray.shutdown`` started by :meth:`RayBackend.stop`."""
    while _SHUTDOWN:
        _SHUTDOWN.pop().join()


class RayBackend:
    """Run tasks on Ray: a local instance by default (``ray.init`` with the machine's cores), or a
    cluster with ``address`` (or the ``RAY_ADDRESS`` environment variable).

    Parameters
    ----------
    address : str, optional, Ray cluster address (``"auto"``, ``"ray://host:10001"``, ``"host:6379"``)
    workers : int, optional, local mode: CPUs given to the local Ray instance (default ``os.cpu_count()``);
        a task takes ``threads`` CPUs, so ``workers // threads`` tasks run at once
    threads : int, torch intra-op threads (and ``OMP_NUM_THREADS``) inside each worker (default 1)
    retries : int, Ray ``max_retries`` (with ``retry_exceptions=True``) of each task
    init_kwargs : dict, optional, more arguments for ``ray.init`` (``runtime_env`` for a cluster whose
        nodes must first receive the code, ...)
    log_to_driver : bool, forward worker output to this terminal (off: it would garble the progress bar)
    driver_tasks : bool, when this backend starts Ray itself, let the driver run the smallest queued tasks
        in a thread while ``ray.init`` runs (default True). They are the same task function with the same
        threads (the driver's torch threads are set to ``threads`` while Ray starts and restored after, as
        :class:`SerialBackend` does for its sweep), so the results do not change; only the seconds of
        start-up are used.

    shutdown : bool, optional, whether :meth:`stop` shuts Ray down (in a background thread). Default: only a
        Ray that this backend started. True also stops a local instance the caller started before (a script
        that starts Ray first and imports torch meanwhile, see ``experiments/_ray_early.py``).

    If Ray is already initialised in this process it is used as is, and left running by :meth:`stop` (unless
    ``shutdown=True``); otherwise the first :meth:`next_done` starts it (so that the driver can work meanwhile)
    and :meth:`stop` shuts it down in a background thread: the caller goes on (writing figures, say) while Ray
    stops, and the next start, or the interpreter's exit, waits for it.
    """

    name = "ray"

    def __init__(self, *, address: Optional[str] = None, workers: Optional[int] = None, threads: int = 1,
                 retries: int = 2, init_kwargs: Optional[dict] = None, log_to_driver: bool = False,
                 driver_tasks: bool = True, shutdown: Optional[bool] = None):
        if workers is not None and (not isinstance(workers, int) or workers < 1):
            raise ParameterError(f"workers: expected an integer >= 1 or None, got {workers!r}")
        if not isinstance(threads, int) or threads < 1:
            raise ParameterError(f"threads: expected an integer >= 1, got {threads!r}")
        if not isinstance(retries, int) or retries < 0:
            raise ParameterError(f"retries: expected an integer >= 0, got {retries!r}")
        self.address = address
        self.requested_workers, self.threads, self.retries = workers, threads, retries
        self.init_kwargs = dict(init_kwargs or {})
        self.log_to_driver = log_to_driver
        self.driver_tasks = bool(driver_tasks)
        if shutdown not in (None, True, False):
            raise ParameterError(f"shutdown: expected None, True or False, got {shutdown!r}")
        self.shutdown = shutdown
        self.workers: Optional[int] = workers
        self._owns = False
        self._refs: dict = {}
        self.startup_s: Optional[float] = None
        self._payload = None
        self._booted = False
        self._buffer: collections.deque = collections.deque()     # tasks submitted before Ray is up
        self._local_done: collections.deque = collections.deque()  # (task, Outcome) run by the driver
        self.driver_tasks_run = 0

    @staticmethod
    def available() -> bool:
        """Whether Ray can be imported."""
        try:
            import ray  # noqa: F401
        except ImportError:
            return False
        return True

    def start(self, cell, cell_batch) -> None:
        try:
            import ray  # noqa: F401
            from ray import cloudpickle  # noqa: F401
        except ImportError as exc:
            raise ImportError("RayBackend needs Ray: pip install 'ray[default]>=2.9' (or use SerialBackend)") from exc
        _join_shutdown()
        self._payload = (cell, cell_batch)
        self._booted = False
        self._buffer.clear()
        self._local_done.clear()
        self.driver_tasks_run = 0
        if ray.is_initialized():
            self._boot()

    def _boot(self) -> None:
        """Start (or attach to) Ray, then submit the buffered tasks. With ``driver_tasks`` and a Ray that
        this backend starts, a thread of the driver runs the smallest buffered tasks meanwhile."""
        import ray
        from ray import cloudpickle
        t0 = time.perf_counter()
        helper = None
        if not ray.is_initialized():
            address = self.address or os.environ.get("RAY_ADDRESS")
            kw = dict(include_dashboard=False, log_to_driver=self.log_to_driver, configure_logging=False)
            kw.update(self.init_kwargs)
            helper = self._driver_helper() if self.driver_tasks and self._buffer else None
            try:
                if address:
                    ray.init(address=address, **kw)
                else:
                    ray.init(num_cpus=self.requested_workers or os.cpu_count() or 1, **kw)
            except BaseException:
                if helper is not None:
                    helper[1].set()
                    helper[0].join()
                    self._restore_driver_threads()
                raise
            if helper is not None:
                helper[1].set()                      # take no new task; the one in hand is finished
            self._owns = True
        cpus = int(ray.cluster_resources().get("CPU", 1))
        self.workers = max(1, cpus // self.threads)
        self.startup_s = time.perf_counter() - t0
        blob = cloudpickle.dumps(self._payload)
        self._digest = hashlib.sha256(blob).hexdigest()
        self._blob = ray.put(blob)
        self._paths = _driver_paths()
        self._remote = ray.remote(_ray_entry).options(num_cpus=self.threads, max_retries=self.retries,
                                                     retry_exceptions=True)
        self._booted = True
        while True:
            try:
                task = self._buffer.popleft()
            except IndexError:
                break
            self._submit_remote(task)
        if helper is not None:
            helper[0].join()
            self._restore_driver_threads()

    def _restore_driver_threads(self) -> None:
        import torch
        if torch.get_num_threads() != self._driver_threads:
            torch.set_num_threads(self._driver_threads)

    def _driver_helper(self):
        """A thread that runs buffered tasks, smallest first (the sweep submits them largest first), until
        its event is set, with the workers' torch threads (so results are equal)."""
        import threading
        import torch
        self._driver_threads = torch.get_num_threads()
        if self._driver_threads != self.threads:       # as SerialBackend(threads=...): set for the boot only
            torch.set_num_threads(self.threads)
        stop = threading.Event()

        def work():
            while not stop.is_set():
                try:
                    task = self._buffer.pop()
                except IndexError:
                    return
                self._local_done.append((task, _run_here(self._payload, task, self.retries, driver=True)))
                self.driver_tasks_run += 1

        thread = threading.Thread(target=work, name="arrl-sweep-driver-tasks", daemon=True)
        thread.start()
        return thread, stop

    def _submit_remote(self, task: Task) -> None:
        ref = self._remote.remote(self._blob, self._digest, self._paths, list(task.params), list(task.seeds),
                                  self.threads)
        self._refs[ref] = task

    def submit(self, task: Task) -> None:
        if self._booted:
            self._submit_remote(task)
        else:
            self._buffer.append(task)

    def pending(self) -> int:
        return len(self._refs) + len(self._buffer) + len(self._local_done)

    def next_done(self) -> tuple:
        import ray
        if not self._booted:
            self._boot()
        if self._local_done:
            return self._local_done.popleft()
        done, _ = ray.wait(list(self._refs), num_returns=1)
        ref = done[0]
        task = self._refs.pop(ref)
        try:
            out = ray.get(ref)
        except ray.exceptions.RayTaskError as exc:             # the task raised, on every attempt
            cause = exc.cause if isinstance(getattr(exc, "cause", None), BaseException) else exc
            return task, Outcome(error=_error_record(cause, str(exc)), attempts=self.retries + 1)
        except ray.exceptions.RayError as exc:                 # worker died, object lost, ...
            return task, Outcome(error=_error_record(exc, str(exc)), attempts=self.retries + 1)
        return task, Outcome(results=out["results"], elapsed_s=out["elapsed_s"], worker=out["worker"])

    def stop(self) -> None:
        import ray
        for ref in list(self._refs):
            ray.cancel(ref, force=True)
        self._refs.clear()
        self._buffer.clear()
        self._local_done.clear()
        stop_ray = self._owns if self.shutdown is None else self.shutdown
        if stop_ray and ray.is_initialized():
            _shutdown_in_background()
        self._owns = False
        self._booted = False

    def describe(self) -> dict:
        return {"backend": self.name, "workers": self.workers, "retries": self.retries, "threads": self.threads,
                "address": self.address or os.environ.get("RAY_ADDRESS"), "startup_s": self.startup_s,
                "driver_tasks": self.driver_tasks_run}


def make_backend(name: str = "serial", *, workers: Optional[int] = None, address: Optional[str] = None,
                 threads: int = 1, retries: int = 2):
    """Backend from CLI-style options: ``"serial"`` (``threads`` for the run) or ``"ray"``."""
    if name == "serial":
        return SerialBackend(retries=retries, threads=threads)
    if name == "ray":
        return RayBackend(address=address, workers=workers, threads=threads, retries=retries)
    raise ParameterError(f"backend: expected 'serial' or 'ray', got {name!r}")
