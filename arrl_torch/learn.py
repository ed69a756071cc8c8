"""Data-driven policy iteration: Algorithm 1, Algorithm 2 (ARRL) and the reduced ARRL.

Each iteration solves the interval identity (paper eq. (3) / (main eqn); docs/theory.md, section 2)

    x'P_k x |_{t_i}^{t_i+T} - 2 int (K_k x + u)' R K_{k+1} x - 2 int psi' (B'P_k) x = - int x' Q_k x

row by row in least squares, ``Q_k = Q + K_k' R K_k``. Written with the data blocks of
:mod:`arrl_torch.data` (``X_i = int x x'``, ``U_i = int x u'``, ``Psi_i = int x psi'``), row ``i`` is

    <P, dX_i> - 2 <K_{k+1}, R K_k X_i + R U_i'> - 2 <B'P_k, Psi_i'> = -<Q_k, X_i>

with ``<M, N> = trace(M'N)``: the Kronecker products of the paper are applied by contraction, never formed.

Factored solver
---------------
Every column of ``Theta_k`` and the right-hand side are fixed linear maps of the fixed data
``D = [dxx, Ixx, Ixu, Ixpsi]`` (``L x d``): ``Theta_k = D S(K_k)``, ``Phi_k = D s(K_k)``. One QR
``D = Q_D R_D`` at the start turns every iteration into the ``d x q`` problem
``min || R_D (S(K_k) theta - s(K_k)) ||`` (same solution, same residual norm), so an iteration costs
nothing in proportion to ``L``. The columns that do not change with ``k`` (``P`` and, in Algorithm 2,
``B'P``) are projected out once; each iteration then solves only for ``K_{k+1}`` (``nm`` unknowns) and
back-substitutes.

Algorithms
----------
``"alg1"``   : Algorithm 1; uses ``Ixu`` only (ignores any camouflage record).
``"alg2"``   : Algorithm 2 exactly as in the paper, ``vec(B'P_k)`` as extra unknowns. With
               ``F(t) = c(t) I`` only the antisymmetric part of ``B'P_k`` is not identifiable
               (docs/theory.md, section 3); ``P_k`` and ``K_{k+1}`` are still unique and are returned, ``B'P_k`` is the
               minimum-norm solution.
``"reduced"``: the reduced ARRL: Algorithm 1 on the total input ``u + psi`` (the learner's own record),
               ``n(n+1)/2 + nm`` unknowns. Recommended (fewer unknowns, differentiable in every case).
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch
from scipy.linalg.blas import dnrm2 as _dnrm2
from scipy.linalg.lapack import dpotrf as _dpotrf

from ._checks import (RankConditionError, ShapeError, StabilityError, as_matrix, as_tensor, check_count,
                      check_interval_data, check_weights, required_intervals_message)
from .data import IntervalData
from .linalg import _full_index, _sym_gather, _sym_weights_cached, sym_to_full, sym_weights, vec
from .errors import AccuracyWarning, ConditioningError, ConditioningWarning, ParameterError
from ._checks import DEFINITENESS_RTOL, SYMMETRY_RTOL, _DATA_CORE, broadcast_shapes, check_scalar
from . import _single

__all__ = ["LearnResult", "learn", "model_stability", "learn_alg1", "learn_alg2", "learn_arrl", "learn_unfactored", "ALGORITHMS"]

ALGORITHMS = ("alg1", "alg2", "reduced")

# P_k must be positive definite while K_k stabilises (Kleinman); below this relative eigenvalue it is not.
PD_RTOL = 1e-9
# From this many matrices P_k in a batch on, their definiteness test is first tried by Cholesky (_pd_certain).
PD_CHOL_MIN = 256
# Stop as converged when the relative change of P_k is below STALL_TOL and no longer shrinking by more
# than STALL_RATIO per iteration (rounding floor of an ill-conditioned Theta_k).
STALL_TOL = 1e-7
STALL_RATIO = 0.5


def _stopping(delta: float, delta_prev: float, tol: float) -> tuple:
    """The iteration's stopping rule from ``delta_k`` (the largest relative change of ``P_k``) and ``delta_{k-1}``:
    ``(stop, threshold)``. Stop when converged (``delta_k < tol``), or stalled at the data's precision floor
    (``delta_k < STALL_TOL`` and no longer shrinking by ``STALL_RATIO``: Newton's quadratic decrease has stopped,
    the iterates only wander by the rounding error amplified by cond(Theta)), or when the next change is bounded
    below ``tol``: with the observed contraction ``theta = delta_k / delta_{k-1}`` the distance to the limit is at
    most ``theta / (1 - theta) delta_k`` (docs/theory.md, section 5). ``threshold``: the relative change below
    which one batch element counts as converged (``tol``, or ``STALL_TOL`` once ``delta_k`` has stalled). A NaN
    ``delta`` makes every comparison false, as for inf."""
    stalled = delta > STALL_RATIO * delta_prev
    theta = delta / delta_prev if 0 < delta_prev < math.inf else math.nan
    stop = delta < tol or (delta < STALL_TOL and (stalled or (theta < 1 and theta / (1 - theta) * delta < tol)))
    return stop, max(tol, STALL_TOL if stalled else tol)
# Singular values below this fraction of the largest count as zero when ranking a data block: a few
# hundred units of double rounding (an ill-conditioned but regular matrix has cond up to ~1e13).
RANK_RTOL = 1e-13
# A singular iteration matrix with the fitted A - B K0 on the imaginary axis to within this fraction of its
# spectral radius is a marginal K0 (StabilityError); a wider margin leaves the question undecided.
MARGINAL_RTOL = 1e-6
# Warn (ConditioningWarning) when the iteration matrix at K0 has a condition number above this.
COND_WARN = 1e10
# Default tolerance of the estimated relative K error above which learn warns (AccuracyWarning).
ACCURACY_TOL = 1e-6
# Safety factor of the K error estimate (first-order propagation of the data error, see learn).
ERROR_SAFETY = 10.0
# First-order K error estimate from the existing factor (_Factored.first_order_error) instead of a second
# factorisation of perturbed data (the same first-order quantity; the re-factored one remains for the
# differentiable path and a rank-deficient camouflage block).
_FIRST_ORDER = True
# The per-iteration least squares use the normal equations (batched Cholesky, one refinement step) when the
# iteration matrix at K0 has a condition number below this (cond^2 eps < 1e-4) and the refinement's correction
# is below NORMAL_ACCEPT relative to the solution; otherwise, and on the differentiable path, Householder QR.
NORMAL_COND = 6e5
NORMAL_ACCEPT = 1e-8
# ... and when there are at least this many problems in the batch (for fewer, one LAPACK gels call is faster).
NORMAL_MIN_BATCH = 16
# A batch whose data matrices D exceed twice this many bytes is solved in chunks of about this size (_Chunked;
# at least NORMAL_MIN_BATCH problems each), so that a chunk's temporaries stay in the cache.
CHUNK_BYTES = 4 * 2 ** 20
CHUNKING = True          # False: never chunk (the unchunked reference of tests and benchmarks)
CHUNK_MAJOR = True       # False: a chunked batch iterates batch-wide, every chunk once per iteration (reference)
CHUNK_HORIZON = None     # the chunk-major loop's first horizon: None, the first chunk's own stop; an int (tests)
# Relative accuracy assumed for data that carry no error estimate (rounding of the integrals).
DATA_EPS = 1e-15
# One unbatched float64 CPU problem of Algorithm 1 or the reduced ARRL outside autograd is solved through LAPACK
# directly (arrl_torch._single) when it is regular; False: always the general (torch) path.
SINGLE = True


@dataclass
class LearnResult:
    """Result of a data-driven policy iteration.

    Attributes
    ----------
    K : (*batch, m, n) tensor, learned gain (``u = -K x``)
    P : (*batch, n, n) tensor, the last policy evaluation ``P_{k}`` (with ``K = R^-1 B' P``)
    BtP : (*batch, m, n) tensor or None, Algorithm 2's estimate of ``B' P_k``
    K_history : (*batch, k+1, m, n) tensor, ``K_0 ... K_k`` (detached)
    P_history : (*batch, k, n, n) tensor, ``P_0 ... P_{k-1}`` (detached)
    iterations : int
    converged : bool
    residual : (*batch,) tensor, relative least-squares residual of the last iteration
    rank : int, rank of the iteration matrix (for ``P, K``, after the camouflage columns are
        projected out), minimum over the batch
    required_rank : int
    cond : float, its condition number (largest over the batch)
    algorithm : str
    K_error_estimate : (*batch,) tensor, estimated relative Frobenius error ``||K - K*||_F / ||K*||_F``
        (first-order propagation of the data error through the fixed point, see :func:`learn`)
    ok : (*batch,) bool tensor, per element: converged, finite, every ``P_k`` positive semi-definite
        and the error estimate below ``accuracy_tol``
    element_converged : (*batch,) bool tensor, per element convergence of the iteration
    stability : dict or None, the data-driven model test of ``K0`` (``status`` (*batch,): +1 stabilising,
        -1 not, 0 undecided; ``abscissa`` and ``margin`` of the fitted ``A - B K0``), when it was run
    """

    K: torch.Tensor
    P: torch.Tensor
    BtP: Optional[torch.Tensor]
    K_history: torch.Tensor
    P_history: torch.Tensor
    iterations: int
    converged: bool
    residual: torch.Tensor
    rank: int
    required_rank: int
    cond: float
    algorithm: str
    K_error_estimate: Optional[torch.Tensor] = None
    ok: Optional[torch.Tensor] = None
    element_converged: Optional[torch.Tensor] = None
    stability: Optional[dict] = None


class _Factored:
    """The fixed part of the problem, factored once.

    Columns of ``D`` are ordered ``[fixed | Ixx | Ixu]`` with the fixed block ``[dxx (P)]`` or, for
    Algorithm 2, ``[dxx (P), Ixpsi (B'P)]`` first. In ``R_D`` (upper triangular) the fixed columns then live
    in the first ``f`` rows only, so projecting them out is taking rows ``f:``: the per-iteration problem
    for ``K_{k+1}`` has ``d - f`` rows and ``nm`` columns, and ``P`` (and ``B'P``) follow by one
    triangular solve. When the fixed block is rank deficient (Algorithm 2 with ``F = c(t) I``) its
    null directions are found once by an SVD of the ``f x f`` leading block.
    """

    def __init__(self, data: IntervalData, R: torch.Tensor, algorithm: str, batch=None,
                 rank_rtol: float = RANK_RTOL):
        n, m = data.n, data.m
        self.rank_rtol = rank_rtol
        p, nm = n * (n + 1) // 2, n * m
        self.n, self.m, self.p = n, m, p
        reduced_u = algorithm == "reduced" and data.Ixpsi is not None
        w = _sym_weights_cached(n, data.Ixx.dtype, data.Ixx.device)
        self.use_psi = algorithm == "alg2"
        self.f = f = p + (nm if self.use_psi else 0)
        self.L, self.d = L, d = data.L, 2 * p + nm + (nm if self.use_psi else 0)
        # (fewer rows than columns: D is padded with zero rows; the rank check reports the shortfall)
        self.rows = max(L, d)
        U = data.Ixu + data.Ixpsi if reduced_u else data.Ixu
        fixed = [data.dxx * w] + ([data.Ixpsi.flatten(-2)] if self.use_psi else [])
        D = torch.cat(fixed + [data.Ixx, U.flatten(-2)], -1)
        if L < d:
            D = torch.cat([D, D.new_zeros(*D.shape[:-2], d - L, d)], -2)
        # mode="r" skips forming Q but has no backward; only the differentiable path needs "reduced".
        mode = "reduced" if (torch.is_grad_enabled() and D.requires_grad) else "r"
        if mode == "r":
            # D = [fixed | Ixx | Ixu] (row-major, a cat) copied once to column-major, which geqrf then
            # factors in place (no copy of its own): Householder form, R_D is its upper triangle and Q_D' can be
            # applied to a vector later. D is not kept: the error estimate needs only its squares, which overwrite
            # the row-major copy. (Writing the blocks into the column-major buffer directly, strided, is slower.)
            Dt = D.mT.contiguous()                                                       # (*b, d, rows)
            self.D2 = D.square_()                                                        # (*b, rows, d)
            tau = Dt.new_empty(*Dt.shape[:-2], d)
            hh, tau = torch.geqrf(Dt.mT, out=(Dt.mT, tau))
            # (geqrf's output is column-major: the lower triangle of its row-major transpose, transposed back, is
            # a pass in storage order; triu, or a select with a mask, on it is about two and 1.7 times slower)
            RD = hh[..., :d, :].mT.tril().mT                                       # (*b, d, d), column-major
            self.householder = (hh, tau)
        else:
            RD = torch.linalg.qr(D, mode=mode)[1]
            self.householder = None
            self.D2 = None                       # (the first-order error estimate needs the Householder form)
        if batch is not None:
            RD = RD.expand(*broadcast_shapes(RD.shape[:-2], batch), d, d)
        self.RD = RD
        batch = RD.shape[:-2]
        # W_i = sym_to_full(R_D[i, f:f + p]) for every row i, gathered as whole rows of the transposed block, in
        # two parts: rows f: (the K-problem, formed every iteration) and rows :f (the back-substitution and the
        # rank check), each contiguous so that an iteration reads only the part it needs. Both are kept negated
        # (-W), so that the right-hand side -vec(Q_k)' W is one product.
        fi = _full_index(n, RD.device).reshape(-1)
        Wt = torch.index_select(RD[..., :f, f:f + p].transpose(-1, -2).contiguous(), -2, fi).neg_()   # (n^2, f)
        Wb = torch.index_select(RD[..., f:, f:f + p].transpose(-1, -2).contiguous(), -2, fi).neg_()   # (n^2, d-f)
        # The iteration matrix is built column-major: its transpose (nm x rows, rows (c, d')) is one wide product
        # (R K_k) [c, e] Wm [e, (d', i)] plus a constant, with no transposition of the result.
        self.Wt, self.Wb = Wt, Wb
        self.Wm_t, self.Wm_b = Wt.reshape(*batch, n, n * f), Wb.reshape(*batch, n, n * (d - f))  # -[e, (d', i)]
        RDu = RD[..., :, f + p:].reshape(*batch, d, n, m)
        self.R = R
        # Coefficient of K_{k+1}[c, d'] from int u'RK x: -2 (R U_i')[c, d'].
        # (one product with a permuted copy of the small R_D block; einsum would permute the larger result)
        Re = R.expand(*batch, m, m)
        perm = (*range(len(batch)), -1, -2, -3)
        self.C_Ut = -2 * (Re @ RDu[..., :f, :, :].permute(*perm).reshape(*batch, m, n * f))
        self.C_Ub = -2 * (Re @ RDu[..., f:, :, :].permute(*perm).reshape(*batch, m, n * (d - f)))
        # Back-substitution (docs/theory.md, section 5): with w the solution's coefficients on the Ixx, Ixu columns
        # of D, the top rows of R_D w vanish for R_F theta_F = -R_D[:f, f:] w
        # = r_top + 2 W_top' vec(K_{k+1}' R K_k) + 2 R_D[:f, Ixu] vec(K_{k+1}' R) (W_top's columns of the pairs
        # (a, b) and (b, a) are equal, so a matrix and its transpose give the same product).
        self.RDu_t = RD[..., :f, f + p:]                                                   # (*b, f, nm), a view
        self.RF = RD[..., :f, :f]
        # Column-major copy for the per-iteration triangular solve (LAPACK's layout: no copy per call).
        self.RFc = self.RF.transpose(-1, -2).contiguous().transpose(-1, -2)
        # Rank of the fixed block: decided lazily (_fixed_rank), or by rank_check's condition estimate of the
        # iteration matrix, which bounds the fixed block's (its columns are a subset).
        self._rank_F = None
        # Set by rank_check when the iteration matrix is well enough conditioned for the normal equations.
        self.normal_ok = False

    @property
    def rank_F(self) -> int:
        if self._rank_F is None:
            self._fixed_rank()
        return self._rank_F

    @property
    def full_rank_F(self) -> bool:
        return self.rank_F == self.f

    def _set_rank_F(self, rank: int):
        self._rank_F = rank
        if rank < self.f:
            Uf, sf, Vhf = torch.linalg.svd(self.RF, full_matrices=False)
            mask = (sf > self.rank_rtol * sf[..., :1]).to(sf.dtype)
            self.U0 = Uf * (1 - mask).unsqueeze(-2)       # null directions of the fixed block (zero columns else)
            self.Finv = Vhf.transpose(-1, -2) @ torch.diag_embed(mask / torch.where(mask > 0, sf, 1.0)) \
                @ Uf.transpose(-1, -2)

    def _fixed_rank(self):
        """Rank of the fixed block ``R_F`` (minimum over the batch): a condition estimate of the triangular
        factor, and its singular values only when the estimate is within a factor 1000 of the threshold."""
        RF = self.RF.detach()
        if bool((_cond_estimate(RF) * self.rank_rtol < 1e-3).all()):
            self._set_rank_F(self.f)
            return
        s = torch.linalg.svdvals(RF)
        self._set_rank_F(int((s > self.rank_rtol * s[..., :1]).sum(-1).min()))

    def detached(self) -> "_Factored":
        new = object.__new__(_Factored)
        for k, v in self.__dict__.items():
            if k not in ("_last", "_lastb", "_full_w", "_flat", "_bsub"):      # (caches: rebuilt from the detached parts)
                setattr(new, k, v.detach() if isinstance(v, torch.Tensor) else v)
        return new

    def matrices(self, K: torch.Tensor, Q: torch.Tensor):
        """K-columns ``(*b, d, nm)`` and right-hand side ``(*b, d)`` of the iteration at ``K_k = K``."""
        entry = self._entry(K, Q)
        return entry[2], entry[3]

    def _entry(self, K: torch.Tensor, Q: torch.Tensor):
        """``(key, (K, Q), A, r, store)`` for the iteration at ``K_k = K``; ``store`` (a dict) keeps the
        factorisation of the K-problem at this ``K`` (outside autograd), so that the rank check, the first
        iteration, the last iteration and the error estimate factor each matrix once."""
        # The last iteration, the residual and the error estimate all use the matrices at the same K: the
        # last pair is kept (outside autograd only; keyed by the storage, layout and version of K and Q, which the
        # cache keeps alive, so a detached view of the same K hits).
        key = _cache_key(K, Q)
        cache = self.__dict__.get("_last")
        if cache is not None and key is not None and cache[0] == key:
            return cache
        A, r = self._matrices(K, Q)
        entry = (key, (K, Q), A, r, {})
        if not (torch.is_grad_enabled() and (A.requires_grad or r.requires_grad)):
            self._last = entry
        return entry

    def _full(self):
        """``(-Wm, -Wr, C_U)`` over all ``d`` rows (assembled once from the two parts, on first use: the rank check
        of Algorithm 2, a rank-deficient fixed block, :meth:`matrices`)."""
        full = self.__dict__.get("_full_w")
        if full is None:
            n, f, d = self.n, self.f, self.d
            batch = self.Wt.shape[:-2]
            Wr = torch.cat([self.Wt, self.Wb], -1)                                          # (*b, n^2, d)
            C_U = torch.cat([self.C_Ut.reshape(*self.C_Ut.shape[:-1], n, f),
                             self.C_Ub.reshape(*self.C_Ub.shape[:-1], n, d - f)], -1)
            full = (Wr.reshape(*batch, n, n * d), Wr, C_U.reshape(*C_U.shape[:-2], n * d))
            self._full_w = full
        return full

    @staticmethod
    def _kcols(RK, C, Wm, m, n, rows, transposed=False):
        """K-columns ``(*b, rows, nm)`` (column-major view): ``A' = C - 2 (R K_k) W = C + 2 (R K_k) Wm`` with the
        negated ``Wm = -W``, one fused product-and-add (with ``transposed``, ``A'`` itself, ``(*b, nm, rows)``)."""
        wb = Wm.shape[:-2]
        if RK.shape[:-2] in (wb, ()) and C.shape[:-2] == wb:      # (torch.broadcast_shapes is slow)
            At = torch.baddbmm(C.reshape(-1, m, n * rows), RK.expand(*wb, m, n).reshape(-1, m, n),
                               Wm.reshape(-1, n, n * rows), alpha=2).reshape(*wb, m, n * rows)
        else:
            At = C + 2 * (RK @ Wm)
        At = At.reshape(*At.shape[:-2], m * n, rows)
        return At if transposed else At.transpose(-1, -2)

    def _matrices(self, K: torch.Tensor, Q: torch.Tensor):
        n, m, d = self.n, self.m, self.d
        Wm, Wr, C_U = self._full()                                                        # (negated W)
        RK = self.R @ K
        # Coefficient of K_{k+1}[c, d'] from int x'K_k'RK_{k+1}x: -2 (R K_k X_i)[c, d'], for all rows at once.
        A = self._kcols(RK, C_U, Wm, m, n, d)
        Qk = Q + K.transpose(-1, -2) @ RK
        r = (Qk.reshape(*Qk.shape[:-2], 1, n * n) @ Wr).squeeze(-2)
        return A, r

    def _bentry(self, K: torch.Tensor, Q: torch.Tensor):
        """``(key, (K, Q), A_bot, r_bot, store, R K, None, [r_bot, r_top])``: the K-problem alone (rows ``f:``)
        at ``K_k = K`` and the top rows' right-hand side, kept like :meth:`_entry` (the last one, outside autograd)
        with the factorisation of ``A_bot`` in ``store``."""
        entry = self._bentry_raw(K, Q)
        if entry[2] is None:
            # An unbatched entry (_bentry_flat): its views of the buffer, made on first use outside _step_flat.
            n, m, f, d = self.n, self.m, self.f, self.d
            nm, db, buf = n * m, d - f, entry[4]["buf"]
            entry[2] = buf.as_strided((db, nm), (1, db))
            entry[3] = buf.as_strided((db,), (1,), nm * db)
            entry[7] = buf.as_strided((d,), (1,), nm * db)
        return entry

    def _bentry_raw(self, K: torch.Tensor, Q: torch.Tensor):
        key = _cache_key(K, Q)
        cache = self.__dict__.get("_lastb")
        if cache is not None and key is not None and cache[0] == key:
            return cache
        if K.dim() == 2 and Q.dim() == 2 and self.RD.dim() == 2 and not (
                K.requires_grad or Q.requires_grad or self.RD.requires_grad or self.R.requires_grad):
            entry = self._bentry_flat(K, Q, key)
            self._lastb = entry
            return entry
        n, m, db = self.n, self.m, self.d - self.f
        RK = self.R @ K
        At = self._kcols(RK, self.C_Ub, self.Wm_b, m, n, db, transposed=True)            # (*b, nm, d - f)
        if Q.dim() == 2 and RK.dim() == 2:
            Qk = torch.addmm(Q, K.transpose(-1, -2), RK)
        elif RK.dim() == 3 and K.shape == RK.shape and Q.shape[-3:] in (RK.shape, RK.shape[-2:]):
            Qk = torch.baddbmm(Q, K.transpose(-1, -2), RK)               # (the same sums as Q + K'RK)
        else:
            Qk = Q + K.transpose(-1, -2) @ RK
        qf = Qk.reshape(*Qk.shape[:-2], 1, n * n)
        r_bot = qf @ self.Wb                                                              # -vec(Q_k)' W_bot
        # [A_bot, r_bot] column-major: its Householder QR gives Q'r_bot in its last column (no separate ormqr).
        aug = torch.cat([At, r_bot.expand(*At.shape[:-2], 1, db)], -2).transpose(-1, -2)
        rq = torch.cat([r_bot, qf @ self.Wt], -1).squeeze(-2)                             # [r_bot, r_top]
        entry = (key, (K, Q), aug[..., :m * n], rq[..., :db], {"aug": aug}, RK, None, rq)
        if not (torch.is_grad_enabled() and aug.requires_grad):
            self._lastb = entry
        return entry

    def _flat_parts(self):
        """Constants of the unbatched no-grad path (:meth:`_bentry_flat`, :meth:`_step_flat`), built once on first
        use from ``R_D`` and ``R``: ``-W_top'`` (a view); ``G2 = 2 R_D[:f, Ixu] (I (x) R')``
        ``(f, nm)``, which takes the term ``2 R_D[:f, Ixu] vec(K_{k+1}' R)`` of the back-substitution to
        ``G2 vec(K_{k+1})`` (``R`` is fixed); the gather of ``P`` from ``theta`` as an ``(n, n)`` index."""
        parts = self.__dict__.get("_flat")
        if parts is None:
            n, m, f = self.n, self.m, self.f
            # (no copy of [W_bot | W_top] for one product: a step reads every constant once, and at this size they
            # come from memory after other work, so a second copy of W costs more than the call it saves)
            G2 = (self.RDu_t.reshape(f, n, m) @ self.R.transpose(-1, -2)).transpose(-1, -2).reshape(f, m * n)
            parts = (self.Wt.transpose(-1, -2), 2 * G2, _full_index(n, self.RD.device).reshape(n, n))
            self._flat = parts
        return parts

    def _bentry_flat(self, K: torch.Tensor, Q: torch.Tensor, key):
        """:meth:`_bentry` for one unbatched problem outside autograd: ``[A_bot', r_bot, r_top]`` written into one
        buffer (``A_bot'`` row-major, so ``[A_bot, r_bot]`` is its column-major transposed view), no cat."""
        n, m, f, d = self.n, self.m, self.f, self.d
        nm, db = n * m, d - f
        buf = torch.empty(nm * db + d, dtype=self.RD.dtype, device=self.RD.device)
        RK = torch.mm(self.R, K)
        torch.addmm(self.C_Ub, RK, self.Wm_b, alpha=2, out=buf.as_strided((m, n * db), (n * db, 1)))  # A_bot'
        qf = torch.addmm(Q, K.transpose(-1, -2), RK).view(1, n * n)                     # vec(Q_k)'
        torch.mm(qf, self.Wb, out=buf.as_strided((1, db), (db, 1), nm * db))              # r_bot
        torch.mm(qf, self.Wt, out=buf.as_strided((1, f), (f, 1), nm * db + db))          # r_top
        aug = buf.as_strided((db, nm + 1), (1, db))                                       # [A_bot, r_bot]
        # (a list: A_bot, r_bot and [r_bot, r_top], views of buf, are filled in by _bentry when asked for)
        return [key, (K, Q), None, None, {"aug": aug, "buf": buf}, RK, None, None]

    def _step_flat(self, K: torch.Tensor, Q: torch.Tensor):
        """:meth:`step` for one unbatched problem outside autograd (same operations as the general path, fewer
        calls: the constants of :meth:`_flat_parts`, one buffer for the K-problem)."""
        n, m, f, d = self.n, self.m, self.f, self.d
        nm = n * m
        WtT, G2, fi = self._flat_parts()
        entry = self._bentry_raw(K, Q)
        store = entry[4]
        if "qr" not in store:
            store["qr"] = torch.geqrf(store["aug"])
        hh = store["qr"][0]
        k = torch.linalg.solve_triangular(hh[:nm, :nm], hh[:nm, nm:], upper=True)              # (nm, 1)
        Kn = k.view(m, n)
        y_x = torch.mm(Kn.transpose(-1, -2), entry[5]).view(n * n, 1)                    # vec(K_{k+1}' R K_k)
        r_top = store["buf"].as_strided((f, 1), (1, 1), (nm + 1) * (d - f))
        rhs = torch.addmm(torch.addmm(r_top, WtT, y_x, alpha=-2), G2, k)                 # (f, 1)
        theta = torch.linalg.solve_triangular(self.RFc, rhs, upper=True)
        P = torch.take(theta, fi)
        BtP = -0.5 * theta.view(f)[self.p:].reshape(n, m).transpose(-1, -2) if self.use_psi else None
        return P, Kn, BtP, None

    def _bsub_parts(self) -> torch.Tensor:
        """The back-substitution's constant of a batch outside autograd, ``Mb = [-2 W_top; 2 G2'] (*b, n^2 + nm, f)``
        (row-major; ``G2 = R_D[:f, Ixu] (I (x) R')`` takes ``R_D[:f, Ixu] vec(K_{k+1}' R)`` to ``G2 vec(K_{k+1})``):
        the right-hand side of ``R_F theta_F`` is ``r_top + Mb' [vec(K_{k+1}' R K_k); vec(K_{k+1})]`` (built once)."""
        Mb = self.__dict__.get("_bsub")
        if Mb is None:
            n, m, f = self.n, self.m, self.f
            RDu = _nograd(self.RDu_t).reshape(*self.RDu_t.shape[:-1], n, m)
            G2t = (RDu @ _nograd(self.R).transpose(-1, -2).unsqueeze(-3)).permute(
                *range(RDu.dim() - 3), -1, -2, -3).reshape(*RDu.shape[:-3], m * n, f)     # G2' (nm, f), rows (c, d')
            Wt = _nograd(self.Wt)
            Mb = torch.cat([-2 * Wt.expand(*G2t.shape[:-2], *Wt.shape[-2:]), 2 * G2t], -2)
            self._bsub = Mb
        return Mb

    def step(self, K: torch.Tensor, Q: torch.Tensor, residual: bool = False):
        """One iteration: ``(P_k, K_{k+1}, B'P_k or None, relative residual or None)``."""
        n, m, p, f = self.n, self.m, self.p, self.f
        if not residual and K.dim() == 2 and Q.dim() == 2 and self.RD.dim() == 2 and self.full_rank_F and not (
                K.requires_grad or Q.requires_grad or self.RD.requires_grad or self.R.requires_grad):
            return self._step_flat(K, Q)
        if self.full_rank_F:
            # Only the K-problem is formed (rows f: of R_D); theta_F then follows from the solution's coefficients.
            entry = self._bentry(K, Q)
            A_bot, r_bot = entry[2], entry[3].unsqueeze(-1)
            k = self._solve_bot(A_bot, r_bot, entry[4], own_rhs=True)                    # (*b, nm, 1)
            Kn = k.squeeze(-1).reshape(*k.shape[:-2], m, n)
            Knt = Kn.transpose(-1, -2)
            r_top = entry[7][..., self.d - f:]
            if k.dim() >= 3 and self.RD.shape[:-2] in ((), k.shape[:-2]) and not (
                    torch.is_grad_enabled() and (k.requires_grad or self.RD.requires_grad or self.R.requires_grad)):
                # A batch outside autograd: the right-hand side as a row, r_top' + [vec(K_{k+1}' R K_k)', k'] Mb
                # with the constant Mb = [-2 W_top; 2 G2'] (_bsub_parts), one product of row vectors.
                Mb = self._bsub_parts()
                y = torch.cat([(Knt @ entry[5]).reshape(-1, 1, n * n), k.reshape(-1, 1, m * n)], -1)
                Mb = Mb.expand(y.shape[0], *Mb.shape[-2:]) if Mb.dim() == 2 else Mb.reshape(-1, *Mb.shape[-2:])
                rhs = torch.baddbmm(r_top.reshape(-1, 1, f), y, Mb).reshape(*k.shape[:-2], f, 1)
            else:
                y_x, y_u = (Knt @ entry[5]).flatten(-2), (Knt @ self.R).flatten(-2)  # K_{k+1}' R K_k, K_{k+1}' R
                Wt = self.Wt.transpose(-1, -2)                                            # -W_top' (f, n^2)
                if y_x.dim() == 1 and Wt.dim() == 2:
                    rhs = torch.addmv(torch.addmv(r_top, Wt, y_x, alpha=-2), self.RDu_t, y_u, alpha=2).unsqueeze(-1)
                else:
                    rhs = r_top.unsqueeze(-1) - 2 * (Wt @ y_x.unsqueeze(-1)) + 2 * (self.RDu_t @ y_u.unsqueeze(-1))
            theta = torch.linalg.solve_triangular(self.RFc, rhs, upper=True).squeeze(-1)
            rel = None
            if residual:
                res = (A_bot @ k - r_bot).squeeze(-1)
                rel = torch.linalg.vector_norm(res, dim=-1) / \
                    torch.linalg.vector_norm(entry[7], dim=-1).clamp_min(1e-300)
        else:
            entry = self._entry(K, Q)
            A, r = entry[2], entry[3]
            r = r.unsqueeze(-1)
            A_top, r_top = A[..., :f, :], r[..., :f, :]
            U0t = self.U0.transpose(-1, -2)
            A_bot, r_bot = torch.cat([U0t @ A_top, A[..., f:, :]], -2), torch.cat([U0t @ r_top, r[..., f:, :]], -2)
            # Householder least squares (gels; differentiable for full column rank), or the normal equations for a
            # well-conditioned batch outside autograd.
            k = self._solve_bot(A_bot, r_bot, None)                                     # (*b, nm, 1)
            theta = (self.Finv @ (r_top - A_top @ k)).squeeze(-1)
            rel = None
            if residual:
                res = (A_bot @ k - r_bot).squeeze(-1)
                rel = torch.linalg.vector_norm(res, dim=-1) / \
                    torch.linalg.vector_norm(r.squeeze(-1), dim=-1).clamp_min(1e-300)
            Kn = k.squeeze(-1).reshape(*k.shape[:-2], m, n)
        P = sym_to_full(theta[..., :p], n)
        # Raw Ixpsi column (d', c') carries -2 (B'P)[c', d'].
        BtP = -0.5 * theta[..., p:].reshape(*theta.shape[:-1], n, m).transpose(-1, -2) if self.use_psi else None
        return P, Kn, BtP, rel

    def _lstsq(self, A: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        """Least-squares solution ``(*b, nm, k)`` of ``A x = r``: for a well-conditioned batch of at least
        ``NORMAL_MIN_BATCH`` problems outside autograd, the normal equations by batched Cholesky with one
        refinement step, accepted when the refinement's correction is below ``NORMAL_ACCEPT`` relative to the
        solution (its error is then that times ``cond^2 eps``); otherwise Householder QR (LAPACK gels)."""
        if self.normal_ok and A.shape[:-2].numel() >= NORMAL_MIN_BATCH and \
                not (torch.is_grad_enabled() and (A.requires_grad or r.requires_grad)):
            # Matrix-vector products as row-vector products (much faster batched on CPU): A'v = (v'A)'.
            At = A.transpose(-1, -2)
            Lc, info = torch.linalg.cholesky_ex(At @ A)
            if not bool(info.any()):
                rt = r.transpose(-1, -2)
                x = _chol_solve((rt @ A).transpose(-1, -2), Lc)
                res = rt - x.transpose(-1, -2) @ At
                dx = _chol_solve((res @ A).transpose(-1, -2), Lc)
                nx = torch.linalg.vector_norm(x, dim=(-2, -1))
                if bool((torch.linalg.vector_norm(dx, dim=(-2, -1)) <= NORMAL_ACCEPT * nx).all()):
                    return x + dx
        return torch.linalg.lstsq(A, r, driver="gels").solution

    def _solve_bot(self, A: torch.Tensor, r: torch.Tensor, store: Optional[dict],
                   own_rhs: bool = False) -> torch.Tensor:
        """Least-squares solution ``(*b, nm, k)`` of the K-problem ``A x = r``, ``A : (*b, rows, nm)``.

        Outside autograd the factorisation of ``A`` is kept in ``store`` (the cache entry of the matrices at
        this ``K``) and reused for a second right-hand side (the error estimate) or by the first iteration
        after the rank check. Householder QR (``geqrf``, ``ormqr``, a triangular solve: LAPACK's ``gels``
        in three calls) unless the batch qualifies for the normal equations (see :meth:`_lstsq`), which are
        refined twice and accepted when the last correction is below ``NORMAL_ACCEPT``. When ``store`` holds
        ``"aug"``, the K-problem with its own right-hand side appended as a last column (``[A, r]``), that matrix
        is factored instead: its first ``nm`` reflectors are those of ``A``, and for ``own_rhs`` (``r`` is that
        column) ``Q'r`` is read from the last column of the factor."""
        if store is None or (torch.is_grad_enabled() and (A.requires_grad or r.requires_grad)):
            return self._lstsq(A, r)
        nm = A.shape[-1]
        if "qr" not in store and self.normal_ok and A.shape[:-2].numel() >= NORMAL_MIN_BATCH:
            if "chol" not in store:
                At = A.transpose(-1, -2)
                Lc, info = torch.linalg.cholesky_ex(At @ A)
                store["chol"] = None if bool(info.any()) else Lc
            Lc = store["chol"]
            if Lc is not None:
                # Matrix-vector products as row-vector products (much faster batched on CPU): A'v = (v'A)'.
                At = A.transpose(-1, -2)
                rt = r.transpose(-1, -2)
                x = _chol_solve((rt @ A).transpose(-1, -2), Lc)
                for _ in range(2):
                    dx = _chol_solve(((rt - x.transpose(-1, -2) @ At) @ A).transpose(-1, -2), Lc)
                    x = x + dx
                if bool((torch.linalg.vector_norm(dx, dim=(-2, -1))
                         <= NORMAL_ACCEPT * torch.linalg.vector_norm(x, dim=(-2, -1))).all()):
                    return x
        if "qr" not in store:
            store["qr"] = torch.geqrf(store.get("aug", A))
        hh, tau = store["qr"]
        if own_rhs and "aug" in store:
            return torch.linalg.solve_triangular(hh[..., :nm, :nm], hh[..., :nm, nm:], upper=True)
        c = torch.ormqr(hh[..., :nm], tau[..., :nm], r, left=True, transpose=True)[..., :nm, :]
        return torch.linalg.solve_triangular(hh[..., :nm, :nm], c, upper=True)

    def data_rank(self) -> int:
        """Rank of the paper's data condition matrix ``[Ixx Ixu]`` (minimum over the batch)."""
        s_data = torch.linalg.svdvals(self.RD[..., :, self.f:].detach())
        return int((s_data > self.rank_rtol * s_data[..., :1]).sum(-1).min())

    def residual(self, K: torch.Tensor, Q: torch.Tensor, K_next: torch.Tensor) -> torch.Tensor:
        """Relative least-squares residual ``(*b,)`` of the iteration at ``K_k = K`` solved by ``K_next``."""
        if self.full_rank_F:
            entry = self._bentry(K, Q)
            # (A k as the row vector k' A': A' = A_bot.mT is the row-major block of the kept [A_bot, r_bot])
            res = (K_next.flatten(-2).unsqueeze(-2) @ entry[2].mT).squeeze(-2) - entry[3]
            return torch.linalg.vector_norm(res, dim=-1) / \
                torch.linalg.vector_norm(entry[7], dim=-1).clamp_min(1e-300)
        A, r = self.matrices(K, Q)
        A_bot, r_bot = A[..., self.f:, :], r[..., self.f:]
        U0t = self.U0.transpose(-1, -2)
        A_bot = torch.cat([U0t @ A[..., :self.f, :], A_bot], -2)
        r_bot = torch.cat([(U0t @ r[..., :self.f, None]).squeeze(-1), r_bot], -1)
        res = (A_bot @ K_next.flatten(-2).unsqueeze(-1)).squeeze(-1) - r_bot
        return torch.linalg.vector_norm(res, dim=-1) / torch.linalg.vector_norm(r, dim=-1).clamp_min(1e-300)

    def rank_check(self, K0: torch.Tensor, Q: torch.Tensor, start: Optional[torch.Tensor] = None):
        """Rank, column count and condition number of the iteration matrix at ``K0`` (``P``, ``K`` columns,
        camouflage columns projected out); ``start``: the condition estimate's random start (see
        :func:`_cond_estimate`)."""
        p, f = self.p, self.f
        RD = _nograd(self.RD)
        if not self.use_psi:
            # G = [R_D[:, :p], A] has zeros below row p in its first p columns (R_D is upper triangular), so its
            # triangular factor is [[R_D[:p, :p], A[:p]], [0, qr(A[p:])]]: only the (d - p) x nm block is
            # factored (d - p = p + nm >= nm rows). A[p:] is the first iteration's K-problem (f = p): its
            # Householder factor is kept for it (used only when the fixed block is regular).
            entry = self._bentry(_nograd(K0), _nograd(Q))
            A_bot = _nograd(entry[2])
            hh2, tau2 = torch.geqrf(_nograd(entry[4]["aug"]))
            if not A_bot.requires_grad:
                entry[4]["qr"] = (hh2, tau2)
            nm = A_bot.shape[-1]
            A_top = self._kcols(_nograd(entry[5]), _nograd(self.C_Ut), _nograd(self.Wm_t), self.m, self.n, p)
            # RG written block by block into one buffer (the same entries as concatenating the blocks)
            RG = A_top.new_empty(*A_top.shape[:-2], p + nm, p + nm)
            RG[..., :p, :p] = RD[..., :p, :p]
            RG[..., :p, p:] = A_top
            RG[..., p:, :p] = 0
            RG[..., p:, p:] = hh2[..., :nm, :nm]
            RG[..., p:, p:].triu_()
        else:
            A = self._entry(K0.detach(), Q.detach())[2].detach()
            G = torch.cat([RD[..., :, :p], A], -1)
            Uz, sz, _ = torch.linalg.svd(RD[..., :, p:f], full_matrices=False)
            Uz = Uz * (sz > self.rank_rtol * sz[..., :1]).to(sz.dtype).unsqueeze(-2)
            G = G - Uz @ (Uz.transpose(-1, -2) @ G)
            q = G.shape[-1]
            if G.shape[-2] < q:
                G = torch.cat([G, G.new_zeros(*G.shape[:-2], q - G.shape[-2], q)], -2)
            RG = torch.linalg.qr(G, mode="r")[1]                                 # (*b, q, q)
        q = RG.shape[-1]
        conds = _cond_estimate(RG, start=start)
        if bool((~(conds * self.rank_rtol < 1e-3)).any()):
            # Near (or past) the rank threshold: exact singular values of the small triangular factor.
            s = torch.linalg.svdvals(RG)
            ranks = (s > self.rank_rtol * s[..., :1]).sum(-1)
            conds = s[..., 0] / s[..., -1]
        else:
            ranks = torch.full(conds.shape, q, dtype=torch.int64, device=conds.device)
            self.normal_ok = bool((conds < NORMAL_COND).all())
            if not self.use_psi and self._rank_F is None:
                # The fixed block is columns of RG: its condition number is at most RG's, so it is regular.
                self._set_rank_F(self.f)
        return ranks, q, conds

    def first_order_error(self, K_prev: torch.Tensor, K: torch.Tensor, P: torch.Tensor, BtP, Q: torch.Tensor,
                          eta: torch.Tensor, generator: torch.Generator,
                          noise: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Relative change ``(*b,)`` of ``K`` to first order when every entry of the data matrix ``D`` is
        perturbed by a relative random error of size ``eta`` (*b,) (docs/theory.md, section 5).

        At the fixed point ``K_prev = K`` the Newton map has zero derivative in ``K``, so the change of the
        fixed point is the change of one least-squares step: ``dk = (R_D M)^+ Q_D' e`` with ``e = E w`` the
        equation error (``w`` the coefficient vector of the solution on the columns of ``D``). ``e`` is
        drawn with its exact distribution (independent normal, variance ``eta^2 sum_j D_ij^2 w_j^2``) and
        ``Q_D' e`` is applied with the Householder reflectors of the one QR (no ``Q_D`` is formed). ``noise``
        ``(*b, rows of D)``: the standard normal draw, when the caller has drawn it (a chunked batch)."""
        n, f = self.n, self.f
        iab, half = _sym_gather(n, K.device, K.dtype)
        entry = self._bentry(K_prev, Q)
        RK = entry[5]                                                             # R K_prev
        X = Q + K_prev.transpose(-1, -2) @ RK - 2 * RK.transpose(-1, -2) @ K
        w_xx = (X + X.transpose(-1, -2)).flatten(-2)[..., iab] * half
        w_u = (-2 * K.transpose(-1, -2) @ self.R).flatten(-2)
        fixed = [P.flatten(-2)[..., iab]] + ([(-2 * BtP.transpose(-1, -2)).flatten(-2)] if self.use_psi else [])
        w = torch.cat(fixed + [w_xx, w_u], -1)                                    # (*b, d)
        sd = (self.D2 @ w.square().unsqueeze(-1)).squeeze(-1).sqrt()             # ||D_i diag(w)|| (*b, rows)
        if noise is None:
            noise = torch.randn(sd.shape, generator=generator, dtype=sd.dtype, device=sd.device)
        e = eta.unsqueeze(-1) * sd * noise
        hh, tau = self.householder
        shape = e.shape[:-1]
        hh, tau = _nograd(hh), _nograd(tau)
        if hh.shape[:-2] != shape:
            hh, tau = hh.expand(*shape, *hh.shape[-2:]), tau.expand(*shape, tau.shape[-1])
        g = torch.ormqr(hh, tau, e.unsqueeze(-1), left=True, transpose=True)[..., :self.d, :]   # Q_D' e
        dk = self._solve_bot(entry[2], g[..., f:, :], entry[4]).squeeze(-1)
        return torch.linalg.vector_norm(dk, dim=-1) / torch.linalg.matrix_norm(K).clamp_min(1e-300)


class _Chunked:
    """:class:`_Factored` of a large batch as one ``_Factored`` per chunk of the (flattened) batch, with the same
    methods; every call runs chunk by chunk and concatenates.

    Each chunk's data matrix is about ``CHUNK_BYTES``, so the chunk's temporaries stay in the cache and are reused
    by the allocator instead of being mapped afresh (and page-faulted in) at every call, which is what a batch
    of 1024 consensus-size problems costs unchunked (docs/theory.md, section 5). The batch-wide decisions are
    taken as for the whole batch: the normal equations only when every chunk qualifies, the rank-deficient
    treatment of the fixed block for every chunk when one chunk needs it, and the random draws (the error
    estimate's normal vector, the condition estimate's start) once for the whole batch, then sliced.
    Per-element results are therefore those of the unchunked solver, bit for bit when every chunk takes the
    same least-squares path (only the normal equations' fall-back to Householder QR is decided per chunk)."""

    def __init__(self, data: IntervalData, R: torch.Tensor, algorithm: str, batch, rank_rtol: float, chunk: int):
        self.batch = torch.Size(batch)
        N = self.batch.numel()

        def flat(z, core):
            if z is None:
                return None
            return z.expand(*self.batch, *z.shape[z.dim() - core:]).reshape(N, *z.shape[z.dim() - core:])
        blocks = [(data.dxx, 2), (data.Ixx, 2), (data.Ixu, 3), (data.Ixpsi, 3), (data.dx, 2), (data.Ix, 2),
                  (data.Iu, 2), (data.Ipsi, 2)]
        flat_blocks = [flat(z, c) for z, c in blocks]
        Rf = flat(R, 2) if R.dim() > 2 else R
        k = max(1, N // chunk)
        bounds = [N * i // k for i in range(k + 1)]
        self.subs = []
        for i0, i1 in zip(bounds[:-1], bounds[1:]):
            part = IntervalData(*[None if z is None else z[i0:i1] for z in flat_blocks], data.T, data.rel_error)
            self.subs.append(_Factored(part, Rf if Rf.dim() == 2 else Rf[i0:i1], algorithm, (i1 - i0,), rank_rtol))
        self.bounds = bounds
        s0 = self.subs[0]
        self.n, self.m, self.p, self.f, self.L, self.d = s0.n, s0.m, s0.p, s0.f, s0.L, s0.d
        self.use_psi, self.rank_rtol, self.R = s0.use_psi, rank_rtol, R
        self._synced = False

    # -- batch bookkeeping -------------------------------------------------------------------------------------
    def _split(self, z, core: int = 2):
        """Per-chunk views of ``z`` (or ``None``), broadcast to ``(*batch, *core)`` with ``core`` trailing dims."""
        if z is None:
            return [None] * len(self.subs)
        reg = self.__dict__.get("_pieces")
        if reg is not None and id(z) in reg and reg[id(z)][0] is z:
            # A tensor joined by iterate: its chunks' own tensors (whose kept per-K entries they key)
            return list(reg[id(z)][1])
        cs = z.shape[z.dim() - core:]
        zf = z.expand(*self.batch, *cs).reshape(self.batch.numel(), *cs)
        return [zf[i0:i1] for i0, i1 in zip(self.bounds[:-1], self.bounds[1:])]

    def _join(self, parts):
        if parts[0] is None:
            return None
        z = torch.cat(parts, 0)
        return z.reshape(*self.batch, *z.shape[1:])

    def _sync(self):
        """The fixed block's rank decided for the whole batch (its minimum), as :class:`_Factored` does."""
        if not self._synced:
            rank = min(s.rank_F for s in self.subs)
            if rank < self.f:
                for s in self.subs:
                    if s.rank_F == self.f:
                        s._set_rank_F(rank)
            self._synced = True

    # -- the _Factored interface -------------------------------------------------------------------------------
    @property
    def RD(self) -> torch.Tensor:
        return self._join([s.RD for s in self.subs])

    @property
    def householder(self):
        """The chunks' Householder factors (a list), or None when a chunk has none (the differentiable path)."""
        hs = [s.householder for s in self.subs]
        return None if any(h is None for h in hs) else hs

    @property
    def rank_F(self) -> int:
        self._sync()
        return min(s.rank_F for s in self.subs)

    @property
    def full_rank_F(self) -> bool:
        return self.rank_F == self.f

    def detached(self) -> "_Chunked":
        new = object.__new__(_Chunked)
        new.__dict__.update(self.__dict__)
        new.subs = [s.detached() for s in self.subs]
        return new

    def data_rank(self) -> int:
        return min(s.data_rank() for s in self.subs)

    def rank_check(self, K0: torch.Tensor, Q: torch.Tensor):
        # The condition estimate's start drawn for the whole batch, as unchunked.
        start = _cond_start(self.batch, self.p + self.n * self.m, K0.dtype, K0.device)
        out = [s.rank_check(k, q, z) for s, k, q, z in
               zip(self.subs, self._split(K0), self._split(Q), self._split(start))]
        normal_ok = all(s.normal_ok for s in self.subs)
        for s in self.subs:
            s.normal_ok = normal_ok
        return self._join([o[0] for o in out]), out[0][1], self._join([o[2] for o in out])

    def step(self, K: torch.Tensor, Q: torch.Tensor, residual: bool = False):
        self._sync()
        out = [s.step(k, q, residual) for s, k, q in zip(self.subs, self._split(K), self._split(Q))]
        return tuple(self._join([o[i] for o in out]) for i in range(4))

    def iterate(self, K0: torch.Tensor, Q: torch.Tensor, tol: float, max_iter: int):
        """The policy iteration of :func:`learn` outside autograd, chunk by chunk: every chunk runs its iterations in
        a row (its constants and K-problems stay in the cache), up to a horizon, and the stopping test of
        :func:`learn` is applied to the batch-wide ``delta_k`` (the largest over the chunks) afterwards; while it
        has not stopped, every chunk runs one more iteration. The horizon starts at the iteration where the first
        chunk alone would stop. Iterates, stopping iteration and flags are those of the batch-wide loop (a chunk
        that ran past the stop is cut back to it). Returns ``(P, K, BtP, K_in, Ks, Ps, iterations, converged,
        element_converged)`` as :func:`learn`'s loop leaves them (``Ks``, ``Ps``: lists of batch tensors)."""
        self._sync()
        C = len(self.subs)
        Qs = self._split(Q)
        Kc = [[k] for k in self._split(K0)]          # K_0, K_1, ... of each chunk
        Pc, Bc = [[] for _ in range(C)], [[] for _ in range(C)]
        dc = [{} for _ in range(C)]                  # d_el of iteration k (k >= 2) of each chunk

        def d_el(P, P_prev):
            return torch.linalg.matrix_norm(P - P_prev) / torch.linalg.matrix_norm(P).clamp_min(1e-300)

        def fill(c):
            # d_el of the chunk's iterations not yet compared, in one batched call (the same values element by
            # element as one call per iteration)
            k0 = 2 + len(dc[c])
            if k0 <= len(Pc[c]):
                S = torch.stack(Pc[c][k0 - 2:])
                dc[c].update(zip(range(k0, len(Pc[c]) + 1), d_el(S[1:], S[:-1]).unbind(0)))

        def run(c, upto, alone=False):
            sub, q, dprev = self.subs[c], Qs[c], math.inf
            while len(Pc[c]) < upto:
                P, K, BtP, _ = sub.step(Kc[c][-1], q)
                Kc[c].append(K)
                Pc[c].append(P)
                Bc[c].append(BtP)
                if alone and len(Pc[c]) >= 2:
                    d = dc[c][len(Pc[c])] = d_el(P, Pc[c][-2])
                    delta = float(d.max())
                    if _stopping(delta, dprev, tol)[0]:
                        return
                    dprev = delta

        if CHUNK_HORIZON is None:
            run(0, max_iter, alone=True)
        else:
            run(0, max(1, min(CHUNK_HORIZON, max_iter)))
        H = len(Pc[0])
        for c in range(1, C):
            run(c, H)
        k, delta_prev, stop = 1, math.inf, None
        el_conv = torch.zeros(self.batch, dtype=torch.bool, device=K0.device)
        while True:
            for c in range(C):
                fill(c)
            while k < H:
                k += 1
                d = torch.cat([dc[c][k] for c in range(C)]).reshape(self.batch)
                delta = float(d.max())
                stop_now, threshold = _stopping(delta, delta_prev, tol)
                el_conv = d < threshold
                if stop_now:
                    stop = k
                    el_conv = torch.ones_like(el_conv)
                    break
                delta_prev = delta
            if stop is not None or H >= max_iter:
                break
            H += 1
            for c in range(C):
                run(c, H)
        it = H if stop is None else stop
        Ks = [self._join([Kc[c][j] for c in range(C)]) for j in range(it + 1)]
        Ps = [self._join([Pc[c][j] for c in range(C)]) for j in range(it)]
        BtP = self._join([Bc[c][it - 1] for c in range(C)])
        K_in = Ks[it - 1]
        self._pieces = {id(K_in): (K_in, [Kc[c][it - 1] for c in range(C)])}
        return Ps[-1], Ks[-1], BtP, K_in, Ks, Ps, it, stop is not None, el_conv

    def residual(self, K: torch.Tensor, Q: torch.Tensor, K_next: torch.Tensor) -> torch.Tensor:
        self._sync()
        return self._join([s.residual(k, q, kn) for s, k, q, kn in
                           zip(self.subs, self._split(K), self._split(Q), self._split(K_next))])

    def first_order_error(self, K_prev, K, P, BtP, Q, eta, generator, noise=None) -> torch.Tensor:
        self._sync()
        if noise is None:
            # The draw of the unchunked solver: one (*batch, rows of D) standard normal tensor.
            D0 = self.subs[0].RD
            noise = torch.randn(*self.batch, self.subs[0].rows, generator=generator, dtype=D0.dtype, device=D0.device)
        parts = [self._split(t) for t in (K_prev, K, P, BtP, Q)] + [self._split(eta, 0), self._split(noise, 1)]
        return self._join([s.first_order_error(kp, k, p, b, q, e, generator, z)
                           for s, kp, k, p, b, q, e, z in zip(self.subs, *parts)])


def _chol_solve(b: torch.Tensor, Lc: torch.Tensor) -> torch.Tensor:
    """``torch.cholesky_solve(b, Lc)`` (lower ``Lc``) as its two triangular solves, the same operations without its
    copies of ``Lc`` and ``b`` (bit for bit the same result)."""
    return torch.linalg.solve_triangular(Lc.mH, torch.linalg.solve_triangular(Lc, b, upper=False), upper=True)


def _factor(data: IntervalData, R: torch.Tensor, algorithm: str, batch, rank_rtol: float):
    """The factored solver of ``learn``: :class:`_Chunked` for a batch of data whose data matrices exceed
    ``2 x CHUNK_BYTES`` in all, :class:`_Factored` otherwise."""
    batch = torch.Size(batch)
    n, m = data.n, data.m
    p, nm = n * (n + 1) // 2, n * m
    d = 2 * p + nm + (nm if algorithm == "alg2" else 0)
    per = max(data.L, d) * d * data.Ixx.element_size()
    chunk = max(NORMAL_MIN_BATCH, CHUNK_BYTES // per)
    if CHUNKING and data.batch_shape == batch and batch.numel() >= 2 * chunk:
        return _Chunked(data, R, algorithm, batch, rank_rtol, chunk)
    return _Factored(data, R, algorithm, batch, rank_rtol)


def _nograd(z: torch.Tensor) -> torch.Tensor:
    """``z.detach()``, or ``z`` itself when it does not require grad (one call less)."""
    return z.detach() if z.requires_grad else z


def _cache_key(K: torch.Tensor, Q: torch.Tensor):
    """Key of the per-``K`` cache entries: storage, layout and version counter of ``K`` and ``Q``; ``None``
    (never a hit) when either is an inference tensor (made under ``torch.inference_mode``), which has no version
    counter, so an in-place change of it could not be detected."""
    if K.is_inference() or Q.is_inference():
        return None
    return (K.data_ptr(), K.shape, K.stride(), K._version, Q.data_ptr(), Q.shape, Q.stride(), Q._version)


_START: dict = {}


def _cond_start(shape, q: int, dtype, device) -> torch.Tensor:
    """The fixed random start ``(*shape, q, 1)`` of :func:`_cond_estimate` (seed 2024; cached, never written to)."""
    key = (tuple(shape), q, dtype, str(device))
    if key not in _START:
        g = torch.Generator(device=device).manual_seed(2024)
        _START[key] = torch.randn(*shape, q, 1, generator=g, dtype=dtype, device=device)
        if len(_START) > 64:
            _START.pop(next(iter(_START)))
    return _START[key]


def _cond_estimate(Rt: torch.Tensor, iters: int = 8, start: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Condition number ``(*b,)`` of the upper triangular ``Rt : (*b, q, q)`` by power iteration on ``Rt'Rt``
    and inverse power iteration (triangular solves): a lower bound, usually within a factor of two (with the
    default 8 steps within 3e-4 of the exact value on the iteration matrices of the benchmark and the consensus
    network, 1e-6 with 12); ``inf`` for a zero on the diagonal."""
    q = Rt.shape[-1]
    # (``start``: the slice of a larger batch's start, for a chunk of that batch, see _Chunked)
    x = _cond_start(Rt.shape[:-2], q, Rt.dtype, Rt.device) if start is None else start
    y = x
    x = x.transpose(-1, -2)      # the power iteration on R'R runs on row vectors (x' R' R: faster batched products)
    singular = (Rt.diagonal(dim1=-2, dim2=-1) == 0).any(-1)
    # Scaled to a largest entry of one, so that sigma_max lies in [1, q]: x grows by at most q^2 per step and is
    # normalised once, at the end; y (growing by 1 / sigma_min^2) every third step (the directions are those of
    # the step-by-step normalised iteration). An overflow (sigma_min below ~1e-50 of sigma_max) gives inf, which
    # the callers treat as singular and check exactly. (x never shrinks, sigma_max >= 1, and y grows,
    # sigma_min <= 1: their norms are never zero.)
    scale = Rt.abs().amax((-2, -1), keepdim=True)
    Rt = Rt / scale.masked_fill(scale == 0, 1.0)
    any_singular = bool(singular.any())
    Rs = torch.where(singular[..., None, None], torch.eye(q, dtype=Rt.dtype, device=Rt.device), Rt) \
        if any_singular else Rt
    Rh, Rsh = Rt.transpose(-1, -2), Rs.transpose(-1, -2)
    for i in range(iters):
        x = (x @ Rh) @ Rt
        y = torch.linalg.solve_triangular(Rs, torch.linalg.solve_triangular(Rsh, y, upper=False), upper=True)
        if i % 3 == 2 or i == iters - 1:
            y = y / torch.linalg.vector_norm(y, dim=-2, keepdim=True)
    x = x / torch.linalg.vector_norm(x, dim=-1, keepdim=True)
    smax = torch.linalg.vector_norm(x @ Rh, dim=(-2, -1))
    # 1 / sigma_min = || Rs^-T y ||
    cond = smax * torch.linalg.vector_norm(
        torch.linalg.solve_triangular(Rsh, y, upper=False), dim=(-2, -1))
    if not any_singular:
        return cond.nan_to_num(nan=math.inf, posinf=math.inf, neginf=math.inf)
    return torch.where(torch.isfinite(cond) & ~singular, cond, math.inf)


def _validate(data: IntervalData, Q, R, K0, algorithm):
    if algorithm not in ALGORITHMS:
        raise ParameterError(f"algorithm: expected one of {ALGORITHMS}, got {algorithm!r}")
    if not isinstance(data, IntervalData):
        raise ParameterError(f"data: expected IntervalData, got {type(data).__name__}")
    n, m = data.n, data.m
    check_interval_data(data)
    if algorithm == "alg2" and data.Ixpsi is None:
        raise ParameterError("algorithm='alg2' needs the camouflage record data.Ixpsi; the data carry none "
                         "(use algorithm='alg1' for data without camouflage)")
    dtype, device = data.Ixx.dtype, data.Ixx.device
    Q = as_tensor(Q, "Q", dtype=dtype, device=device)
    R = as_tensor(R, "R", dtype=dtype, device=device)
    check_weights(Q, R, n, m)
    if K0 is None:
        K0 = torch.zeros(m, n, dtype=dtype, device=device)
    K0 = as_matrix(K0, "K0", m, n, dtype=dtype, device=device)
    return Q, R, K0


def _validate_fast(data, Q, R, K0, algorithm, skip=()):
    """:func:`_validate` for unbatched weights in a few calls: every finiteness test as one sum of sums (a NaN or
    infinite entry makes it non-finite), the symmetry test of ``Q`` and ``R`` (the quantity of
    :func:`~arrl_torch._checks.check_symmetric`) and their definiteness (certified by Cholesky factorisations, else
    the eigenvalue tests of ``check_definite``), in NumPy after one synchronisation.
    Returns ``(Q, R, K0, whether Q is positive definite)`` when every check passes, ``None`` otherwise (or for batched
    weights): :func:`_validate` then runs the checks one by one and raises the error they find, in their order.
    ``skip``: data fields whose finiteness the caller checks itself (the single-problem path checks the data matrix
    it builds from them)."""
    if algorithm not in ALGORITHMS or not isinstance(data, IntervalData):
        return None
    if algorithm == "alg2" and data.Ixpsi is None:
        return None
    try:
        if getattr(data, "T", None) is not None:
            check_scalar(data.T, "data.T", positive=True)
        n, m = data.n, data.m
        dtype, device = data.Ixx.dtype, data.Ixx.device
        Q = as_tensor(Q, "Q", dtype=dtype, device=device)
        R = as_tensor(R, "R", dtype=dtype, device=device)
        if Q.shape != (n, n) or R.shape != (m, m):
            return None
        K0 = torch.zeros(m, n, dtype=dtype, device=device) if K0 is None else \
            as_tensor(K0, "K0", dtype=dtype, device=device)
        if K0.dim() < 2 or K0.shape[-2:] != (m, n):
            return None
        zs = [z for z in [getattr(data, f, None) for f in _DATA_CORE if f not in skip] + [Q, R, K0]
              if isinstance(z, torch.Tensor)]
        if all(z.device.type == "cpu" for z in zs):
            # On the CPU, NumPy's sums of the same memory (a microsecond each, against torch's several)
            total = sum(float(np.sum(_nograd(z).numpy())) for z in zs)
        else:
            total = float(torch.stack([_nograd(z).sum() for z in zs]).sum())
        if not math.isfinite(total):
            return None
        # The n x n and m x m tests in NumPy (a microsecond a call, against torch's several; off a GPU, one copy
        # each, as the one synchronisation they needed anyway).
        Qn, Rn = Q.detach().cpu().numpy(), R.detach().cpu().numpy()
        nrm2 = _dnrm2                          # (Frobenius norms; BLAS's is a tenth of np.linalg.norm's cost)
        aq, sq = nrm2((Qn - Qn.T).reshape(-1)), nrm2(Qn.reshape(-1))
        ar, sr = nrm2((Rn - Rn.T).reshape(-1)), nrm2(Rn.reshape(-1))
        if aq / max(sq, 1e-300) > SYMMETRY_RTOL or ar / max(sr, 1e-300) > SYMMETRY_RTOL:
            return None
        # Definiteness certified by Cholesky factorisations where they suffice (a few microseconds, against an
        # eigensolver's several times that), of the lower triangle, which the eigenvalue tests read too (the two
        # triangles may differ by the symmetry tolerance, far more than these margins). A factorisation of A - c I
        # (k x k) that succeeds proves lambda_min(A) > c - k (k + 1) eps ||A||_F (its backward error bound). So
        # R - c I with c = 2 DEFINITENESS_RTOL ||R||_F + 4 m^2 eps ||R||_F factors only when lambda_min(R) >
        # DEFINITENESS_RTOL lambda_max(R); Q - c I with c = 4 n^2 eps ||Q||_F only when lambda_min(Q) exceeds the
        # eigensolver's error (also of order k eps ||Q||_F), so that its smallest computed eigenvalue is positive.
        # Otherwise the eigenvalues decide, as before.
        eps = float(np.finfo(Qn.dtype).eps)
        cR = (2 * DEFINITENESS_RTOL + 4 * m * m * eps) * sr
        r_ok = sr > 0 and _cholesky_ok(Rn, cR)
        if not r_ok:
            eR = np.linalg.eigvalsh(Rn)
            r_lo, r_hi = float(eR[0]), float(eR[-1])
            r_ok = r_lo > DEFINITENESS_RTOL * max(max(abs(r_lo), abs(r_hi)), 1e-300)
        if not r_ok:
            return None
        q_definite = sq > 0 and _cholesky_ok(Qn, 4 * n * n * eps * sq)
        if not q_definite:
            eQ = np.linalg.eigvalsh(Qn)
            q_lo, q_hi = float(eQ[0]), float(eQ[-1])
            if q_lo < -DEFINITENESS_RTOL * max(max(abs(q_lo), abs(q_hi)), 1e-300) * 1e3:
                return None
            q_definite = q_lo > 0
    except (TypeError, ValueError, RuntimeError, ParameterError, np.linalg.LinAlgError):
        return None
    return Q, R, K0, q_definite


def _cholesky_ok(A: np.ndarray, c: float) -> bool:
    """Whether ``A - c I`` (``A : (k, k)``, read in its lower triangle, as ``eigvalsh`` reads it) has a Cholesky factor
    (LAPACK dpotrf)."""
    _, info = _dpotrf(A - c * np.eye(A.shape[-1], dtype=A.dtype), lower=1, clean=0)
    return info == 0


def _indices(mask: torch.Tensor) -> list:
    """Batch indices where ``mask`` is true (ints for one batch dimension, tuples for several)."""
    rows = torch.nonzero(mask).tolist()
    return [r[0] if len(r) == 1 else tuple(r) for r in rows]


def _where(mask: torch.Tensor) -> str:
    """`` (batch elements [...])`` naming the offending indices, empty for an unbatched problem."""
    if mask.dim() == 0:
        return ""
    idx = _indices(mask)
    shown = ", ".join(str(i) for i in idx[:10]) + (", ..." if len(idx) > 10 else "")
    return f" (batch elements {shown})"


def model_stability(data: IntervalData, K0: torch.Tensor, *, safety: float = 10.0) -> dict:
    """Decide from the data alone whether ``K0`` stabilises the plant (docs/theory.md, section 5, Diagnosis).

    The interval data carry ``x(t_i + T) - x(t_i) = A int x + B int v`` (``v = u + psi``, the plant's input),
    so ``[A B]`` follows by least squares. The eigenvalues of the fitted ``A - B K0`` decide, with a
    Bauer-Fike margin ``kappa(V) ||dA_cl||_2`` from the fit's residual and conditioning
    (``||d[A B]||_2 <= safety ||E||_F / sigma_min([Ix Iv])``). No absolute singular-value threshold enters.

    Returns
    -------
    dict with ``status`` (*batch,) int tensor (+1: stabilising with margin, -1: not stabilising with
    margin, 0: undecided), ``abscissa`` (*batch,) (largest real part of the fitted ``A - B K0``) and
    ``margin`` (*batch,) (the perturbation bound).
    """
    if not isinstance(data, IntervalData):
        raise ParameterError(f"data: expected IntervalData, got {type(data).__name__}")
    check_interval_data(data)
    n, m = data.n, data.m
    K0 = as_matrix(K0, "K0", m, n, dtype=data.Ix.dtype, device=data.Ix.device)
    v = data.Iu if data.Ipsi is None else data.Iu + data.Ipsi
    Z = torch.cat([data.Ix, v], -1).detach()
    Y = data.dx.detach()
    batch = broadcast_shapes(Z.shape[:-2], K0.shape[:-2])
    K0 = K0.detach().expand(*batch, m, n)
    if data.L < n + m:
        nan = torch.full(batch, float("nan"), dtype=Z.dtype, device=Z.device)
        return {"status": torch.zeros(batch, dtype=torch.int64, device=Z.device), "abscissa": nan, "margin": nan,
                "radius": nan}
    scale = torch.linalg.vector_norm(Z, dim=-2, keepdim=True).clamp_min(1e-300)   # column scaling
    Zs = Z / scale
    sol = torch.linalg.lstsq(Zs, Y, driver="gelsd" if Z.device.type == "cpu" else None).solution
    E = Y - Zs @ sol
    Theta = (sol / scale.transpose(-1, -2)).transpose(-1, -2)                      # (*b, n, n+m) = [A B]
    smin = torch.linalg.svdvals(Zs)[..., -1]
    eps = torch.finfo(Z.dtype).eps
    dTheta = safety * (torch.linalg.matrix_norm(E) + 100 * eps * torch.linalg.matrix_norm(Y)) \
        / smin.clamp_min(1e-300) / scale.squeeze(-2).min(-1).values
    A, B = Theta[..., :n], Theta[..., n:]
    Acl = (A - B @ K0).expand(*batch, n, n)
    lam, V = torch.linalg.eig(Acl)
    kappa = torch.linalg.cond(V)
    gain = torch.linalg.matrix_norm(torch.cat([torch.eye(n, dtype=Z.dtype, device=Z.device).expand(*batch, n, n),
                                               -K0], -2), ord=2)
    margin = kappa.real * dTheta * gain
    margin = torch.where(torch.isfinite(margin), margin, torch.full_like(margin, float("inf")))
    absc = lam.real.max(-1).values
    radius = lam.abs().max(-1).values
    status = torch.where(absc + margin < 0, 1, torch.where(absc - margin > 0, -1, 0))
    return {"status": status, "abscissa": absc, "margin": margin, "radius": radius}


def _pd_certain(P: torch.Tensor, q_definite: bool) -> bool:
    """True when every (finite, symmetric) ``P : (*b, n, n)`` passes learn's definiteness test for certain: the
    Cholesky factorisation of ``P - c I`` succeeds, with ``c = 2 PD_RTOL ||P||_F`` (``q_definite``: then
    ``lambda_min(P) > c - (rounding) > PD_RTOL |lambda_max|``) or ``c = -PD_RTOL ||P||_F / (2 sqrt(n))`` (then
    ``lambda_min(P) > -PD_RTOL |lambda_max|``). False (decide by the eigenvalues) when one factorisation fails."""
    n = P.shape[-1]
    c = torch.linalg.matrix_norm(P) * (2 * PD_RTOL if q_definite else -PD_RTOL / (2 * math.sqrt(n)))
    M = P.clone()
    M.diagonal(dim1=-2, dim2=-1).sub_(c.unsqueeze(-1))
    return not bool(torch.linalg.cholesky_ex(M)[1].any())


def _raise_pd(bad: torch.Tensor, lo: torch.Tensor, k: int, hint: str = ""):
    """Raise StabilityError for the batch elements ``bad`` whose ``P_k`` is not positive (semi-)definite
    (``lo`` : (*batch,) the smallest eigenvalues, NaN for a non-finite ``P_k``)."""
    worst = float(lo[bad].min()) if lo[bad].numel() else float(lo.min())
    where = _where(bad)
    if k == 0:
        raise StabilityError(
            f"K0 does not stabilise the plant{where}: the policy evaluation P_0 from the data is not positive "
            f"definite (smallest eigenvalue {worst:.3e}), and the model fitted to the same data does not "
            f"prove A - B K0 Hurwitz. Policy iteration needs A - B K0 Hurwitz: supply a "
            f"stabilising K0 (an existing stabiliser of the plant, or one designed from data, see "
            f"arrl_torch.stabilize), or start from value iteration (arrl_torch.learn_value_iteration)" + hint)
    raise StabilityError(
        f"iteration {k}: P_{k} from the data is not positive definite{where} (smallest eigenvalue "
        f"{worst:.3e}); K_{k} does not stabilise the plant. The data are too noisy or too weakly exciting for "
        f"policy iteration: use longer intervals, more data or a noise-robust estimator" + hint)


def _perturbed_error(data: IntervalData, R, Q, K, algorithm, eta, batch, rank_rtol, steps: int = 2):
    """Relative change ``(*batch,)`` of the fixed point when every data entry is perturbed by a relative
    random error of size ``eta`` (*batch,) (two Newton steps from the converged ``K``)."""
    g = torch.Generator(device=data.dx.device).manual_seed(12345)

    def pert(z):
        if z is None:
            return None
        e = eta.reshape(*eta.shape, *([1] * (z.dim() - len(batch)))) if eta.dim() else eta
        noise = torch.randn(z.shape if z.dim() >= len(batch) + 1 else z.shape, generator=g, dtype=z.dtype,
                            device=z.device)
        return z.detach() * (1 + e * noise)
    zs = {k: getattr(data, k) for k in ("dxx", "Ixx", "Ixu", "Ixpsi")}
    # Broadcast the data to the result's batch so every element gets its own eta.
    full = {}
    for k, z in zs.items():
        if z is None:
            full[k] = None
            continue
        core = z.shape[len(data.batch_shape):]
        full[k] = z.expand(*broadcast_shapes(data.batch_shape, batch), *core)
    dpert = IntervalData(pert(full["dxx"]), pert(full["Ixx"]), pert(full["Ixu"]), pert(full["Ixpsi"]), data.dx,
                         data.Ix, data.Iu, data.Ipsi, data.T)
    fac = _Factored(dpert, R.detach(), algorithm, batch, rank_rtol)
    Kp = K.detach()
    for _ in range(steps):
        _, Kp, _, _ = fac.step(Kp, Q.detach())
    return torch.linalg.matrix_norm(Kp - K.detach()) / torch.linalg.matrix_norm(K.detach()).clamp_min(1e-300)


_WHAT = {"alg1": "Algorithm 1", "alg2": "Algorithm 2", "reduced": "reduced ARRL"}
_INVALID_MESSAGE = ("{what}: the result is not valid{where}: some P_k was not positive definite, the iteration did "
                    "not converge or K is not finite there (LearnResult.ok)")


def _cond_message(what: str, cond: float, where: str) -> str:
    return (f"{what}: the iteration matrix at K0 has condition number {cond:.1e}{where}; K loses about "
            f"log10(cond) digits of the data's accuracy. A probe covering the plant's time scales, longer intervals "
            f"or scaled states help")


def _accuracy_message(what: str, est: float, accuracy_tol: float, eta: float, cond: float, where: str = "") -> str:
    return (f"{what}: the estimated relative error of K is {est:.1e} > accuracy_tol={accuracy_tol:.0e}{where} "
            f"(data error about {eta:.1e}, condition number {cond:.1e}). Use more RK4 substeps (or the default, "
            f"chosen from the probe's band), a probe band matched to the plant, or more intervals")


def learn(data: IntervalData, Q, R, K0=None, *, algorithm: str = "reduced", tol: float = 1e-10,
          max_iter: int = 50, grad_steps: int = 2, check_stability: bool = True,
          rank_rtol: Optional[float] = None, accuracy_tol: float = ACCURACY_TOL,
          estimate_error: bool = True) -> LearnResult:
    """Learn the LQR gain from interval data by data-driven policy iteration.

    Parameters
    ----------
    data : IntervalData with batch shape ``(*batch,)``
    Q : (*batch, n, n) tensor, symmetric positive semi-definite
    R : (*batch, m, m) tensor, symmetric positive definite
    K0 : (*batch, m, n) tensor, stabilising initial gain (default zero: only valid for Hurwitz ``A``)
    algorithm : ``"alg1"``, ``"alg2"`` or ``"reduced"`` (see module docstring)
    tol : float, stop when ``delta_k = max ||P_k - P_{k-1}||_F / ||P_k||_F < tol`` (over the batch), or when
        ``delta_k < 1e-7`` has stopped decreasing (``delta_k > delta_{k-1} / 2``): the rounding floor of an
        ill-conditioned problem, below which iterating does not improve ``K``; or when ``delta_k < 1e-7`` and
        the observed contraction ``theta = delta_k / delta_{k-1}`` bounds the remaining change,
        ``theta / (1 - theta) delta_k < tol``
    max_iter : int >= 1, maximum number of iterations
    grad_steps : int
        With autograd on, the iterations run without grad to convergence and the last ``grad_steps``
        iterations are repeated with grad from the detached iterate. Policy iteration is Newton's
        method, whose iteration map has zero derivative at the fixed point, so the gradient of the
        learned gain with respect to the data is exact for consistent (noise-free) data.
    check_stability : bool, raise :class:`StabilityError` when some ``P_k`` is not positive definite; with
        ``False`` the offending batch elements are flagged in ``LearnResult.ok`` instead
    rank_rtol : float, optional
        Singular values of the (column-scaled) data matrices below ``rank_rtol`` times the largest count
        as zero. Default ``1e-13`` (a few hundred units of rounding). It only flags a matrix as
        numerically singular; whether ``K0`` stabilises is then decided by :func:`model_stability`, not by
        this threshold. A matrix that is
        regular but has a condition number above ``1e10`` gives a :class:`ConditioningWarning`.
    accuracy_tol : float, warn (:class:`AccuracyWarning`) when ``K_error_estimate`` exceeds it
    estimate_error : bool, compute ``K_error_estimate`` (first order, from the one factorisation of the data:
        a few matrix-vector products and one small least-squares solve; on the differentiable path and for a
        rank-deficient camouflage block, one extra factorisation and two iterations)

    Returns
    -------
    LearnResult

    Notes
    -----
    ``K_error_estimate`` is ``10 x`` the change of the fixed point when every data entry is perturbed by
    a relative random error of size ``eta = max(data.rel_error, residual, 1e-15)`` (the recorded integration
    error, or the data's inconsistency as the last iteration's relative residual shows it): a first-order
    propagation of the data error through the fixed point, which includes the conditioning.

    Stability of ``K0`` is decided by a model fitted to the same data (:func:`model_stability`) whenever
    the rank test or the positive-definiteness of ``P_0`` is inconclusive, so a stabilising ``K0`` is not
    refused because the problem is ill-conditioned.

    A batch of data whose data matrices exceed ``2 x CHUNK_BYTES`` (8 MB) is solved chunk by chunk, with the
    unchunked solver's results (docs/theory.md, section 5, Large batches).

    Raises
    ------
    RankConditionError
        The data do not determine ``P_k`` and ``K_{k+1}`` uniquely (the message says how many more
        independent intervals are needed).
    ConditioningError
        The data determine the solution in exact arithmetic but the iteration matrix at ``K0`` is
        numerically singular, while ``K0`` stabilises (or its stability cannot be decided).
    StabilityError
        ``K0`` (or an iterate) does not stabilise the plant, detected from the data.
    """
    # (the single-problem path: the error estimate is its first-order one, see _error_estimate)
    single = SINGLE and _FIRST_ORDER and _single.candidate(data, algorithm)
    fast = _validate_fast(data, Q, R, K0, algorithm, skip=_single.CHECKED[algorithm] if single else ())
    if fast is None:
        Q, R, K0 = _validate(data, Q, R, K0, algorithm)
        q_definite = None
    else:
        Q, R, K0, q_definite = fast
    try:
        max_iter = check_count(max_iter, "max_iter")
        grad_steps = check_count(grad_steps, "grad_steps", minimum=0)
        if not (accuracy_tol > 0):
            raise ParameterError(f"accuracy_tol: expected a positive float, got {accuracy_tol!r}")
        if rank_rtol is None:
            rank_rtol = RANK_RTOL
        elif not (0 < rank_rtol < 1):
            raise ParameterError(f"rank_rtol: expected a float in (0, 1), got {rank_rtol!r}")
    except ParameterError:
        if single and fast is not None:
            _validate(data, Q, R, K0, algorithm)          # (an error in the data is reported first, as always)
        raise
    data_err = getattr(data, "rel_error", None)
    data_err = DATA_EPS if data_err is None else max(float(data_err), DATA_EPS)
    if single and fast is not None:
        if _single.usable(Q, R, K0):
            out = _single.learn_single(data, Q, R, K0, algorithm=algorithm, tol=tol, max_iter=max_iter,
                                       rank_rtol=rank_rtol, estimate_error=estimate_error, data_err=data_err,
                                       q_definite=q_definite, stopping=_stopping,
                                       pd_rtol=PD_RTOL, error_safety=ERROR_SAFETY)
            if out is not None:
                return _single_result(out, data, algorithm, accuracy_tol, check_stability)
        # (the general path: with the data checks the fast validation left to the single-problem path)
        Q, R, K0 = _validate(data, Q, R, K0, algorithm)
    n, m = data.n, data.m
    try:
        batch = broadcast_shapes(data.batch_shape, Q.shape[:-2], R.shape[:-2], K0.shape[:-2])
    except ShapeError as exc:
        raise ShapeError(f"batch dimensions do not broadcast: data {tuple(data.batch_shape)}, Q "
                         f"{tuple(Q.shape[:-2])}, R {tuple(R.shape[:-2])}, K0 {tuple(K0.shape[:-2])}") from exc
    fac = _factor(data, R, algorithm, batch, rank_rtol)
    p = fac.p
    K0 = K0.expand(*batch, m, n)
    Q = Q.expand(*batch, n, n)
    ranks, cols, conds = fac.rank_check(K0, Q)
    rank, cond = int(ranks.min()), float(conds.max())
    required = p + n * m
    what = f"{_WHAT[algorithm]} (n={n}, m={m}, L={data.L} intervals)"
    stab = None
    if rank < required:
        s_data = torch.linalg.svdvals(fac.RD[..., :, fac.f:].detach())
        data_ranks = (s_data > rank_rtol * s_data[..., :1]).sum(-1)
        short = data_ranks < required
        if bool(short.any()):
            raise RankConditionError(required_intervals_message(
                f"{what}, rank condition rank [Ixx Ixu] = n(n+1)/2 + nm{_where(short)}", (data.L, required),
                int(data_ranks.min()), required, data.L))
        singular = ranks < required
        if algorithm == "alg2" and fac.use_psi:
            # The camouflage columns may be the cause: check K0 first, the data second.
            stab = model_stability(data, K0)
            unstable = singular & (stab["status"] < 0)
            if bool(unstable.any()):
                raise StabilityError(
                    f"{what}: K0 does not stabilise the plant{_where(unstable)}: the model fitted to the data "
                    f"gives A - B K0 an eigenvalue with real part {float(stab['abscissa'][unstable].max()):.3e} "
                    f"(uncertainty {float(stab['margin'][unstable].max()):.1e}). Supply a stabilising K0")
            raise RankConditionError(
                required_intervals_message(what + _where(singular), (data.L, cols), rank, required, data.L)
                + ". Algorithm 2 also needs F(t) to vary over the exploration: with a slowly varying F the "
                  "columns of vec(B'P_k) are nearly collinear with those of K_{k+1}; the reduced ARRL "
                  "(algorithm='reduced') does not have this problem")
        stab = model_stability(data, K0)
        st = stab["status"]
        # K0 is blamed on a proof (status -1), or when the model puts an eigenvalue of A - B K0 on the imaginary
        # axis to within a tight margin (marginal: the singularity is lambda_i + lambda_j = 0). A model undecided
        # because the data are imprecise makes this a conditioning finding.
        marginal = (st == 0) & (stab["abscissa"] > -stab["margin"]) & (stab["margin"] <= MARGINAL_RTOL * stab["radius"])
        unstable = singular & ((st < 0) | marginal)
        if bool(unstable.any()):
            raise StabilityError(
                f"{what}: the data satisfy the rank condition, but the iteration matrix at K0 is singular "
                f"(rank {rank} < {required}){_where(unstable)} and the model fitted to the same data gives "
                f"A - B K0 an eigenvalue with real part {float(stab['abscissa'][unstable].max()):.3e} "
                f"(uncertainty {float(stab['margin'][unstable].max()):.1e}): K0 does not stabilise the plant "
                f"(at best marginally). Supply a stabilising K0 (an existing stabiliser, or one designed from "
                f"data, see arrl_torch.stabilize)")
        undecided = singular & (st == 0)
        verdict = (f"the model fitted to them shows A - B K0 Hurwitz (largest real part "
                   f"{float(stab['abscissa'][singular].max()):.3e}): the problem is ill-conditioned, not K0"
                   if not bool(undecided.any()) else
                   f"the model fitted to them cannot decide whether A - B K0 is Hurwitz{_where(undecided)} "
                   f"(largest real part {float(stab['abscissa'][undecided].max()):.3e}, uncertainty "
                   f"{float(stab['margin'][undecided].max()):.1e}): the data are too ill-conditioned to test K0 "
                   f"either way")
        raise ConditioningError(
            f"{what}: the iteration matrix at K0 is numerically singular{_where(singular)} (condition number "
            f"{cond:.1e}, rank {rank} < {required} at rank_rtol={rank_rtol:.1e}), yet the data satisfy the rank "
            f"condition and {verdict}. Use a probe whose band covers the plant's time scales, longer intervals "
            f"T, scale the states to comparable size, or pass a smaller rank_rtol")
    if cond > COND_WARN:
        warnings.warn(_cond_message(what, cond, _where(conds > COND_WARN)), ConditioningWarning, stacklevel=2)
    if q_definite is None:
        q_definite = bool((torch.linalg.eigvalsh(Q.detach())[..., 0] > 0).all())
    needs_grad = torch.is_grad_enabled() and any(
        isinstance(z, torch.Tensor) and z.requires_grad
        for z in (data.dxx, data.Ixx, data.Ixu, data.Ixpsi, Q, R, K0))
    fd = fac.detached() if needs_grad else fac
    Qd = Q.detach() if needs_grad else Q
    K = K0.detach() if needs_grad else K0
    hint = ("" if not (algorithm == "alg1" and data.Ixpsi is not None) else
            ". Note: these data carry a camouflage record, which algorithm='alg1' ignores; "
            "use algorithm='reduced' or 'alg2'")
    Ks, Ps = [K0.detach()], []
    # (unbatched: the per-element convergence flag is a Python bool until the loop ends)
    flat = len(batch) == 0
    el_conv = False if flat else torch.zeros(batch, dtype=torch.bool, device=K0.device)
    P_prev, converged, it, delta_prev = None, False, 0, float("inf")
    # A chunked batch outside autograd iterates chunk by chunk (_Chunked.iterate: the same iterates and stopping
    # decision as the loop below, each chunk's constants kept in the cache over its iterations).
    chunk_major = CHUNK_MAJOR and isinstance(fd, _Chunked) and not needs_grad
    if chunk_major:
        P, K, BtP, K_in, Ks, Ps, it, converged, el_conv = fd.iterate(K, Qd, tol, max_iter)
    with torch.set_grad_enabled(not needs_grad and torch.is_grad_enabled()):
        for it in range(1, (0 if chunk_major else max_iter) + 1):
            K_in = K
            P, K, BtP, _ = fd.step(K, Qd)
            Ks.append(_nograd(K))
            Ps.append(_nograd(P))
            if P_prev is not None:
                # (a NaN entry makes d_el and delta NaN: every comparison below is then false, as for inf)
                if flat:
                    # both norms in one reduction, one synchronisation
                    num, den = torch.linalg.vector_norm(torch.stack((P - P_prev, P)), dim=(-2, -1)).tolist()
                    delta = num / max(den, 1e-300)
                    stop_now, threshold = _stopping(delta, delta_prev, tol)
                    el_conv = delta < threshold
                else:
                    d_el = torch.linalg.matrix_norm(P - P_prev) / torch.linalg.matrix_norm(P).clamp_min(1e-300)
                    delta = float(d_el.max())
                    stop_now, threshold = _stopping(delta, delta_prev, tol)
                    el_conv = d_el < threshold
                if stop_now:
                    converged = True
                    el_conv = True if flat else torch.ones_like(el_conv)
                    break
                delta_prev = delta
            P_prev = P
    # Positive definiteness of every P_k, decided after the loop by one batched eigenvalue call: the findings and
    # messages are those of a check after each iteration (the first offending k is reported), the iterations
    # after it only cost time. A non-finite P_k counts as not positive definite.
    P_hist = torch.stack(Ps, -3)                                                 # (*b, k, n, n)
    all_fin = bool(torch.isfinite(P_hist).all())
    fin = None if all_fin else torch.isfinite(P_hist).flatten(-2).all(-1)
    if all_fin and len(batch) > 0 and P_hist.shape[:-2].numel() >= PD_CHOL_MIN and _pd_certain(P_hist, q_definite):
        # (every P_k passes, proven by one batched Cholesky factorisation: the eigenvalues are not needed)
        bad = torch.zeros(P_hist.shape[:-2], dtype=torch.bool, device=P_hist.device)
    else:
        ev = torch.linalg.eigvalsh(P_hist if all_fin else torch.where(
            fin[..., None, None], P_hist, torch.eye(n, dtype=P_hist.dtype, device=P_hist.device)))
        lo, hi = ev[..., 0], ev[..., -1].abs()
        bad = (lo <= PD_RTOL * hi) if q_definite else (lo < -PD_RTOL * hi)
    if not all_fin:
        bad = bad | ~fin
        lo = torch.where(fin, lo, torch.full_like(lo, float("nan")))
    if bool(bad.any()):
        bad = list(bad.unbind(-1))
        lo0, hi0 = lo[..., 0], hi[..., 0]
        if bool(bad[0].any()):
            # P_0 alone is not proof: ask the model fitted to the same data.
            if stab is None:
                stab = model_stability(data, K0)
            proven = bad[0] & (stab["status"] > 0)
            if check_stability and bool(proven.any()) and bool((lo0[proven] < -1e-6 * hi0[proven]).any()):
                raise ConditioningError(
                    f"{what}: P_0 from the data is indefinite{_where(proven)} although the model fitted to "
                    f"the same data shows A - B K0 Hurwitz: the interval data are inconsistent (noise or "
                    f"integration error) relative to their conditioning. Use exact integrals (more "
                    f"substeps), more intervals or a noise-robust estimator")
            raw0 = bad[0]
            bad[0] = bad[0] & ~proven
        else:
            raw0 = bad[0]
        if check_stability:
            for k, b in enumerate(bad):
                if bool(b.any()):
                    _raise_pd(raw0 if k == 0 else b, lo[..., k], k, hint)
        pd_ok = ~torch.stack(bad, -1).any(-1)
        if flat:
            pd_ok = bool(pd_ok)
    else:
        pd_ok = True if flat else torch.ones(batch, dtype=torch.bool, device=K0.device)
    if needs_grad:
        K = K.detach()
        for j in range(max(grad_steps, 1)):
            P, K, BtP, rel = fac.step(K, Q, residual=j == max(grad_steps, 1) - 1)
    else:
        with torch.no_grad():
            rel = fd.residual(K_in, Qd, K)
    rel = _nograd(rel)
    if flat:
        return _finish_flat(data, R, Q, K, P, BtP, K_in, fd, Ks, P_hist, rel, it, converged, el_conv, pd_ok, stab,
                            estimate_error, data_err, accuracy_tol, check_stability, what, cond, rank, required,
                            algorithm, rank_rtol)
    finite = torch.isfinite(_nograd(K)).flatten(-2).all(-1) & torch.isfinite(rel)
    est = None
    if estimate_error:
        eta, est = _error_estimate(data, R, Q, Qd, K, K_in, P, BtP, fd, rel, data_err, algorithm, batch, rank_rtol)
        est = torch.where(finite, est, torch.full_like(est, float("inf")))
    ok = valid = pd_ok & el_conv & finite
    if est is not None:
        accurate = est <= accuracy_tol
        inaccurate = valid & ~accurate
        if bool(inaccurate.any()):
            warnings.warn(_accuracy_message(what, float(est[inaccurate].max()), accuracy_tol, float(eta.max()),
                                            cond, _where(inaccurate)), AccuracyWarning, stacklevel=2)
        ok = valid & accurate
    not_ok = ~valid
    if bool(not_ok.any()) and not check_stability:
        warnings.warn(_INVALID_MESSAGE.format(what=what, where=_where(not_ok)), AccuracyWarning, stacklevel=2)
    converged = converged and bool((pd_ok & finite).all())
    return LearnResult(K=K, P=P, BtP=BtP, K_history=torch.stack(Ks, -3), P_history=P_hist,
                       iterations=it, converged=converged, residual=rel, rank=rank,
                       required_rank=required, cond=cond, algorithm=algorithm, K_error_estimate=est, ok=ok,
                       element_converged=el_conv, stability=stab)


def _flat_ok(what: str, valid: bool, est: Optional[float], eta, cond: float, accuracy_tol: float,
             check_stability: bool) -> bool:
    """``ok`` of one unbatched problem (``valid`` and, when ``est`` is given, ``est <= accuracy_tol``), with the
    batched code's warnings: an estimated error above ``accuracy_tol`` for a valid result, an invalid result when
    ``check_stability`` is off. Called by the ends of :func:`learn` (the warnings point at learn's caller)."""
    ok = valid
    if est is not None:
        accurate = est <= accuracy_tol
        if valid and not accurate:
            warnings.warn(_accuracy_message(what, est, accuracy_tol, float(eta), cond), AccuracyWarning, stacklevel=4)
        ok = valid and accurate
    if not valid and not check_stability:
        warnings.warn(_INVALID_MESSAGE.format(what=what, where=""), AccuracyWarning, stacklevel=4)
    return ok


def _single_result(out: dict, data, algorithm: str, accuracy_tol: float, check_stability: bool) -> LearnResult:
    """The :class:`LearnResult` (and the warnings) of :func:`learn` from the arrays of the single-problem path
    (:func:`arrl_torch._single.learn_single`): the same flags and messages as the general path's end."""
    what = f"{_WHAT[algorithm]} (n={data.n}, m={data.m}, L={data.L} intervals)"
    cond, est, el_conv = out["cond"], out["K_error_estimate"], out["element_converged"]
    if cond > COND_WARN:
        warnings.warn(_cond_message(what, cond, ""), ConditioningWarning, stacklevel=3)
    # (the path returns only finite results whose P_k pass the definiteness test: valid is el_conv)
    ok = _flat_ok(what, el_conv, est, out["eta"], cond, accuracy_tol, check_stability)
    # (the single-problem path runs on the CPU only; from_numpy of 0-d arrays costs half of torch.tensor)
    t = torch.from_numpy
    return LearnResult(
        K=t(out["K"]), P=t(out["P"]), BtP=None, K_history=t(out["K_history"]), P_history=t(out["P_history"]),
        iterations=out["iterations"], converged=out["converged"], residual=t(np.array(out["residual"], np.float64)),
        rank=out["rank"], required_rank=out["rank"], cond=cond, algorithm=algorithm,
        K_error_estimate=None if est is None else t(np.array(est, np.float64)), ok=t(np.array(bool(ok))),
        element_converged=t(np.array(bool(el_conv))), stability=None)


def _error_estimate(data, R, Q, Qd, K, K_in, P, BtP, fd, rel, data_err, algorithm, batch, rank_rtol):
    """The data error ``eta`` (*b,) (the relative residual, at least ``data_err``) and the estimated relative
    error ``(*b,)`` of ``K`` (:data:`ERROR_SAFETY` times the first-order estimate from the one data QR, or the
    perturbed re-solve when that is unavailable); ``Qd`` is ``Q`` as the iteration used it."""
    with torch.no_grad():
        eta = torch.clamp(torch.nan_to_num(rel, nan=1.0), min=data_err)
        if fd.full_rank_F and fd.householder is not None and _FIRST_ORDER:
            gen = torch.Generator(device=K.device).manual_seed(12345)
            est = fd.first_order_error(_nograd(K_in), _nograd(K), _nograd(P), None if BtP is None else _nograd(BtP),
                                       _nograd(Qd), eta, gen)
        else:
            est = _perturbed_error(data, R, Q, K, algorithm, eta, batch, rank_rtol)
    return eta, ERROR_SAFETY * est


def _finish_flat(data, R, Q, K, P, BtP, K_in, fd, Ks, P_hist, rel, it, converged, el_conv, pd_ok, stab,
                 estimate_error, data_err, accuracy_tol, check_stability, what, cond, rank, required, algorithm,
                 rank_rtol) -> LearnResult:
    """The end of :func:`learn` for one unbatched problem (``el_conv``, ``pd_ok`` Python bools): the same error
    estimate, flags and warnings as the batched code, with the finiteness of ``K`` and the residual and the
    estimate read in one synchronisation (a finite sum of ``K`` proves every entry finite; otherwise the entries
    are tested)."""
    eta = None
    if estimate_error:
        eta, est = _error_estimate(data, R, Q, Q, K, K_in, P, BtP, fd, rel, data_err, algorithm, (), rank_rtol)
        k_sum, rel_v, est_v = torch.stack((_nograd(K).sum(), rel, est)).tolist()
    else:
        est = None
        k_sum, rel_v = torch.stack((_nograd(K).sum(), rel)).tolist()
    finite = math.isfinite(rel_v) and (math.isfinite(k_sum) or bool(torch.isfinite(_nograd(K)).all()))
    valid = pd_ok and el_conv and finite
    if est is not None and not finite:
        est, est_v = torch.full_like(est, float("inf")), math.inf
    ok = _flat_ok(what, valid, est_v if est is not None else None, eta, cond, accuracy_tol, check_stability)
    device = K.device
    return LearnResult(K=K, P=P, BtP=BtP, K_history=torch.stack(Ks, -3), P_history=P_hist,
                       iterations=it, converged=converged and pd_ok and finite, residual=rel, rank=rank,
                       required_rank=required, cond=cond, algorithm=algorithm, K_error_estimate=est,
                       ok=torch.tensor(ok, device=device), element_converged=torch.tensor(el_conv, device=device),
                       stability=stab)


def learn_alg1(data, Q, R, K0=None, **kw) -> LearnResult:
    """Algorithm 1 (nominal off-policy ADP). See :func:`learn`."""
    return learn(data, Q, R, K0, algorithm="alg1", **kw)


def learn_alg2(data, Q, R, K0=None, **kw) -> LearnResult:
    """Algorithm 2 (ARRL) as printed, with ``vec(B'P_k)`` unknowns. See :func:`learn`."""
    return learn(data, Q, R, K0, algorithm="alg2", **kw)


def learn_arrl(data, Q, R, K0=None, **kw) -> LearnResult:
    """Reduced ARRL (Algorithm 1 on the learner's record of the total input ``u + psi``). See :func:`learn`."""
    return learn(data, Q, R, K0, algorithm="reduced", **kw)


def learn_unfactored(data: IntervalData, Q, R, K0, *, algorithm: str = "alg1", iterations: int = 10):
    """The paper's iteration as printed: re-form ``Theta_k`` (``L`` rows, Kronecker products with the full
    ``n^2``-column ``M_xx``) and call ``torch.linalg.lstsq`` every iteration. Reference and benchmark
    baseline only, unbatched (``K0 : (m, n)``); returns ``K : (m, n)``."""
    Q, R, K = _validate(data, Q, R, K0, algorithm)
    n, m = data.n, data.m
    Mxx = vec(sym_to_full(data.Ixx, n))                     # (*b, L, n^2), column-stacking = row-stacking here
    w = sym_weights(n, dtype=Q.dtype, device=Q.device)
    U = data.Ixu + data.Ixpsi if (algorithm == "reduced" and data.Ixpsi is not None) else data.Ixu
    # The paper's M_xu0 rows are int x (x) u = vec(int u x') (column-stacking of the m x n matrix U').
    Mxu = vec(U.transpose(-1, -2))
    eye_n = torch.eye(n, dtype=Q.dtype, device=Q.device)
    for _ in range(iterations):
        KtR = K.transpose(-1, -2) @ R
        IK = torch.kron(eye_n, KtR)
        IR = torch.kron(eye_n, R)
        cols = [data.dxx * w, -2 * Mxx @ IK - 2 * Mxu @ IR]   # both terms multiply vec(K_{k+1})
        if algorithm == "alg2":
            cols.append(-2 * vec(data.Ixpsi.transpose(-1, -2)))
        Theta = torch.cat(cols, -1)
        Qk = Q + KtR @ K
        Phi = -(Mxx @ vec(Qk).unsqueeze(-1))
        # (SVD on the CPU: the default "gelsy" gave results differing at the rounding level from call to call)
        sol = torch.linalg.lstsq(Theta, Phi, driver="gelsd" if Theta.device.type == "cpu" else None
                                 ).solution.squeeze(-1)
        p = n * (n + 1) // 2
        K = sol[p:p + n * m].reshape(n, m).transpose(-1, -2)   # vec (column-stacking) of K (m x n)
    return K
