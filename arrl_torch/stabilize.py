"""Learning without a stabilising initial gain: a data-only stability certificate and value iteration.

Derivation: docs/theory.md, section 11.

Policy iteration (Kleinman; the paper's Algorithms 1 and 2) needs ``A - B K0`` Hurwitz. :func:`learn`
already refuses a non-stabilising ``K0`` when it shows in the data (``StabilityError``: the first policy
evaluation is singular or not positive definite). This module adds

* :func:`data_operator`: the linear map ``P -> (A'P + PA, B'P)`` estimated from interval data alone
  (least squares of the identity ``x'Px |_{t_i}^{t_i+T} = int x'(A'P + PA)x + 2 int v'B'P x`` for the
  symmetric basis; ``v`` the total input). ``A`` and ``B`` are never formed.
* :func:`certify_stabilizing`: a data-only test of a gain ``K``: solve the Lyapunov equation
  ``(A - BK)'P + P(A - BK) = -I`` with the data operator; ``K`` stabilises iff the solution exists and is
  positive definite (Lyapunov's theorem).
* :func:`learn_value_iteration`: continuous-time value iteration (T. Bian and Z.-P. Jiang, "Value
  iteration and adaptive dynamic programming for data-driven adaptive optimal control design",
  Automatica 71, 2016, 348-360): from ``P_0 = 0`` (no stabilising gain needed),
  ``P_{k+1} = P_k + eps_k (H_k + Q - P_k B R^-1 B' P_k)`` with ``H_k = A'P_k + P_k A`` and ``B'P_k`` from
  the data. Their update is the explicit Euler step of the Riccati differential equation
  ``dP/dtau = A'P + PA + Q - P B R^-1 B'P``, ``P(0) = 0``, whose solution increases to the stabilising CARE
  solution. We take the classical RK4 step of the same equation (four data-operator evaluations per step)
  with the step ``eps_k`` at RK4's stability limit for the data-estimated Jacobian (the closed-loop
  Lyapunov operator): the stiff exciter modes of the Kundur grid (closed-loop poles near -4000) make a
  fixed Euler step either unstable or extremely small, and the quadratic term raises the stiffness as
  ``P`` grows, so no fixed step suits the whole run.
* :func:`learn_from_scratch`: value iteration until its gain is certified stabilising from the data, then
  policy iteration (:func:`~arrl_torch.learn.learn`) from that gain, which converges quadratically to the
  exact answer. This is the hybrid VI -> PI scheme Bian and Jiang suggest in their concluding remarks.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch

from ._checks import (ConvergenceError, RankConditionError, as_matrix, as_tensor, check_count,
                      check_interval_data, check_scalar, check_weights)
from .data import IntervalData
from .learn import LearnResult, learn
from .linalg import full_to_sym, sym_to_full, sym_weights
from .simulate import rk4_step
from .errors import ParameterError
from ._checks import broadcast_shapes

__all__ = ["DataOperator", "data_operator", "certify_stabilizing", "learn_value_iteration",
           "learn_from_scratch", "ValueIterationResult"]

# Singular values of [Ixx Ixv] below this fraction of the largest count as zero.
RANK_RTOL = 1e-11
# A Lyapunov solution counts as positive definite above this relative eigenvalue.
PD_RTOL = 1e-9


@dataclass
class DataOperator:
    """``P -> (A'P + PA, PB)`` estimated from data, unbatched or batched ``(*b,)``.

    Attributes
    ----------
    Gamma_H : (*b, p, p) tensor, ``vecs(A'P + PA) = Gamma_H vecs(P)`` (upper-triangle order)
    Gamma_B : (*b, n*m, p) tensor, ``(PB).flatten() = Gamma_B vecs(P)`` (row-major ``(n, m)``)
    n, m : int
    """

    Gamma_H: torch.Tensor
    Gamma_B: torch.Tensor
    n: int
    m: int

    def H(self, P: torch.Tensor) -> torch.Tensor:
        """``A'P + PA`` for symmetric ``P : (*b, n, n)``."""
        return sym_to_full((self.Gamma_H @ full_to_sym(P).unsqueeze(-1)).squeeze(-1), self.n)

    def PB(self, P: torch.Tensor) -> torch.Tensor:
        """``P B : (*b, n, m)``."""
        return (self.Gamma_B @ full_to_sym(P).unsqueeze(-1)).squeeze(-1).reshape(*P.shape[:-2], self.n, self.m)

    def lyapunov_matrix(self, K: torch.Tensor) -> torch.Tensor:
        """Matrix ``(*b, p, p)`` of ``P -> (A-BK)'P + P(A-BK)`` on ``vecs(P)``."""
        n, p = self.n, self.Gamma_H.shape[-1]
        batch = broadcast_shapes(self.Gamma_H.shape[:-2], K.shape[:-2])
        # (A-BK)'E + E(A-BK) = H(E) - K'B'E - EBK; column k = vecs of that for E_k.
        GH = self.Gamma_H.expand(*batch, p, p)
        GB = self.Gamma_B.expand(*batch, *self.Gamma_B.shape[-2:])
        EB = (GB.transpose(-1, -2)).reshape(*batch, p, n, self.m)            # E_k B for every k
        Kb = K.expand(*batch, *K.shape[-2:]).unsqueeze(-3)
        M = EB @ Kb                                                          # (*b, p, n, n)
        sym = M + M.transpose(-1, -2)
        return GH - full_to_sym(sym).transpose(-1, -2)


def data_operator(data: IntervalData) -> DataOperator:
    """Estimate the operator ``P -> (A'P + PA, PB)`` from interval data (noise-free: exact).

    For ``x'Px = (w * vecs(P)) . q(x)`` (``w`` the symmetric weights ``2 - delta_ab``) the identity reads
    ``dxx (w * vecs P) = Ixx (w * vecs H) + 2 Ixv.flatten() . (PB).flatten()``; with ``G`` the least-squares
    solution of ``[Ixx, Ixv] G = dxx`` (the product rule, :mod:`arrl_torch.robust`), ``w * vecs H = G_top (w * vecs P)``
    and ``2 (PB).flatten() = G_bottom (w * vecs P)``.

    Parameters
    ----------
    data : IntervalData, batch ``(*b,)``; the learner's total input ``u + psi`` is used

    Raises
    ------
    RankConditionError if ``[Ixx Ixv]`` has rank below ``n(n+1)/2 + nm``.
    """
    check_interval_data(data)
    d = data.total_input()
    n, m = d.n, d.m
    p = n * (n + 1) // 2
    X = torch.cat([d.Ixx, d.Ixu.flatten(-2)], -1)
    sc = X.abs().amax(-2, keepdim=True).clamp_min(1e-300)
    s = torch.linalg.svdvals((X / sc).detach())
    rank = int((s > RANK_RTOL * s[..., :1]).sum(-1).min())
    if rank < p + n * m:
        raise RankConditionError(f"data: [Ixx Ixv] of shape {tuple(X.shape)} has rank {rank}, {p + n * m} needed; "
                                 f"collect at least {p + n * m - rank} more independent intervals")
    # (Householder QR, "gels": X has full column rank here. The CPU default "gelsy", QR with column pivoting, gave
    # results differing at the rounding level from call to call on the same input.)
    G = torch.linalg.lstsq(X / sc, d.dxx, driver="gels").solution / sc.transpose(-1, -2)     # (*b, p + nm, p)
    w = sym_weights(n, dtype=X.dtype, device=X.device)
    # dxx = X G  =>  dxx (w*sP) = X (G (w*sP)); matching the coefficients of X (full column rank):
    #   w*sH = G_top (w*sP),  2 PB.flatten() = G_bot (w*sP).
    Gtop, Gbot = G[..., :p, :], G[..., p:, :]
    Gamma_H = Gtop * w.unsqueeze(-2) / w.unsqueeze(-1)
    Gamma_B = 0.5 * Gbot * w.unsqueeze(-2)
    return DataOperator(Gamma_H=Gamma_H, Gamma_B=Gamma_B, n=n, m=m)


def certify_stabilizing(data_or_op, K) -> tuple[torch.Tensor, torch.Tensor]:
    """Data-only test of ``A - B K`` Hurwitz.

    Parameters
    ----------
    data_or_op : IntervalData or DataOperator
    K : (*b, m, n) tensor

    Returns
    -------
    stable : (*b,) bool tensor
    margin : (*b,) tensor, smallest eigenvalue of the solution of ``(A-BK)'P + P(A-BK) = -I`` divided by its
        largest absolute eigenvalue (positive iff stabilising; ``-inf`` when the equation is singular)
    """
    op = data_or_op if isinstance(data_or_op, DataOperator) else data_operator(data_or_op)
    K = as_matrix(K, "K", op.m, op.n, dtype=op.Gamma_H.dtype, device=op.Gamma_H.device)
    L = op.lyapunov_matrix(K)
    rhs = -full_to_sym(torch.eye(op.n, dtype=L.dtype, device=L.device)).expand(*L.shape[:-1])
    sol, info = torch.linalg.solve_ex(L, rhs.unsqueeze(-1))
    P = sym_to_full(sol.squeeze(-1), op.n)
    ev = torch.linalg.eigvalsh(0.5 * (P + P.transpose(-1, -2)))
    margin = ev[..., 0] / ev.abs().amax(-1).clamp_min(1e-300)
    margin = torch.where((info == 0) & torch.isfinite(margin), margin, torch.full_like(margin, -float("inf")))
    return margin > PD_RTOL, margin


@dataclass
class ValueIterationResult:
    """Outcome of :func:`learn_value_iteration`.

    Attributes
    ----------
    K : (*b, m, n) tensor, ``R^-1 B' P``
    P : (*b, n, n) tensor
    iterations : int
    tau : float, Riccati time reached (sum of the step sizes)
    residual : (*b,) tensor, ``||H + Q - PBR^-1B'P||_F / ||Q||_F`` at the end
    stabilizing : (*b,) bool tensor, data-certified at the end
    converged : bool
    """

    K: torch.Tensor
    P: torch.Tensor
    iterations: int
    tau: float
    residual: torch.Tensor
    stabilizing: torch.Tensor
    converged: bool


def _riccati(op: DataOperator, P, Q, Rinv):
    PB = op.PB(P)
    return op.H(P) + Q - PB @ Rinv @ PB.transpose(-1, -2)


def _rk4(op, P, eps, Q, Rinv):
    """One RK4 step of the (autonomous) Riccati flow, symmetrised."""
    P = rk4_step(lambda _, P: _riccati(op, P, Q, Rinv), 0.0, P, eps)
    return 0.5 * (P + P.transpose(-1, -2))


def _rho(op, P, Rinv) -> float:
    K = Rinv @ op.PB(P).transpose(-1, -2)
    return float(torch.linalg.eigvals(op.lyapunov_matrix(K)).abs().max())


def learn_value_iteration(data, Q, R, P0=None, *, safety: float = 1.0, max_iter: int = 200000,
                          tol: float = 1e-9, stop_when_stabilizing: bool = False, check_every: int = 10
                          ) -> ValueIterationResult:
    """Continuous-time value iteration from data (Bian & Jiang 2016), RK4 steps on the Riccati ODE.

    Parameters
    ----------
    data : IntervalData or DataOperator, batch ``(*b,)``
    Q : (n, n) tensor, R : (m, m) tensor
    P0 : (*b, n, n) tensor, optional, initial value (default 0; any ``P0 >= 0`` works)
    safety : float
        Step ``eps_k = safety * 2.5 / rho``, ``rho`` the spectral radius of the data-estimated closed-loop
        Lyapunov operator ``P -> (A - BK)'P + P(A - BK)`` (the Jacobian of the Riccati right-hand side);
        RK4 is stable for ``|eps lambda| < ~2.8``. ``rho`` is re-estimated every ``check_every`` steps, at
        ``P`` and at the predicted next ``P`` (the quadratic term can raise it by orders of magnitude within
        one step), and the step may at most double between checks.
    max_iter : int, maximum number of steps
    tol : float, stop when the relative Riccati residual ``||H + Q - PBR^-1B'P||_F / ||Q||_F < tol``
    stop_when_stabilizing : bool, stop as soon as the gain is certified stabilising (for a PI hand-over)
    check_every : int, steps between step-size, residual and stability checks

    Returns
    -------
    ValueIterationResult

    Raises
    ------
    ConvergenceError if ``P`` stops being finite.
    NonFiniteError, ShapeError, WeightError, ParameterError
        NaN/inf in the data, ``Q``, ``R`` or ``P0`` (refused before any SVD/eigenvalue routine, naming the
        field and batch index), non-integer ``max_iter``/``check_every``, ``safety`` outside (0, 1].
    """
    op = data if isinstance(data, DataOperator) else data_operator(data)
    dtype, device = op.Gamma_H.dtype, op.Gamma_H.device
    n, m = op.n, op.m
    Q = as_tensor(Q, "Q", dtype=dtype, device=device)
    R = as_tensor(R, "R", dtype=dtype, device=device)
    check_weights(Q, R, n, m)
    safety = check_scalar(safety, "safety")
    if not (0 < safety <= 1):
        raise ParameterError(f"safety: expected a float in (0, 1], got {safety!r}")
    max_iter, check_every = check_count(max_iter, "max_iter"), check_count(check_every, "check_every")
    tol = check_scalar(tol, "tol", positive=True)
    if P0 is not None:
        P0 = as_matrix(P0, "P0", n, n, dtype=dtype, device=device)
    Rinv = torch.linalg.inv(R)
    batch = op.Gamma_H.shape[:-2]
    P = torch.zeros(*batch, n, n, dtype=dtype, device=device) if P0 is None else \
        as_tensor(P0, "P0", dtype=dtype, device=device).expand(*batch, n, n).clone()
    qn = torch.linalg.matrix_norm(Q).clamp_min(1e-300)
    tau, it, converged, eps = 0.0, 0, False, float("inf")
    for it in range(1, max_iter + 1):
        if (it - 1) % check_every == 0:
            f0 = _riccati(op, P, Q, Rinv)
            res = torch.linalg.matrix_norm(f0) / qn
            if float(res.max()) < tol:
                converged = True
                break
            if stop_when_stabilizing and it > 1:
                stable, _ = certify_stabilizing(op, Rinv @ op.PB(P).transpose(-1, -2))
                if bool(stable.all()):
                    break
            eps = min(2 * eps, safety * 2.5 / max(_rho(op, P, Rinv), 1e-12))
            for _ in range(8):
                e_next = safety * 2.5 / max(_rho(op, P + eps * check_every * f0, Rinv), 1e-12)
                if e_next >= eps:
                    break
                eps = e_next
        P = _rk4(op, P, eps, Q, Rinv)
        tau += eps
        if not bool(torch.isfinite(P).all()):
            raise ConvergenceError(f"value iteration diverged at step {it} (tau={tau:.3g}, eps={eps:.3g}); "
                                   f"lower safety (now {safety})")
    K = Rinv @ op.PB(P).transpose(-1, -2)
    stable, _ = certify_stabilizing(op, K)
    res = torch.linalg.matrix_norm(_riccati(op, P, Q, Rinv)) / qn
    return ValueIterationResult(K=K, P=P, iterations=it, tau=tau, residual=res, stabilizing=stable,
                                converged=converged)


def learn_from_scratch(data: IntervalData, Q, R, *, algorithm: str = "reduced", vi_kwargs: Optional[dict] = None,
                       **learn_kwargs) -> tuple[LearnResult, ValueIterationResult]:
    """No stabilising gain: value iteration until the gain is certified stabilising, then policy iteration.

    Parameters
    ----------
    data : IntervalData, batch ``(*b,)``
    Q, R : weights
    algorithm : passed to :func:`~arrl_torch.learn.learn`
    vi_kwargs : dict, passed to :func:`learn_value_iteration`
    learn_kwargs : passed to :func:`~arrl_torch.learn.learn`

    Returns
    -------
    (LearnResult of the policy iteration, ValueIterationResult of the start-up)
    """
    vi = learn_value_iteration(data, Q, R, stop_when_stabilizing=True, **(vi_kwargs or {}))
    if not bool(vi.stabilizing.all()):
        raise ConvergenceError(f"value iteration did not reach a data-certified stabilising gain in "
                               f"{vi.iterations} steps (tau={vi.tau:.3g}); raise max_iter")
    return learn(data, Q, R, vi.K, algorithm=algorithm, **learn_kwargs), vi
