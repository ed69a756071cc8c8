"""The eavesdropper's identification: one model type, the least-squares fit, the paper's worst case and a
camouflage-aware identifier (docs/theory.md, section 6).

Threat model. During exploration the attacker records ``x(t)`` and the input channel ``u0(t)``, never
the camouflage ``psi`` (it enters at a protected internal point). On every interval ``[t_i, t_i + T]``
the plant obeys ``x(t_i+T) - x(t_i) = A int x + B int (u0 + psi)``; the attacker fits the model without
``psi``,

    dx_i = A~ Ix_i + B~ Iu_i          (least squares over the intervals, :func:`identify_ls`),

which is exact (to the integrator's rounding) without camouflage and biased with it. The attacker's model
is written ``(A~, B~)`` (``A_tilde``, ``B_tilde``) throughout the package, after the paper's ``x~``; the
designer's own estimate is ``(A_hat, B_hat)``. The paper's "worst case" is :func:`worst_case_model`:
``A~ = A + eps_sc B F(t0)``, ``B~ = B``.

Camouflage-aware identifier
---------------------------
:class:`AwareIdentifier` suspects a time-varying state feedback hidden in the input,
``x' = A~ x + B~ u0 + sum_j g_j(t) H_j x`` (``H_j`` stands for ``B~ G_j``), with a basis ``g_j`` in time
(Legendre polynomials ``P_1..P_p`` of the scaled exploration time and sinusoids ``sin(w_j t + phi_j)``
whose frequencies and phases it *learns* by gradient descent on its own fit residual). The fit is linear
in ``(A~, B~, H_j)`` and needs the integrals ``int g_j(t) x(t) dt`` per interval, which the exploration's
stage record gives at the simulator's accuracy (:class:`~arrl_torch.simulate.StageRecord`,
docs/theory.md, section 4). A constant ``g`` is excluded on purpose: ``B~ G_0 x`` and ``A~ x`` are the same
regressor, so the time average of ``B F(t)`` is *not identifiable from (x, u0)*; it always ends up in
``A~`` (docs/theory.md, section 7).

Both fits use one least-squares solver (:func:`_lstsq`: column-scaled QR with a backward that stays
accurate for exactly consistent fits), so every model is differentiable in the data.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Optional

import torch

from ._checks import (RankConditionError, ShapeError, as_tensor, broadcast_batch, check_finite, check_matrix,
                      check_scalar, check_square)
from ._optim import Adam
from .data import IntervalData
from .errors import ParameterError
from .simulate import StageRecord
from ._checks import broadcast_shapes

__all__ = ["IdentifiedModel", "MODEL_KINDS", "identify_ls", "worst_case_model", "AwareIdentifier"]

MODEL_KINDS = ("ls", "ls_total_input", "aware", "worst_case", "exact", "subspace")
# Singular values of [Ix Iu] below this fraction of the largest count as zero (rank of the LS fit).
LS_RANK_RTOL = 1e-12
# Relative fit residual below which a fit counts as exact (rounding only); see _ExactFitLstsq.
EXACT_FIT_RTOL = 1e-8


@dataclass(frozen=True, eq=False)
class IdentifiedModel:
    """An attacker's (or designer's) model ``x' = A x + B u (+ sum_j g_j(t) H_j x)``.

    Attributes
    ----------
    A : (*batch, n, n) tensor
    B : (*batch, n, m) tensor
    residual : (*batch,) tensor, relative fit residual ``||dx - fit||_F / ||dx||_F`` (zero for models not
        fitted to data)
    kind : str, one of :data:`MODEL_KINDS`: ``"ls"`` (eavesdropper), ``"ls_total_input"`` (designer),
        ``"aware"`` (:class:`AwareIdentifier`), ``"worst_case"``, ``"exact"``, ``"subspace"``
        (:func:`~arrl_torch.subspace.identify_subspace`)
    H : (*batch, J, n, n) tensor or None, the aware identifier's time-varying feedback terms
    cond : (*batch,) tensor or None, condition number of the regressor ``[Ix Iu]`` of a least-squares fit
    """

    A: torch.Tensor
    B: torch.Tensor
    residual: torch.Tensor
    kind: str
    H: Optional[torch.Tensor] = None
    cond: Optional[torch.Tensor] = None


class _ExactFitLstsq(torch.autograd.Function):
    """``theta = argmin ||Phi theta - Y||`` by QR, with a backward that stays accurate for ill-conditioned,
    exactly consistent fits.

    The LS derivative is ``dtheta = Phi^+ (dY - dPhi theta) + (Phi'Phi)^-1 dPhi' r``, ``r = Y - Phi theta``.
    When the data are explained exactly (the aware identifier on camouflage in its span, the eavesdropper
    without camouflage) ``r`` is rounding noise, and the second term multiplies it by ``cond(Phi)^2``
    (~1e20 for the 12-sine basis): autograd's generic QR backward then returns garbage (measured: 25 % off
    a finite difference). Here the second term is dropped for columns whose relative residual is below
    ``EXACT_FIT_RTOL`` and kept otherwise.
    """

    @staticmethod
    def forward(ctx, Phi, Y):
        Qm, Rm = torch.linalg.qr(Phi, mode="reduced")
        theta = torch.linalg.solve_triangular(Rm, Qm.transpose(-1, -2) @ Y, upper=True)
        r = Y - Phi @ theta
        rel = torch.linalg.vector_norm(r, dim=-2) / torch.linalg.vector_norm(Y, dim=-2).clamp_min(1e-300)
        r = r * (rel > EXACT_FIT_RTOL).to(r.dtype).unsqueeze(-2)
        ctx.save_for_backward(Qm, Rm, theta, r)
        return theta

    @staticmethod
    def backward(ctx, g):
        Qm, Rm, theta, r = ctx.saved_tensors
        Rt = Rm.transpose(-1, -2)
        u = torch.linalg.solve_triangular(Rt, g, upper=False)              # R^-T g
        Z = Qm @ u                                                          # Phi^+' g
        w = torch.linalg.solve_triangular(Rm, u, upper=True)               # (Phi'Phi)^-1 g
        return -Z @ theta.transpose(-1, -2) + r @ w.transpose(-1, -2), Z


def _lstsq(Phi: torch.Tensor, Y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Column-scaled least squares ``min ||Phi theta - Y||`` (full column rank); returns
    ``(theta, relative residual)``."""
    scale = torch.linalg.vector_norm(Phi.detach(), dim=-2, keepdim=True).clamp_min(1e-300)
    theta = _ExactFitLstsq.apply(Phi / scale, Y) / scale.transpose(-1, -2)
    res = torch.linalg.matrix_norm(Y - Phi @ theta) / torch.linalg.matrix_norm(Y).clamp_min(1e-300)
    return theta, res


def _check_data(data) -> None:
    if not isinstance(data, IntervalData):
        raise TypeError(f"data: expected IntervalData, got {type(data).__name__}")


def identify_ls(data: IntervalData, *, input: str = "recorded") -> IdentifiedModel:
    """Least-squares fit of ``dx_i = A~ Ix_i + B~ Iu_i`` over the intervals (batched, differentiable).

    Parameters
    ----------
    data : IntervalData with batch shape ``(*batch,)`` and ``L >= n + m`` rows
    input : ``"recorded"`` (the eavesdropper: ``Iu`` only, the camouflage record is ignored) or
        ``"total"`` (the designer, who knows ``psi``: ``Iu + Ipsi``, the true model)

    Returns
    -------
    IdentifiedModel with ``A : (*batch, n, n)``, ``B : (*batch, n, m)``, ``residual``, ``cond`` and kind
    ``"ls"`` or ``"ls_total_input"``.

    Raises
    ------
    RankConditionError
        ``[Ix Iu]`` has rank below ``n + m`` (too few or too weakly exciting intervals).
    """
    _check_data(data)
    if input not in ("recorded", "total"):
        raise ParameterError(f"input: expected 'recorded' or 'total', got {input!r}")
    if input == "total":
        data = data.total_input()
    n, m, L = data.n, data.m, data.L
    for name in ("dx", "Ix", "Iu"):
        check_finite(getattr(data, name), f"data.{name}")
    Z = torch.cat([data.Ix, data.Iu], -1)                                   # (*b, L, n + m)
    if L < n + m:
        raise RankConditionError(f"identify_ls: {L} intervals for {n + m} unknowns per state (n={n}, m={m}); "
                                 f"collect at least {n + m - L} more intervals")
    s = torch.linalg.svdvals(Z.detach())
    rank = int((s > LS_RANK_RTOL * s[..., :1]).sum(-1).min())
    if rank < n + m:
        raise RankConditionError(f"identify_ls: [Ix Iu] of shape {tuple(Z.shape)} has rank {rank}, {n + m} is "
                                 f"needed; collect at least {n + m - rank} more independent intervals or use "
                                 f"a richer probe")
    theta, res = _lstsq(Z, data.dx)                                         # (*b, n+m, n)
    return IdentifiedModel(theta[..., :n, :].transpose(-1, -2), theta[..., n:, :].transpose(-1, -2), res,
                           "ls" if input == "recorded" else "ls_total_input", cond=s[..., 0] / s[..., -1])


def worst_case_model(A, B, camouflage: Optional[Callable] = None, *, eps_sc: float = 2.0,
                     t0: float = 0.0) -> IdentifiedModel:
    """The paper's worst-case attacker model (docs/theory.md, section 6): ``A~ = A + eps_sc B F(t0)``, ``B~ = B``.

    With the paper's camouflage ``F(0) = -0.3 * 1.02 I`` and ``eps_sc = 2`` this is
    ``A - 2 * 0.3 * 1.02 I``. Without camouflage the attacker is exact (``A~ = A``, kind ``"exact"``).

    Parameters
    ----------
    A : (*batch, n, n) tensor, B : (*batch, n, m) tensor, the true plant
    camouflage : callable ``F(t) -> (*batch, m, n)`` or None
    eps_sc : float, the paper's scaling factor
    t0 : float, the time at which ``F`` is frozen

    Raises
    ------
    ShapeError, NonFiniteError, ParameterError
        Mismatched shapes or batches, NaN/inf in ``A``, ``B``, ``F(t0)``, ``eps_sc`` or ``t0``.
    """
    A = as_tensor(A, "A")
    B = as_tensor(B, "B", dtype=A.dtype, device=A.device)
    check_square(A, "A")
    check_matrix(B, "B", rows=A.shape[-1])
    check_finite(A, "A", core=2)
    check_finite(B, "B", core=2)
    eps_sc = check_scalar(eps_sc, "eps_sc")
    t0 = check_scalar(t0, "t0")
    broadcast_batch([A.shape[:-2], B.shape[:-2]], ["A", "B"])
    zero = A.new_zeros(broadcast_shapes(A.shape[:-2], B.shape[:-2]))
    if camouflage is None:
        return IdentifiedModel(A, B, zero, "exact")
    F0 = camouflage(torch.tensor(float(t0), dtype=A.dtype, device=A.device))
    if not isinstance(F0, torch.Tensor) or F0.dim() < 2 or F0.shape[-2:] != (B.shape[-1], A.shape[-1]):
        raise ShapeError(f"camouflage: expected F(t) of shape (*batch, {B.shape[-1]}, {A.shape[-1]}), "
                         f"got {tuple(F0.shape) if isinstance(F0, torch.Tensor) else type(F0).__name__}")
    check_finite(F0, "camouflage(t0)", core=2)
    return IdentifiedModel(A + eps_sc * (B @ F0), B, zero, "worst_case")


class AwareIdentifier:
    """Camouflage-aware identifier with a learnable time basis (module docstring).

    Parameters
    ----------
    t0, T_window : float, exploration start and length (s); the Legendre argument is ``2 (t - t0)/T - 1``
    n_legendre : int, polynomials ``P_1 .. P_p`` (``P_0 = 1`` is excluded: not identifiable)
    n_sines : int, learnable sinusoids; initial frequencies ``pi k / T`` (``k = 1, 1, 2, 2, ...``) with
        phases ``0`` and ``pi/2`` (a sine/cosine pair per frequency)

    The default (12 sines, no polynomials) starts on the time basis of
    :class:`~arrl_torch.signals.FourierCamouflage` with ``K = 6`` (the attacker knows the family, not its
    parameters: a worst case for the designer). Measured on the consensus case: a basis that misses part
    of ``F(t)`` (for instance 3 Legendre polynomials + 6 sines against a ``K = 6`` design) does *not*
    degrade gracefully: the smooth regressors ``int g_j x`` are nearly collinear (condition ~1e8) and
    the fit turns the unexplained camouflage into an absurd ``A~`` (relative error 60-140, unstable
    eigenvalues ~+300), with a fit residual (1e-4) that tells the attacker so.
    """

    def __init__(self, t0: float, T_window: float, *, n_legendre: int = 0, n_sines: int = 12,
                 dtype=torch.float64, device=None):
        if n_legendre < 0 or n_sines < 0 or n_legendre + n_sines < 1:
            raise ParameterError(f"n_legendre={n_legendre}, n_sines={n_sines}: expected >= 0 each, >= 1 in total")
        self.t0, self.T = float(t0), float(T_window)
        self.n_legendre, self.n_sines = n_legendre, n_sines
        k = torch.arange(n_sines, dtype=dtype, device=device) // 2 + 1
        self.freq = (math.pi * k / self.T).clone().requires_grad_(True)
        self.phase = ((torch.arange(n_sines, device=device) % 2) * (math.pi / 2)).to(dtype).requires_grad_(True)

    @property
    def J(self) -> int:
        return self.n_legendre + self.n_sines

    def parameters(self) -> list:
        return [self.freq, self.phase]

    def basis(self, t: torch.Tensor) -> torch.Tensor:
        """``g_j(t)`` for ``t : (...)`` -> ``(J, ...)``."""
        s = 2 * (t - self.t0) / self.T - 1
        polys, p_prev, p = [], torch.ones_like(s), s
        for j in range(1, self.n_legendre + 1):           # Bonnet's recursion
            polys.append(p)
            p_prev, p = p, ((2 * j + 1) * s * p - j * p_prev) / (j + 1)
        tau = (t - self.t0).unsqueeze(0)
        sines = torch.sin(self.freq.reshape(-1, *[1] * t.dim()) * tau + self.phase.reshape(-1, *[1] * t.dim()))
        return torch.cat([torch.stack(polys, 0) if polys else t.new_zeros(0, *t.shape), sines], 0)

    def regressors(self, record: StageRecord, samples_per_interval: int = 1, skip: int = 0) -> torch.Tensor:
        """``int g_j x`` per interval, ``(*batch, L, J, n)``, grouped as :func:`~arrl_torch.interval_data`."""
        Ig = record.integrate(self.basis(record.t))
        S, k = Ig.shape[-3], samples_per_interval
        L = (S - skip) // k
        Ig = Ig[..., skip:skip + L * k, :, :]
        return Ig.reshape(*Ig.shape[:-3], L, k, *Ig.shape[-2:]).sum(-3)

    def fit(self, data: IntervalData, record: StageRecord, *, samples_per_interval: int = 1,
            skip: int = 0) -> IdentifiedModel:
        """Least squares for ``(A~, B~, H_1..H_J)``; differentiable in the data and in the basis.

        ``record`` is the exploration's :class:`~arrl_torch.simulate.StageRecord`
        (``simulate(..., record_stages=True).stages``); the model has kind ``"aware"``."""
        if not isinstance(record, StageRecord):
            raise TypeError(f"record: expected the exploration's StageRecord, got {type(record).__name__}")
        _check_data(data)
        n, m = data.n, data.m
        Ig = self.regressors(record, samples_per_interval, skip)
        Phi = torch.cat([data.Ix, data.Iu, Ig.flatten(-2)], -1)
        if Phi.shape[-2] < Phi.shape[-1]:
            raise ShapeError(f"data: {Phi.shape[-2]} intervals cannot determine {Phi.shape[-1]} unknowns per "
                             f"state; reduce n_legendre + n_sines (= {self.J})")
        theta, res = _lstsq(Phi, data.dx)
        Th = theta.transpose(-1, -2)
        H = Th[..., n + m:].reshape(*Th.shape[:-2], n, self.J, n).transpose(-3, -2)
        return IdentifiedModel(Th[..., :n], Th[..., n:n + m], res, "aware", H=H)

    def learn(self, data: IntervalData, record: StageRecord, *, steps: int = 30, lr: float = 0.05,
              **kw) -> list:
        """Adapt frequencies and phases by Adam on the (batch-summed) log fit residual and keep the best
        basis seen. The data are detached: the attacker learns from what it recorded. Returns the log
        residual history."""
        data = IntervalData(*[z.detach() if isinstance(z, torch.Tensor) else z for z in
                              (data.dxx, data.Ixx, data.Ixu, data.Ixpsi, data.dx, data.Ix, data.Iu,
                               data.Ipsi)], data.T)
        record = record.detach()
        opt = Adam(self.parameters(), lr=lr)
        hist, best, best_p = [], math.inf, [p.detach().clone() for p in self.parameters()]
        for k in range(steps + 1):
            opt.zero_grad()
            loss = torch.log(self.fit(data, record, **kw).residual).sum()
            val = float(loss.detach())
            hist.append(val)
            if math.isfinite(val) and val < best:
                best, best_p = val, [p.detach().clone() for p in self.parameters()]
            if k == steps or not math.isfinite(val):
                break
            loss.backward()
            opt.step()
            with torch.no_grad():
                self.freq.clamp_(min=1e-3)
        with torch.no_grad():                     # keep the best basis seen (the residual is the attacker's
            for p, b in zip(self.parameters(), best_p):   # only evidence)
                p.copy_(b)
        return hist
