"""Signals on a grid of times in one vectorised call (probes and camouflages of the known families), and
the ISS bound checked on such a grid."""
from __future__ import annotations

import math

import torch

from .._checks import ISSBoundError, as_tensor
from ..errors import ParameterError
from .camouflage import NormalizedCamouflage, ScalarCamouflage, paper_f
from .probes import SumOfSines
from .._checks import broadcast_shapes

__all__ = ["on_grid", "camouflage_sup_norm", "check_iss"]


def on_grid(sig, t: torch.Tensor, core: int) -> torch.Tensor:
    """A probe (``core = 1``) or camouflage (``core = 2``) on the times ``t : (T,)``: ``(*b, T, *core)``.

    Known families are evaluated in one vectorised call; any other callable is called once per time."""
    if type(sig) is SumOfSines:
        # in chunks of times: the (*b, T, m, k) sine arguments of a large batch would not fit otherwise
        per_time = max(1, math.prod(broadcast_shapes(sig.amplitude.shape, sig.freq.shape, sig.phase.shape)))
        chunk = max(1, 2 ** 21 // per_time)

        def part(tc):
            arg = sig.freq.unsqueeze(-3) * tc[:, None, None] + sig.phase.unsqueeze(-3)
            return (sig.amplitude.unsqueeze(-3) * torch.sin(arg)).sum(-1)
        return torch.cat([part(t[i:i + chunk]) for i in range(0, t.shape[0], chunk)], -2)
    if isinstance(sig, NormalizedCamouflage) and type(sig).__call__ is NormalizedCamouflage.__call__:
        v = sig.grid_values(t)                                       # a constant family gives one time
        return v.expand(*v.shape[:-3], t.shape[0], *v.shape[-2:])
    if type(sig) is ScalarCamouflage and sig.f is paper_f:
        return paper_f(t)[:, None, None] * sig.M.unsqueeze(-3)
    vals = torch.broadcast_tensors(*[sig(ti) for ti in t])
    return torch.stack(vals, -1 - core)


# Times per batched norm evaluation in camouflage_sup_norm: bounds the (*batch, chunk, m, n) temporaries.
SUP_NORM_CHUNK = 4096


def camouflage_sup_norm(F, t_grid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Largest spectral norm of ``F(t)`` over ``t_grid : (T,)``.

    Returns ``(sup, argmax_t)``, each ``(*batch,)``. Differentiable in ``F``'s parameters. The known
    families are evaluated on chunks of the grid in one call each (:func:`on_grid`), any other callable
    once per time.
    """
    best_v, best_t = None, None
    for i in range(0, t_grid.shape[0], SUP_NORM_CHUNK):
        tc = t_grid[i:i + SUP_NORM_CHUNK]
        norms = torch.linalg.matrix_norm(on_grid(F, tc, 2), ord=2)             # (*batch, chunk)
        v, idx = norms.max(-1)
        ta = tc[idx]
        if best_v is None:
            best_v, best_t = v, ta
        else:
            better = v > best_v
            best_v, best_t = torch.where(better, v, best_v), torch.where(better, ta, best_t)
    return best_v, best_t


def check_iss(F, t_grid, gamma: float) -> float:
    """Raise :class:`ISSBoundError` if ``||F(t)||_2 > gamma`` at a time of ``t_grid``; else return the sup."""
    t_grid = as_tensor(t_grid, "t_grid")
    if not gamma > 0:
        raise ParameterError(f"gamma: expected a positive ISS bound, got {gamma}")
    with torch.no_grad():
        sup, t_at = camouflage_sup_norm(F, t_grid)
    worst = int(sup.reshape(-1).argmax())
    s, ta = float(sup.reshape(-1)[worst]), float(t_at.reshape(-1)[worst])
    if s > gamma * (1 + 1e-12):
        raise ISSBoundError(f"camouflage: ||F(t)||_2 = {s:.6g} at t = {ta:.4g} s exceeds the ISS bound "
                            f"gamma = {gamma:.6g} (Assumption 4)")
    return s
