"""Validation helpers used at every public entry point: tensors, matrices, weights and plants.

The error classes live in :mod:`arrl_torch.errors` (re-exported here for older imports). Validation
happens once, at public entry points. Every message names the argument, what was
found (shape, value) and what was expected; for a batch, the offending batch indices.

The validators (``check_finite``, ``check_scalar``, ``check_count``, ``check_increasing``,
``check_consistent``, ``check_matrix``, ``check_square``, ``check_weights``, ``check_interval_data``,
``broadcast_batch``, ``check_plant``) are the one set every entry point uses; call them, do not re-implement
them. Non-finite input must be refused before it reaches LAPACK (eigvals, svd, lstsq can crash on NaN).
"""
from __future__ import annotations

import math
import numbers
from typing import NamedTuple, Optional, Sequence

import torch

from .errors import (ConvergenceError, ISSBoundError, NonFiniteError, ParameterError, RankConditionError,  # noqa: F401
                     ShapeError, StabilityError, WeightError)

__all__ = [
    "PlantInfo",
    "check_plant",
    "ShapeError",
    "NonFiniteError",
    "WeightError",
    "RankConditionError",
    "ISSBoundError",
    "StabilityError",
    "ConvergenceError",
    "as_tensor",
    "check_finite",
    "check_scalar",
    "check_count",
    "check_increasing",
    "check_consistent",
    "check_matrix",
    "check_square",
    "check_symmetric",
    "check_definite",
    "check_weights",
    "check_interval_data",
    "broadcast_batch",
]

DEFAULT_DTYPE = torch.float64

# Symmetry and definiteness are judged relative to the matrix norm (scipy.linalg's convention), so
# a large but symmetric Q + K'RK is not rejected for rounding error.
SYMMETRY_RTOL = 1e-10
DEFINITENESS_RTOL = 1e-12


def as_tensor(x, name: str, *, dtype=None, device=None) -> torch.Tensor:
    """Convert ``x`` to a floating tensor (float64 unless ``x`` already is a floating tensor)."""
    if isinstance(x, torch.Tensor):
        if not (x.is_floating_point() or x.is_complex()):
            x = x.to(dtype or DEFAULT_DTYPE)
        elif dtype is not None and x.dtype != dtype:
            x = x.to(dtype)
        if device is not None:
            x = x.to(device)
        return x
    try:
        return torch.as_tensor(x, dtype=dtype or DEFAULT_DTYPE, device=device)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise TypeError(f"{name}: expected a tensor or array-like of numbers, got {type(x).__name__}") from exc


def _batch_indices(mask: torch.Tensor, limit: int = 8) -> str:
    """Text listing the batch indices where ``mask : (*batch,)`` is True (at most ``limit``)."""
    if mask.dim() == 0:
        return ""
    idx = mask.nonzero().tolist()
    shown = ", ".join(str(tuple(i)) if len(i) > 1 else str(i[0]) for i in idx[:limit])
    more = f" and {len(idx) - limit} more" if len(idx) > limit else ""
    return f"batch element(s) {shown}{more}"


def check_finite(x: torch.Tensor, name: str, core: Optional[int] = None) -> None:
    """``x`` has no NaN or infinite entry; else :class:`NonFiniteError` naming the offending positions.

    ``core`` is the number of trailing non-batch dimensions (2 for a matrix, 1 for a vector); when given,
    the message names the offending batch indices, otherwise the first offending entries.
    """
    xd = x.detach()
    # A sum is NaN/inf whenever an entry is (or on overflow): one cheap reduction, the exact test only then.
    if bool(torch.isfinite(xd.sum())):
        return
    bad_mask = ~torch.isfinite(xd)
    if not bool(bad_mask.any()):
        return
    bad = int(bad_mask.sum())
    if core is not None and x.dim() > core:
        where = _batch_indices(bad_mask.flatten(-core).any(-1) if core > 0 else bad_mask)
    else:
        pos = [tuple(i) for i in bad_mask.nonzero().tolist()[:4]]
        where = "at " + ", ".join(str(q) for q in pos) + (" ..." if bad > 4 else "")
    raise NonFiniteError(f"{name}: {bad} of {x.numel()} entries are NaN or infinite (shape {tuple(x.shape)}), "
                         f"{where}; expected finite values")


def check_scalar(x, name: str, *, positive: bool = False, nonnegative: bool = False,
                 low: Optional[float] = None, high: Optional[float] = None) -> float:
    """A finite real number (Python, numpy or 0-dim tensor); returns it as a float.

    ``positive``: ``> 0``; ``nonnegative``: ``>= 0``; ``low``/``high``: inclusive bounds.
    Raises :class:`ParameterError` (wrong type or range) or :class:`NonFiniteError` (NaN, inf).
    """
    if isinstance(x, torch.Tensor):
        if x.numel() != 1:
            raise ParameterError(f"{name}: expected a real number, got a tensor of shape {tuple(x.shape)}")
        x = x.detach().item()
    if isinstance(x, bool) or not isinstance(x, numbers.Real):
        raise ParameterError(f"{name}: expected a real number, got {type(x).__name__} {x!r}")
    v = float(x)
    if not math.isfinite(v):
        raise NonFiniteError(f"{name}: expected a finite number, got {v}")
    if positive and not v > 0:
        raise ParameterError(f"{name}: expected a number > 0, got {v:g}")
    if nonnegative and not v >= 0:
        raise ParameterError(f"{name}: expected a number >= 0, got {v:g}")
    if low is not None and v < low:
        raise ParameterError(f"{name}: expected a number >= {low:g}, got {v:g}")
    if high is not None and v > high:
        raise ParameterError(f"{name}: expected a number <= {high:g}, got {v:g}")
    return v


def check_count(x, name: str, minimum: int = 1) -> int:
    """An integer count ``>= minimum``: ``int``, numpy integer or an integral float (``3.0``); returns ``int``.

    A non-integral float (``2.7``), a bool or a non-number raises :class:`ParameterError`; nothing is rounded.
    """
    if isinstance(x, torch.Tensor) and x.numel() == 1 and not x.is_floating_point() and x.dtype != torch.bool:
        x = int(x.item())
    if isinstance(x, bool) or not isinstance(x, numbers.Real):
        raise ParameterError(f"{name}: expected an integer >= {minimum}, got {type(x).__name__} {x!r}")
    if not isinstance(x, numbers.Integral):
        v = float(x)
        if not math.isfinite(v) or v != math.floor(v):
            raise ParameterError(f"{name}: expected an integer >= {minimum}, got the non-integral {x!r} "
                                 f"(counts are not rounded)")
    v = int(x)
    if v < minimum:
        raise ParameterError(f"{name}: expected an integer >= {minimum}, got {v}")
    return v


def check_increasing(t: torch.Tensor, name: str) -> None:
    """``t : (T,)`` finite and strictly increasing, else :class:`ParameterError` naming the first bad step."""
    if t.dim() != 1:
        raise ShapeError(f"{name}: expected a 1-D grid of times (T,), got shape {tuple(t.shape)}")
    check_finite(t, name)
    if t.numel() >= 2:
        steps = t.detach()[1:] - t.detach()[:-1]
        bad = (~(steps > 0)).nonzero().flatten()
        if bad.numel():
            i = int(bad[0])
            raise ParameterError(f"{name}: expected strictly increasing times, but {name}[{i + 1}] = "
                                 f"{float(t[i + 1]):g} <= {name}[{i}] = {float(t[i]):g} "
                                 f"({bad.numel()} non-increasing step(s)); integrating backwards is not supported")


def check_consistent(tensors: Sequence[torch.Tensor], names: Sequence[str]) -> None:
    """All tensors share one dtype and one device, else :class:`ParameterError` listing them."""
    ts = [(t, nm) for t, nm in zip(tensors, names) if isinstance(t, torch.Tensor)]
    if not ts:
        return
    dt0, dev0 = ts[0][0].dtype, ts[0][0].device
    if any(t.dtype != dt0 or t.device != dev0 for t, _ in ts):
        listed = ", ".join(f"{nm}: {t.dtype} on {t.device}" for t, nm in ts)
        raise ParameterError(f"expected one dtype and one device, got {listed}; convert with .to(dtype, device)")


def check_ndim(x: torch.Tensor, name: str, core: int, what: str) -> None:
    if x.dim() < core:
        raise ShapeError(f"{name}: expected shape {what} with {core} core dimension(s), got shape {tuple(x.shape)}")


def check_matrix(x: torch.Tensor, name: str, rows: Optional[int] = None, cols: Optional[int] = None,
                 what: Optional[str] = None) -> None:
    """``x`` must be ``(*batch, rows, cols)``; ``None`` means any size."""
    what = what or f"(*batch, {rows if rows is not None else 'r'}, {cols if cols is not None else 'c'})"
    check_ndim(x, name, 2, what)
    r, c = x.shape[-2:]
    if (rows is not None and r != rows) or (cols is not None and c != cols):
        raise ShapeError(f"{name}: expected shape {what}, got {tuple(x.shape)}")


def as_matrix(x, name: str, rows: int, cols: int, *, dtype=None, device=None) -> torch.Tensor:
    """``x`` as a finite ``(*batch, rows, cols)`` tensor of ``dtype`` on ``device`` (:func:`as_tensor`,
    :func:`check_matrix`, :func:`check_finite` naming the offending batch indices)."""
    x = as_tensor(x, name, dtype=dtype, device=device)
    check_matrix(x, name, rows, cols, what=f"(*batch, {rows}, {cols})")
    check_finite(x, name, core=2)
    return x


def check_square(x: torch.Tensor, name: str, n: Optional[int] = None) -> None:
    check_ndim(x, name, 2, "(*batch, n, n)")
    if x.shape[-1] != x.shape[-2]:
        raise ShapeError(f"{name}: expected a square matrix (*batch, n, n), got shape {tuple(x.shape)}")
    if n is not None and x.shape[-1] != n:
        raise ShapeError(f"{name}: expected shape (*batch, {n}, {n}), got {tuple(x.shape)}")


def check_symmetric(x: torch.Tensor, name: str, rtol: float = SYMMETRY_RTOL) -> None:
    """Symmetric per batch element, relative to that element's Frobenius norm."""
    xd = x.detach()
    asym = torch.linalg.matrix_norm(xd - xd.transpose(-1, -2))
    scale = torch.linalg.matrix_norm(xd).clamp_min(1e-300)
    rel = asym / scale
    bad = rel > rtol
    if bool(bad.any()):
        worst = float(rel.max())
        where = _batch_indices(bad)
        raise WeightError(f"{name}: expected a symmetric matrix{' at every batch element' if where else ''}; "
                          f"||{name} - {name}'||_F is {worst:.3e} relative to ||{name}||_F (tolerance {rtol:g})"
                          + (f" at {where}" if where else ""))


def check_definite(x: torch.Tensor, name: str, *, strict: bool) -> None:
    """Positive definite (``strict``) or semi-definite, per batch element relative to its largest eigenvalue."""
    ev = torch.linalg.eigvalsh(x.detach())
    lo, hi = ev.amin(-1), ev.abs().amax(-1)
    tol = DEFINITENESS_RTOL * hi.clamp_min(1e-300)
    bad = ~(lo > tol) if strict else lo < -tol * 1e3
    if bool(bad.any()):
        where = _batch_indices(bad)
        worst = float(lo[bad].min())
        kind = "positive definite" if strict else "positive semi-definite"
        raise WeightError(f"{name}: expected a {kind} matrix, smallest eigenvalue is {worst:.3e}"
                          + (f" at {where}" if where else ""))


def check_weights(Q: torch.Tensor, R: torch.Tensor, n: int, m: int) -> None:
    """``Q : (*batch, n, n)`` symmetric PSD and ``R : (*batch, m, m)`` symmetric PD, per batch element."""
    for M, name, size in ((Q, "Q", n), (R, "R", m)):
        check_square(M, name)
        if M.shape[-1] != size:
            raise ShapeError(f"{name}: expected shape (*batch, {size}, {size}) to match the system, "
                             f"got {tuple(M.shape)}")
        check_finite(M, name, core=2)
        check_symmetric(M, name)
    check_definite(Q, "Q", strict=False)
    check_definite(R, "R", strict=True)


_DATA_CORE = {"dxx": 2, "Ixx": 2, "Ixu": 3, "Ixpsi": 3, "dx": 2, "Ix": 2, "Iu": 2, "Ipsi": 2}


def check_interval_data(data, name: str = "data") -> None:
    """Every tensor field of an :class:`~arrl_torch.data.IntervalData` is finite (names field and batch index).

    Call it before any SVD, least-squares or eigenvalue routine sees the data (they may crash on NaN).
    """
    for field, core in _DATA_CORE.items():
        z = getattr(data, field, None)
        if isinstance(z, torch.Tensor):
            check_finite(z, f"{name}.{field}", core=core)
    T = getattr(data, "T", None)
    if T is not None:
        check_scalar(T, f"{name}.T", positive=True)


def check_hurwitz_input(A: torch.Tensor, name: str) -> None:
    """``A : (*batch, n, n)`` square and finite: what must hold before an eigenvalue routine sees it."""
    check_square(A, name)
    check_finite(A, name, core=2)


def broadcast_shapes(*shapes) -> torch.Size:
    """The broadcast of ``shapes`` (ints or sequences of ints) by torch's rules, in plain Python.

    Same result as ``torch.broadcast_shapes``, which imports torch's symbolic-shape machinery (and sympy) on its
    first call: about 0.6 s of CPU in every fresh process, a sweep worker's included. Raises ShapeError (not
    RuntimeError) when the shapes do not broadcast.
    """
    out: list = []
    for s in shapes:
        dims = (int(s),) if isinstance(s, numbers.Integral) else tuple(int(d) for d in s)
        if len(dims) > len(out):
            out = [1] * (len(dims) - len(out)) + out
        for i in range(1, len(dims) + 1):
            d, o = dims[-i], out[-i]
            if d < 0 or (o != 1 and d != 1 and d != o):
                listed = [x if isinstance(x, numbers.Integral) else tuple(x) for x in shapes]
                raise ShapeError(f"shapes {listed} do not broadcast: size {d} against {o} in dimension {-i}")
            if o == 1:
                out[-i] = d
    return torch.Size(out)


def broadcast_batch(shapes: Sequence[torch.Size], names: Sequence[str]) -> torch.Size:
    """Broadcast the batch parts of several shapes, naming the culprits on failure."""
    try:
        return broadcast_shapes(*shapes)
    except ShapeError as exc:
        listed = ", ".join(f"{nm} batch {tuple(s)}" for nm, s in zip(names, shapes))
        raise ShapeError(f"batch dimensions do not broadcast: {listed}") from exc


def required_intervals_message(what: str, shape, rank: int, required: int, n_rows: int) -> str:
    missing = required - rank
    more = max(missing, required - n_rows)
    return (f"{what}: data matrix of shape {tuple(shape)} has rank {rank}, {required} is needed for a unique "
            f"solution; collect at least {more} more independent intervals (or a richer probe: more sines, "
            f"a wider frequency band)")



class PlantInfo(NamedTuple):
    """What :func:`check_plant` found: sizes, and the dtype and device outputs follow."""

    n: int
    m: int
    dtype: torch.dtype
    device: Optional[torch.device]


def check_plant(system, name: str = "system") -> PlantInfo:
    """Validate a plant: an object with integer sizes ``n, m >= 1`` and ``f(t, x, v) -> dx/dt``.

    A plant that carries matrices ``A`` and ``B`` (a :class:`~arrl_torch.systems.LinearSystem`) must have
    ``A : (*batch, n, n)`` and ``B : (*batch, n, m)``. The dtype is ``system.dtype`` (float64 if the plant
    has none) and must be a floating dtype; the device is ``system.device`` (None: torch's default).

    Raises
    ------
    TypeError
        ``system`` lacks ``n``, ``m`` or a callable ``f``.
    ShapeError
        ``n`` or ``m`` is not a positive integer, or ``A``, ``B`` do not match them.
    ParameterError
        ``system.dtype`` is not a floating dtype.
    """
    missing = [a for a in ("n", "m", "f") if not hasattr(system, a)]
    if missing or not callable(system.f):
        raise TypeError(f"{name}: expected a plant with attributes n, m and a method f(t, x, v), got "
                        f"{type(system).__name__} (missing: {', '.join(missing) or 'callable f'})")
    n, m = system.n, system.m
    for label, size in (("n", n), ("m", m)):
        if isinstance(size, bool) or not isinstance(size, int) or size < 1:
            raise ShapeError(f"{name}.{label}: expected a positive integer, got {size!r}")
    A, B = getattr(system, "A", None), getattr(system, "B", None)
    if isinstance(A, torch.Tensor) and isinstance(B, torch.Tensor):
        check_square(A, f"{name}.A", n)
        check_matrix(B, f"{name}.B", rows=n, cols=m, what=f"(*batch, {n}, {m})")
    dtype = getattr(system, "dtype", DEFAULT_DTYPE)
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise ParameterError(f"{name}.dtype: expected a floating torch dtype, got {dtype!r}")
    return PlantInfo(n, m, dtype, getattr(system, "device", None))
