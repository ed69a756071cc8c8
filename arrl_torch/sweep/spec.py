"""What a sweep is: a grid of cells, their keys and seeds, and how cells are packed into tasks.

A *cell* is one point of the grid: a dict of parameters with JSON-scalar values (int, float, str, bool,
None, or tuples/lists of those). Its *key* is the SHA-256 of its canonical JSON (sorted keys, no
whitespace, floats in Python's shortest round-trip form), so it does not depend on the process, the
machine or the order of the grid (Python's ``hash()`` is salted per process and is never used). Its
*seed* comes from numpy's ``SeedSequence`` over the sweep's root seed and the key's digest.

A *task* is a list of cells that run together in one call: cells with the same ``shape`` (the values
of the parameters named in ``Sweep.shape``, or the result of a callable) are stacked, in grid order, into
tasks of at most ``task_size`` cells. The partition is a pure function of the grid and the spec, so a
cell is computed in the same batch whatever the backend, the number of workers, or which cells an
earlier run had already finished.
"""
from __future__ import annotations

import hashlib
import json
import math
import numbers
from dataclasses import dataclass, field
from typing import Any, Callable, Hashable, Iterable, Iterator, Mapping, Optional, Sequence, Union

import numpy as np

from ..errors import ParameterError

__all__ = ["Grid", "Sweep", "Task", "canonical_json", "cell_key", "cell_seed", "cell_seed_sequence",
           "normalize_params", "normalize_result"]

Params = dict
AxisValues = Union[Sequence[Any], Callable[[dict], Iterable[Any]]]


def _scalar(v: Any, where: str) -> Any:
    """A JSON scalar (or list of them) equal to ``v``; numpy scalars and 0-dim arrays/tensors are unwrapped."""
    if v is None or isinstance(v, (bool, str)):
        return v
    if isinstance(v, (np.bool_,)):
        return bool(v)
    if isinstance(v, numbers.Integral):
        return int(v)
    if isinstance(v, numbers.Real):
        return float(v)
    if isinstance(v, (list, tuple)):
        return [_scalar(x, where) for x in v]
    if hasattr(v, "ndim") and getattr(v, "ndim") == 0 and hasattr(v, "item"):     # 0-dim array or tensor
        return _scalar(v.item(), where)
    raise ParameterError(f"{where}: expected a JSON scalar (int, float, str, bool, None) or a list of them, "
                         f"got {type(v).__name__} {v!r:.80}")


def _named_scalars(mapping: Mapping, where: str, what: str, rule: Callable[[str, Any], Any]) -> dict:
    """``{name: rule(name, JSON scalar)}`` of a mapping with string keys (``what`` names them in the error)."""
    out = {}
    for k, v in mapping.items():
        if not isinstance(k, str):
            raise ParameterError(f"{where}: {what} names must be strings, got {k!r}")
        out[k] = rule(k, _scalar(v, f"{where}[{k!r}]"))
    return out


def normalize_params(params: Mapping[str, Any]) -> dict:
    """Cell parameters as plain JSON values (tuples become lists); raises :class:`ParameterError` otherwise."""
    if not isinstance(params, Mapping):
        raise ParameterError(f"params: expected a mapping of parameter names to values, got {type(params).__name__}")
    def finite(k, v):
        if isinstance(v, float) and not math.isfinite(v):
            raise ParameterError(f"params[{k!r}]: expected a finite number, got {v}")
        return v
    return _named_scalars(params, "params", "parameter", finite)


def normalize_result(result: Any, where: str = "result") -> dict:
    """A cell's result as ``{str: JSON scalar}``; non-finite floats become ``None`` (JSON has no NaN)."""
    if not isinstance(result, Mapping):
        raise ParameterError(f"{where}: a cell must return a dict of numbers, got {type(result).__name__}")
    def column(k, v):
        if isinstance(v, list):
            raise ParameterError(f"{where}[{k!r}]: expected a scalar (one table column per number), got a list")
        return None if isinstance(v, float) and not math.isfinite(v) else v
    return _named_scalars(result, where, "result", column)


def canonical_json(obj: Any) -> str:
    """Canonical JSON text: sorted keys, no whitespace, no NaN. Equal parameters give equal text."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False, ensure_ascii=True)


def _digest(params: Mapping[str, Any]) -> bytes:
    return hashlib.sha256(canonical_json(normalize_params(params)).encode("ascii")).digest()


def cell_key(params: Mapping[str, Any]) -> str:
    """Stable identifier of a cell: the first 32 hex digits of SHA-256 of its canonical JSON."""
    return _digest(params).hex()[:32]


def cell_seed_sequence(params: Mapping[str, Any], root_seed: int = 0) -> np.random.SeedSequence:
    """``numpy.random.SeedSequence`` of a cell: entropy = (root seed, the 8 32-bit words of the key's digest)."""
    if not isinstance(root_seed, numbers.Integral) or isinstance(root_seed, bool) or root_seed < 0:
        raise ParameterError(f"root_seed: expected a non-negative integer, got {root_seed!r}")
    words = np.frombuffer(_digest(params), dtype="<u4").tolist()
    return np.random.SeedSequence([int(root_seed)] + words)


def cell_seed(params: Mapping[str, Any], root_seed: int = 0) -> int:
    """A cell's seed, an integer in ``[0, 2**63)`` (valid for ``numpy.random.default_rng`` and
    ``torch.Generator().manual_seed``), from :func:`cell_seed_sequence`."""
    return int(cell_seed_sequence(params, root_seed).generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))


class Grid:
    """An ordered list of cells (parameter dicts).

    Build one with :meth:`product` (axes varying fastest on the right; an axis may be a callable of the
    parameters to its left, for dependent ranges such as ``m`` from 1 to ``n``), filter it with
    :meth:`where`, join grids with ``+``, or give the cells directly with :meth:`of`.

    Examples
    --------
    >>> g = Grid.product(n=[2, 4], m=lambda c: range(1, c["n"] + 1), draw=range(3))
    >>> len(g)
    18
    """

    def __init__(self, cells: Iterable[Mapping[str, Any]] = (), *, description: Optional[dict] = None):
        self._cells: list[dict] = []
        seen: dict[str, int] = {}
        for c in cells:
            c = normalize_params(c)
            k = cell_key(c)
            if k in seen:
                raise ParameterError(f"grid: cell {c} appears twice (positions {seen[k]} and {len(self._cells)})")
            seen[k] = len(self._cells)
            self._cells.append(c)
        self._keys = list(seen)
        self.description = description if description is not None else {"cells": len(self._cells)}

    @classmethod
    def of(cls, cells: Iterable[Mapping[str, Any]]) -> "Grid":
        """A grid of the given cells, in the given order."""
        return cls(list(cells), description={"explicit": True})

    @classmethod
    def product(cls, **axes: AxisValues) -> "Grid":
        """Cartesian product of the axes, in keyword order (the last axis varies fastest).

        An axis is a sequence of values or a callable ``f(partial) -> iterable`` of the parameters of
        the axes before it (duplicates in its output are dropped, order kept).
        """
        if not axes:
            raise ParameterError("Grid.product: expected at least one axis")
        cells: list[dict] = [{}]
        desc = {}
        for name, values in axes.items():
            if not callable(values):
                if isinstance(values, (str, bytes)) or not isinstance(values, Iterable):
                    raise ParameterError(f"Grid.product: axis {name!r} must be a sequence of values or a callable, "
                                         f"got {values!r:.80}")
                values = list(values)
            nxt = []
            for c in cells:
                vals = values(dict(c)) if callable(values) else values
                if isinstance(vals, (str, bytes)) or not isinstance(vals, Iterable):
                    raise ParameterError(f"Grid.product: axis {name!r} must give a sequence of values, got {vals!r:.80}")
                uniq = {canonical_json(v): v for v in (_scalar(x, f"axis {name!r}") for x in vals)}
                nxt.extend({**c, name: v} for v in uniq.values())
            cells = nxt
            desc[name] = "dependent" if callable(values) else [_scalar(v, f"axis {name!r}") for v in values]
        return cls(cells, description={"product": desc})

    def where(self, predicate: Callable[[dict], bool], *, label: str = "filtered") -> "Grid":
        """The cells for which ``predicate(cell)`` is true, order kept."""
        return Grid([c for c in self._cells if predicate(dict(c))],
                    description={**self.description, "where": label})

    def __add__(self, other: "Grid") -> "Grid":
        if not isinstance(other, Grid):
            return NotImplemented
        return Grid(self._cells + other._cells, description={"union": [self.description, other.description]})

    def __len__(self) -> int:
        return len(self._cells)

    def __iter__(self) -> Iterator[dict]:
        return (dict(c) for c in self._cells)

    def __getitem__(self, i: int) -> dict:
        return dict(self._cells[i])

    @property
    def keys(self) -> list[str]:
        """Cell keys, in grid order."""
        return list(self._keys)

    def digest(self) -> str:
        """SHA-256 of the ordered list of cell keys (identifies the grid in provenance)."""
        return hashlib.sha256("".join(self._keys).encode("ascii")).hexdigest()[:32]

    def __repr__(self) -> str:
        return f"Grid({len(self)} cells)"


@dataclass(frozen=True)
class Task:
    """Cells computed in one call: ``index`` (position in the sweep's partition), ``keys``, ``params``,
    ``seeds`` and the shared ``shape`` key. ``isolated`` marks a one-cell re-run of a failed task."""

    index: int
    keys: tuple
    params: tuple
    seeds: tuple
    shape: Any
    cost: float = 1.0
    isolated: bool = False

    def __len__(self) -> int:
        return len(self.keys)


@dataclass
class Sweep:
    """A study: a pure function of ``(params, seed)`` over a grid.

    Parameters
    ----------
    name : str, identifies the study in its store (a store refuses a sweep of another name or version)
    grid : Grid
    cell : callable ``(params: dict, seed: int) -> dict``, optional
        One cell; returns a flat dict of JSON scalars (numbers, bools, strings, None).
    cell_batch : callable ``(params: list[dict], seeds: list[int]) -> list[dict]``, optional
        Several cells of the same shape at once (stacked on the batch dimension); returns one dict per
        cell, in order. Used when given; ``cell`` is then optional (a one-cell call is
        ``cell_batch([p], [s])[0]``).
    shape : sequence of parameter names or callable ``params -> hashable``, optional
        Only cells with equal shape share a task. Default: one group (any cells may share a task, which
        suits ``cell``); with ``cell_batch`` name the parameters that fix array shapes (for instance
        ``("n", "m")``) so that a task only stacks compatible cells.
    task_size : int or callable ``shape -> int``
        Largest number of cells per task. Choose it so that a task's work is large against the
        backend's per-task overhead (see ``benchmarks/sweep_overhead.py``).
    root_seed : int, mixed into every cell's seed
    version : str, the study's version; bump it when the cell function changes meaning
    volatile : sequence of str, result columns that legitimately differ between runs (timings);
        :meth:`SweepResult.table` can leave them out so two runs compare equal
    cost : callable ``params -> float``, optional estimate of a cell's work; tasks are submitted largest
        first (order never changes results, only how well the workers are packed)
    """

    name: str
    grid: Grid
    cell: Optional[Callable[[dict, int], dict]] = None
    cell_batch: Optional[Callable[[list, list], list]] = None
    shape: Union[Sequence[str], Callable[[dict], Hashable], None] = None
    task_size: Union[int, Callable[[Any], int]] = 1
    root_seed: int = 0
    version: str = "1"
    volatile: Sequence[str] = ()
    cost: Optional[Callable[[dict], float]] = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ParameterError(f"name: expected a non-empty string, got {self.name!r}")
        if not isinstance(self.grid, Grid):
            raise ParameterError(f"grid: expected a Grid, got {type(self.grid).__name__}")
        if self.cell is None and self.cell_batch is None:
            raise ParameterError("cell, cell_batch: give at least one of them")
        for nm in ("cell", "cell_batch", "cost"):
            f = getattr(self, nm)
            if f is not None and not callable(f):
                raise ParameterError(f"{nm}: expected a callable, got {type(f).__name__}")
        if not (callable(self.task_size) or (isinstance(self.task_size, numbers.Integral) and self.task_size >= 1)):
            raise ParameterError(f"task_size: expected an integer >= 1 or a callable, got {self.task_size!r}")
        cell_seed_sequence({}, self.root_seed)            # validates root_seed
        self.volatile = tuple(self.volatile)

    def shape_of(self, params: dict) -> Any:
        """The stacking key of a cell (a JSON-able value)."""
        if self.shape is None:
            return None
        if callable(self.shape):
            return _scalar(self.shape(dict(params)), "shape(params)")
        missing = [k for k in self.shape if k not in params]
        if missing:
            raise ParameterError(f"shape: parameters {missing} are not in the cell {params}")
        return [params[k] for k in self.shape]

    def size_for(self, shape: Any) -> int:
        size = self.task_size(shape) if callable(self.task_size) else self.task_size
        if not isinstance(size, numbers.Integral) or size < 1:
            raise ParameterError(f"task_size({shape!r}): expected an integer >= 1, got {size!r}")
        return int(size)

    def seed(self, params: Mapping[str, Any]) -> int:
        """The seed of a cell (see :func:`cell_seed`)."""
        return cell_seed(params, self.root_seed)

    def tasks(self) -> list[Task]:
        """The partition of the whole grid into tasks: grouped by shape (groups in order of first
        appearance), cells in grid order inside a group, chunks of at most ``task_size``."""
        groups: dict[str, list[int]] = {}
        shapes: dict[str, Any] = {}
        cells = list(self.grid)
        keys = self.grid.keys
        for i, c in enumerate(cells):
            s = self.shape_of(c)
            sk = canonical_json(s)
            groups.setdefault(sk, []).append(i)
            shapes[sk] = s
        tasks = []
        for sk, idx in groups.items():
            size = self.size_for(shapes[sk])
            for j in range(0, len(idx), size):
                chunk = idx[j:j + size]
                cost = float(sum(self.cost(cells[i]) for i in chunk)) if self.cost else float(len(chunk))
                tasks.append(Task(index=len(tasks), keys=tuple(keys[i] for i in chunk),
                                  params=tuple(cells[i] for i in chunk),
                                  seeds=tuple(self.seed(cells[i]) for i in chunk), shape=shapes[sk], cost=cost))
        return tasks

    def describe(self) -> dict:
        """JSON-ready description (recorded in the store and in provenance)."""
        return {"name": self.name, "version": self.version, "root_seed": int(self.root_seed),
                "cells": len(self.grid), "grid_digest": self.grid.digest(), "grid": self.grid.description,
                "shape": (list(self.shape) if self.shape is not None and not callable(self.shape)
                          else getattr(self.shape, "__name__", None)),
                "task_size": self.task_size if not callable(self.task_size) else getattr(
                    self.task_size, "__name__", "callable"),
                "batched": self.cell_batch is not None, "volatile": list(self.volatile), **self.meta}
