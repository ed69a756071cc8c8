"""Interval data matrices of the off-policy ADP identity (paper eqs. (4)-(6); docs/theory.md, section 3).

Row ``i`` of every block belongs to the interval ``[t_i, t_i + T]``:

* ``dxx``   : ``(x_a x_b)(t_i + T) - (x_a x_b)(t_i)``, ``a <= b`` (the paper's ``N_xx``, symmetric reduction)
* ``Ixx``   : ``int x_a x_b``, ``a <= b`` (``M_xx`` in symmetric reduction; ``x (x) x`` is symmetric)
* ``Ixu``   : ``int x u'`` as ``(n, m)`` matrices (``M_xu0``: ``vec(Ixu) = int u (x) x``, column-stacking)
* ``Ixpsi`` : ``int x psi'`` as ``(n, m)`` matrices (``M_xpsi``)
* ``dx``, ``Ix``, ``Iu``: ``x(t_i+T) - x(t_i)``, ``int x``, ``int u`` (what the eavesdropper fits)
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Optional

import torch

from ._checks import ShapeError, check_count, check_finite
from .linalg import sym_quad, sym_weights
from .simulate import Trajectory
from .errors import ParameterError

__all__ = ["IntervalData", "interval_data", "rank_report"]


@dataclass
class IntervalData:
    """Interval data, ``L`` rows.

    Attributes
    ----------
    dxx : (*batch, L, p) tensor, ``p = n(n+1)/2``
    Ixx : (*batch, L, p) tensor
    Ixu : (*batch, L, n, m) tensor
    Ixpsi : (*batch, L, n, m) tensor or None (no camouflage)
    dx : (*batch, L, n) tensor
    Ix : (*batch, L, n) tensor
    Iu : (*batch, L, m) tensor
    Ipsi : (*batch, L, m) tensor or None
    T : float, interval length in seconds
    rel_error : float or None, estimated relative error of the interval integrals (recorded by
        :func:`~arrl_torch.simulate`; ``None``: unknown, rounding only)
    """

    dxx: torch.Tensor
    Ixx: torch.Tensor
    Ixu: torch.Tensor
    Ixpsi: Optional[torch.Tensor]
    dx: torch.Tensor
    Ix: torch.Tensor
    Iu: torch.Tensor
    Ipsi: Optional[torch.Tensor]
    T: float
    rel_error: Optional[float] = None

    @property
    def n(self) -> int:
        return self.dx.shape[-1]

    @property
    def m(self) -> int:
        return self.Iu.shape[-1]

    @property
    def L(self) -> int:
        return self.dx.shape[-2]

    @property
    def batch_shape(self) -> torch.Size:
        return self.dx.shape[:-2]

    def total_input(self) -> "IntervalData":
        """The learner's record of the total input ``v = u + psi`` in place of ``u``, camouflage dropped
        (the reduced ARRL of docs/theory.md, section 2 is Algorithm 1 on this)."""
        if self.Ixpsi is None:
            return self
        return replace(self, Ixu=self.Ixu + self.Ixpsi, Iu=self.Iu + self.Ipsi, Ixpsi=None, Ipsi=None)

    def without_camouflage_record(self) -> "IntervalData":
        """What an eavesdropper (or a learner ignoring ``psi``) has: the camouflage record removed."""
        return replace(self, Ixpsi=None, Ipsi=None)

    def select(self, rows) -> "IntervalData":
        """Rows ``rows`` (index or slice along ``L``)."""
        def pick(z, core):
            if z is None:
                return None
            idx = (Ellipsis, rows) + (slice(None),) * core
            return z[idx]
        return IntervalData(pick(self.dxx, 1), pick(self.Ixx, 1), pick(self.Ixu, 2), pick(self.Ixpsi, 2),
                            pick(self.dx, 1), pick(self.Ix, 1), pick(self.Iu, 1), pick(self.Ipsi, 1), self.T,
                            self.rel_error)

    def batch_element(self, index) -> "IntervalData":
        """The batch element(s) ``index`` (an int, slice or tuple indexing the batch dimensions)."""
        if not isinstance(index, tuple):
            index = (index,)
        nb = len(self.batch_shape)
        if len(index) > nb:
            raise ParameterError(f"index: expected at most {nb} batch indices, got {len(index)}")

        def pick(z, core):
            if z is None:
                return None
            extra = len(z.shape) - core - 1 - nb      # the block's own batch dims (may broadcast)
            zb = z.expand(*self.batch_shape, *z.shape[z.dim() - core - 1:]) if extra < 0 else z
            return zb[index]
        return IntervalData(pick(self.dxx, 1), pick(self.Ixx, 1), pick(self.Ixu, 2), pick(self.Ixpsi, 2),
                            pick(self.dx, 1), pick(self.Ix, 1), pick(self.Iu, 1), pick(self.Ipsi, 1), self.T,
                            self.rel_error)

    @staticmethod
    def cat(parts: list["IntervalData"]) -> "IntervalData":
        """Stack the rows of several data sets (same ``n``, ``m``, ``T`` and camouflage presence)."""
        if not parts:
            raise ParameterError("parts: expected at least one IntervalData")
        has_psi = {p.Ixpsi is not None for p in parts}
        if len(has_psi) > 1:
            raise ParameterError("parts: all or none of the data sets must carry a camouflage record")

        def c(name, core):
            zs = [getattr(p, name) for p in parts]
            return None if zs[0] is None else torch.cat(zs, -1 - core)
        return IntervalData(c("dxx", 1), c("Ixx", 1), c("Ixu", 2), c("Ixpsi", 2), c("dx", 1), c("Ix", 1),
                            c("Iu", 1), c("Ipsi", 1), parts[0].T,
                            max((p.rel_error for p in parts if p.rel_error is not None), default=None))


def interval_data(traj: Trajectory, *, samples_per_interval: int = 1, skip: int = 0,
                  x_measured: Optional[torch.Tensor] = None) -> IntervalData:
    """Build the interval data from a trajectory.

    Parameters
    ----------
    traj : Trajectory with integrals (from ``simulate(..., integrals=True)``)
    samples_per_interval : int, samples per interval ``T = samples_per_interval * dt``
    skip : int, samples dropped at the start
    x_measured : (*batch, S+1, n) tensor, optional; measured states (for instance noisy) used for the
        end-point terms ``dxx`` and ``dx`` in place of ``traj.x``

    Returns
    -------
    IntervalData with ``L = (S - skip) // samples_per_interval`` rows. With ``samples_per_interval = 1`` its
    integral blocks (``Ixx``, ``Ixu``, ``Ix``, ...) are views of the trajectory's (no copy): write into either in
    place and the other changes too (clone first).
    """
    if traj.Ixx is None:
        raise ParameterError("traj: has no interval integrals; simulate with integrals=True")
    k = check_count(samples_per_interval, "samples_per_interval")
    skip = check_count(skip, "skip", minimum=0)
    S = traj.Ixx.shape[-2]
    if k < 1 or skip < 0 or skip + k > S:
        raise ParameterError(f"samples_per_interval={samples_per_interval}, skip={skip}: need k >= 1 and "
                         f"skip + k <= {S} samples")
    L = (S - skip) // k
    stop = skip + L * k
    x = traj.x if x_measured is None else x_measured
    if x.shape[-2:] != traj.x.shape[-2:]:
        raise ShapeError(f"x_measured: expected shape (*batch, {traj.x.shape[-2]}, {traj.n}), got {tuple(x.shape)}")

    def group(z, core):
        if z is None:
            return None
        z = z[(Ellipsis, slice(skip, stop)) + (slice(None),) * core]
        if k == 1:
            # One sample per interval: the rows are the samples' integrals themselves (a view; summing over the
            # one-sample groups would copy every block, about a tenth of a batch's simulation time).
            return z
        return z.reshape(*z.shape[:-1 - core], L, k, *z.shape[-core:]).sum(-1 - core)

    ends = x[..., skip:stop + 1:k, :]
    q = sym_quad(ends)
    return IntervalData(dxx=q[..., 1:, :] - q[..., :-1, :], Ixx=group(traj.Ixx, 1), Ixu=group(traj.Ixu, 2),
                        Ixpsi=group(traj.Ixpsi, 2), dx=ends[..., 1:, :] - ends[..., :-1, :],
                        Ix=group(traj.Ix, 1), Iu=group(traj.Iu, 1), Ipsi=group(traj.Ipsi, 1), T=k * traj.dt,
                        rel_error=getattr(traj, "rel_error", None))


def _rank(M: torch.Tensor) -> int:
    return int(torch.linalg.matrix_rank(M.detach()).min())


def _cond(M: torch.Tensor) -> float:
    s = torch.linalg.svdvals(M.detach())
    return float((s[..., 0] / s[..., -1]).max())


def rank_report(data: IntervalData) -> dict:
    """Rank and condition number of each block and of each algorithm's data matrix.

    Returns a dict (JSON-ready) with, per entry, ``rank``, ``cols``, ``cond`` and for the algorithms'
    matrices ``required`` (the paper's rank condition): Algorithm 1 and the reduced ARRL need
    ``rank [Ixx Ixu] = n(n+1)/2 + nm``, the paper's Algorithm 2 ``rank [Ixx Ixu Ixpsi] = n(n+1)/2 + 2nm``.
    The minimum over batch elements is reported.
    """
    n, m = data.n, data.m
    p = n * (n + 1) // 2
    check_finite(data.Ixx, "data.Ixx")
    blocks = {"dxx": data.dxx, "Ixx": data.Ixx, "Ixu": data.Ixu.flatten(-2)}
    if data.Ixpsi is not None:
        blocks["Ixpsi"] = data.Ixpsi.flatten(-2)
    out = {"L": data.L, "n": n, "m": m, "blocks": {}}
    w = sym_weights(n, dtype=data.Ixx.dtype, device=data.Ixx.device)
    for k, M in blocks.items():
        out["blocks"][k] = {"rank": _rank(M), "cols": M.shape[-1], "cond": _cond(M)}
    alg1 = torch.cat([data.Ixx * w, data.Ixu.flatten(-2)], -1)
    out["alg1"] = {"rank": _rank(alg1), "cols": alg1.shape[-1], "required": p + n * m, "cond": _cond(alg1)}
    if data.Ixpsi is not None:
        red = torch.cat([data.Ixx * w, (data.Ixu + data.Ixpsi).flatten(-2)], -1)
        out["reduced"] = {"rank": _rank(red), "cols": red.shape[-1], "required": p + n * m, "cond": _cond(red)}
        alg2 = torch.cat([alg1, data.Ixpsi.flatten(-2)], -1)
        out["alg2"] = {"rank": _rank(alg2), "cols": alg2.shape[-1], "required": p + 2 * n * m,
                       "cond": _cond(alg2)}
    return out
