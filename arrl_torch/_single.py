"""One learning problem on the CPU, outside autograd: the factored solver of :mod:`arrl_torch.learn` through
LAPACK and BLAS directly (docs/theory.md, section 5, One problem on the CPU).

For one unbatched float64 problem on the CPU the solver's arithmetic is small (a 200 x 65 QR per iteration at
n = 16) and torch's per-call cost (3 to 10 us for each of the few hundred small operations of a learn) was
more than half of the time. Here the same operations run as NumPy arrays that share the tensors' memory and
SciPy's LAPACK wrappers (``dgeqrf``, ``dormqr``, ``dtrtrs``), whose calls cost about a microsecond. The data
QR, the one large factorisation, stays with torch (its LAPACK was about twice as fast at this size).

Only the regular case runs here: every finding that needs a diagnosis (a rank deficiency or a condition
estimate near the rank threshold, a ``P_k`` that is not positive definite, a non-finite result, Algorithm 2's
camouflage columns) returns ``None`` and :func:`arrl_torch.learn.learn` solves the problem on its general path,
which raises or flags exactly as it does for every other problem. The results are those of the general path
up to rounding (a different BLAS sums in a different order).
"""
from __future__ import annotations

import math
from typing import Optional

import numpy as np
import scipy.linalg.blas as blas
import scipy.linalg.lapack as lapack
import torch

from .linalg import _full_index, _sym_gather, _sym_weights_cached

__all__ = ["Single", "learn_single", "candidate", "usable", "CHECKED"]

# The data fields whose finiteness learn_single checks (as the finiteness of the data matrix built from them), per
# algorithm: the fast validation leaves them out (arrl_torch.learn._validate_fast's ``skip``).
CHECKED = {"alg1": ("dxx", "Ixx", "Ixu"), "reduced": ("dxx", "Ixx", "Ixu", "Ixpsi")}


def _fields(data, algorithm: str):
    return [z for z in (getattr(data, f, None) for f in CHECKED[algorithm]) if z is not None]


def candidate(data, algorithm: str) -> bool:
    """Whether the data admit :func:`learn_single`: unbatched float64 CPU interval data of Algorithm 1 or the
    reduced ARRL, outside autograd (the weights are checked by :func:`usable` after their validation)."""
    if not isinstance(algorithm, str) or algorithm not in CHECKED or not hasattr(data, "batch_shape") or data.batch_shape != ():
        return False
    try:
        zs = _fields(data, algorithm)
    except AttributeError:
        return False
    if any(not isinstance(z, torch.Tensor) or z.dtype != torch.float64 or z.device.type != "cpu" for z in zs):
        return False
    return not (torch.is_grad_enabled() and any(z.requires_grad for z in zs))


def usable(Q: torch.Tensor, R: torch.Tensor, K0: torch.Tensor) -> bool:
    """Whether the validated weights and initial gain admit :func:`learn_single` (unbatched, float64 CPU tensors,
    outside autograd), the data having passed :func:`candidate`."""
    zs = (Q, R, K0)
    if any(z.dim() != 2 or z.dtype != torch.float64 or z.device.type != "cpu" for z in zs):
        return False
    return not (torch.is_grad_enabled() and any(z.requires_grad for z in zs))


def _np(z: torch.Tensor) -> np.ndarray:
    return z.detach().numpy()


def _lapack_ok(info: int, routine: str) -> None:
    """An illegal argument to a LAPACK routine (``info < 0``; these QR routines have no other failure) is a bug
    of this module: raised, never passed on as a result."""
    if info != 0:
        raise RuntimeError(f"arrl_torch._single: LAPACK {routine} returned info={info} (an internal error; please "
                           "report it)")


def _trs(a: np.ndarray, b: np.ndarray, trans: int = 0) -> Optional[np.ndarray]:
    """``a^-1 b`` (``trans``: ``a'^-1 b``) for the upper triangle of ``a`` (LAPACK dtrtrs); ``None`` when ``a``
    has a zero on its diagonal."""
    x, info = lapack.dtrtrs(a, b, lower=0, trans=trans)
    return x if info == 0 else None


_START: dict = {}
_NOISE: dict = {}


def _noise(rows: int) -> np.ndarray:
    """The standard normal draw ``(rows,)`` of the first-order error estimate: the one of
    :meth:`arrl_torch.learn._Factored.first_order_error` (torch's generator, seed 12345), cached per size."""
    if rows not in _NOISE:
        g = torch.Generator().manual_seed(12345)
        _NOISE[rows] = torch.randn(rows, generator=g, dtype=torch.float64, device="cpu").numpy()
        if len(_NOISE) > 64:
            _NOISE.pop(next(iter(_NOISE)))
    return _NOISE[rows]


def _cond_start(q: int) -> np.ndarray:
    """The random start ``(q,)`` of the condition estimate: the one of :func:`arrl_torch.learn._cond_estimate`
    (torch's generator, seed 2024)."""
    if q not in _START:
        g = torch.Generator().manual_seed(2024)
        _START[q] = torch.randn(q, 1, generator=g, dtype=torch.float64, device="cpu").numpy().reshape(q).copy()
        if len(_START) > 64:
            _START.pop(next(iter(_START)))
    return _START[q]


def cond_estimate(RG: np.ndarray, iters: int = 8) -> float:
    """Condition number of the upper triangular ``RG : (q, q)`` (Fortran order; scaled in place): the power
    iteration of :func:`arrl_torch.learn._cond_estimate` (the same start, steps and normalisations), ``inf`` for a
    zero on the diagonal or an overflow."""
    q = RG.shape[-1]
    if not np.all(np.diagonal(RG)):
        return math.inf
    scale = max(float(RG.max()), -float(RG.min()))
    if not math.isfinite(scale):
        return math.inf
    Rt = RG
    Rt *= 1.0 / scale
    x = y = _cond_start(q)                 # (the cached start is never written: dgemv and dtrsv return new arrays)
    # BLAS level 2 directly: x <- R'(R x), y <- R^-1 (R^-T y) (LAPACK's dtrtrs would first scan the diagonal)
    gemv, trsv, nrm2 = blas.dgemv, blas.dtrsv, blas.dnrm2
    with np.errstate(over="ignore", invalid="ignore"):
        for i in range(iters):
            x = gemv(1.0, Rt, gemv(1.0, Rt, x), trans=1)
            y = trsv(Rt, trsv(Rt, y, trans=1))
            if i % 3 == 2 or i == iters - 1:
                y = y / nrm2(y)
        x = x / nrm2(x)
        cond = nrm2(gemv(1.0, Rt, x)) * nrm2(trsv(Rt, y, trans=1))
    return cond if math.isfinite(cond) else math.inf


_CONST: dict = {}


def _consts(n: int, m: int) -> dict:
    """The constants of a problem's size as NumPy arrays (cached per ``(n, m)``, never written): ``fi`` ``(n, n)``
    (the position of entry ``(a, b)`` in the upper-triangle list), ``w_p`` ``(p,)`` (:func:`sym_weights`), ``iab``
    and ``half`` ``(p,)`` (:func:`arrl_torch.linalg._sym_gather`), ``lower`` ``(n^2, p)`` 0/1 (entry ``((a, b), i)``
    is 1 when row ``f + i`` of ``R_D`` is on or above its diagonal in the column of the pair ``(a, b)``,
    ``i <= pos(a, b)``), and ``upper_p``, ``upper_nm`` the 0/1 upper triangles ``(p, p)``, ``(nm, nm)`` (``np.triu``
    costs several times a product with them)."""
    key = (n, m)
    c = _CONST.get(key)
    if c is None:
        p, nm = n * (n + 1) // 2, n * m
        pos = _full_index(n, "cpu").numpy()
        iab, half = (z.numpy() for z in _sym_gather(n, "cpu", torch.float64))
        c = dict(fi=pos.reshape(n, n), w_p=_sym_weights_cached(n, torch.float64, torch.device("cpu")).numpy(),
                 iab=iab, half=half, lower=(np.arange(p)[None, :] <= pos[:, None]).astype(np.float64),
                 upper_p=np.triu(np.ones((p, p))), upper_nm=np.triu(np.ones((nm, nm))))
        _CONST[key] = c
        if len(_CONST) > 16:
            _CONST.pop(next(iter(_CONST)))
    return c


class Single:
    """The factored solver of one problem (Algorithm 1 or the reduced ARRL: the fixed block is ``dxx``, ``f = p``)
    on NumPy views; the arrays and their roles are those of :class:`arrl_torch.learn._Factored`.

    The K-problem (rows ``f:`` of ``R_D``, ``(p + nm) x nm``) has a constant part: its last ``nm`` rows (the rows of
    the ``Ixu`` columns of ``R_D``) hold no ``Ixx`` coefficient (``R_D`` is upper triangular), so there the matrix
    is the constant ``C0 = -2 (R U_i')`` block and the right-hand side is zero. ``C0`` is factored once
    (``C0 = Q0 T0``); each iteration factors only the stacked ``[[T0, 0], [X_k, r_k]]`` (``X_k`` the
    ``p x nm`` rows that change with ``K_k``) by LAPACK's triangular-pentagonal QR (``dtpqrt``): the same
    least-squares problem (``Q0'`` leaves the zero right-hand side zero) in about two thirds of the flops of a
    QR of the whole K-problem."""

    def __init__(self, data, R: torch.Tensor, algorithm: str):
        n, m = data.n, data.m
        p, nm = n * (n + 1) // 2, n * m
        self.n, self.m, self.p, self.f, self.nm = n, m, p, p, nm
        U = data.Ixu + data.Ixpsi if (algorithm == "reduced" and data.Ixpsi is not None) else data.Ixu
        self.c = c = _consts(n, m)
        self.blocks = B = [z.detach().numpy() for z in (data.dxx, data.Ixx, U.flatten(-2))]
        self.L, self.d = L_, d = B[0].shape[0], 2 * p + nm
        f = p
        self.ok = L_ >= d
        if not self.ok:
            return
        # D = [dxx * w, Ixx, Ixu] written column-major into the buffer that LAPACK factors in place (no copy of D
        # in geqrf), by NumPy (its transposing copies took two thirds of torch's time); the blocks are kept for the
        # error estimate (the scale of each row's error).
        D = torch.empty(d, L_, dtype=torch.float64, device="cpu").mT                  # (L, d), column-major
        Dn = D.numpy()
        np.multiply(B[0], c["w_p"], out=Dn[:, :p])
        Dn[:, p:2 * p] = B[1]
        Dn[:, 2 * p:] = B[2]
        # (the finiteness test of the data fields it is built from, which the fast validation left to this path)
        self.ok = math.isfinite(float(D.sum()))
        if not self.ok:
            return
        tau = torch.empty(d, dtype=torch.float64, device="cpu")
        hh, tau = torch.geqrf(D, out=(D, tau))
        self.H, self.tau = hh.numpy(), tau.numpy()                            # (L, d) Fortran order, (d,)
        H = self.H
        self.R = Rn = _np(R)
        self.fi = c["fi"]
        fi = self.fi.reshape(n * n)
        # W (the P-coefficients of K_k's rows; the torch solver keeps -W) on the top rows :f and on the rows
        # f:f + p of R_D (below them it is zero). On the rows f:f + p as (n^2, p): whole rows of the transposed block
        # gathered, the reflectors below R_D's diagonal zeroed by a 0/1 mask; the products with it carry the sign
        # on their small factor (exact: the same sums as the torch solver's).
        GT = H[:f + p, f:f + p].T                                             # (p, f + p), rows contiguous
        # The top rows' W is used in products with a vector, v' W_top = fold(v)' GT[:, :f] (fold: the symmetric
        # pairs' sums, _fold), so it is kept as that view of H (its n^2 rows would double the working set of the
        # iterations, which then no longer fits in the core's cache with the rest).
        self.GTt = GT[:, :f]                                                  # (p, f), above the diagonal
        self.Wb = np.take(GT[:, f:], fi, axis=0)                              # (n^2, p)
        np.multiply(self.Wb, c["lower"], out=self.Wb)
        self.Wm_b = self.Wb.reshape(n, n * p)
        # -2 (R U_i')[c, d'] for every row i of R_D: Y[(i, d'), c] = (R_D[i, Ixu(d', :)] R')[c]
        Y = (H[:d, f + p:].reshape(d * n, m) @ Rn.T).reshape(d, n, m)        # (rows d, n, m)
        Y[f + p:] = (H[f + p:d, f + p:] * c["upper_nm"]).reshape(nm, n, m) @ Rn.T  # (R_D's diagonal block: no reflectors)
        # As (m, n * rows) with columns (d', i), for rows :f (top) and f:f + p (the changing K-problem rows); and the
        # constant rows f + p:, as the (nm, nm) matrix C0[j, (c, d')].
        self.C_Ut = -2 * Y[:f].transpose(2, 1, 0).reshape(m, n * f)
        self.C_Ub = -2 * Y[f:f + p].transpose(2, 1, 0).reshape(m, n * p)
        C0 = -2 * Y[f + p:].transpose(0, 2, 1).reshape(nm, m * n)
        # Back-substitution: G2 k = 2 R_D[:f, Ixu] vec(K_{k+1}' R), G2[i, (c, d')] = 2 Y[i, d', c]
        self.G2 = 2 * Y[:f].transpose(0, 2, 1).reshape(f, m * n)
        self.RF = np.multiply(H[:f, :f], c["upper_p"], out=np.empty((f, f), order="F"))  # R_D[:f, :f], zero below
        q0, t0, _, info = lapack.dgeqrf(np.asfortranarray(C0))
        _lapack_ok(info, "dgeqrf")
        self.Q0 = (q0, t0)
        self.T0 = np.zeros((nm + 1, nm + 1), order="F")                       # [[T0, 0], [0, 0]]
        np.multiply(q0, c["upper_nm"], out=self.T0[:nm, :nm])
        self.C0 = C0
        self.nb = min(16, nm + 1)
        self._entry = None

    def _fold(self, v: np.ndarray) -> np.ndarray:
        """``(p,)``: the sums of ``v : (n^2,)`` (or ``(n, n)``) over the entries ``(a, b)`` and ``(b, a)`` of each symmetric pair
        (``v[(a, a)]`` on the diagonal), so that ``v' W = fold(v)' W_p`` for the rows ``W[(a, b)] = W_p[pos(a, b)]``."""
        n = self.n
        V = v.reshape(n, n)
        return (V + V.T).reshape(n * n)[self.c["iab"]] * self.c["half"]

    def entry(self, K: np.ndarray, Q: np.ndarray):
        """The changing rows of the K-problem at ``K_k = K`` (kept for the last ``K``): ``[X_k, r_k]`` ``(p, nm + 1)``
        (Fortran order), ``vec(Q_k)`` ``(n^2,)`` (the top rows' right-hand side is ``r_top = -W_top' vec(Q_k)``),
        ``R K`` and a dict for its factorisation."""
        e = self._entry
        if e is not None and e[0] is K:
            return e
        n, m, nm, p = self.n, self.m, self.nm, self.p
        RK = self.R @ K
        buf = np.empty((nm + 1) * p)
        At = buf[:nm * p].reshape(m, n * p)
        np.matmul(-2 * RK, self.Wm_b, out=At)                                # C - 2 (R K_k) W
        At += self.C_Ub
        qf = (Q + K.T @ RK).reshape(n * n)
        np.matmul(-qf, self.Wb, out=buf[nm * p:])                             # -vec(Q_k)' W
        Xr = buf.reshape(nm + 1, p).T                                          # (p, nm + 1), Fortran order
        e = (K, Xr, qf, RK, {})
        self._entry = e
        return e

    def _qr(self, e):
        """``(R, V, T)``: the triangular factor ``(nm + 1, nm + 1)`` of the K-problem with its right-hand side (``R[:nm,
        nm]`` is ``Q'r``), and the reflectors of ``dtpqrt``."""
        store = e[4]
        if "qr" not in store:
            Ra, V, T, info = lapack.dtpqrt(0, self.nb, self.T0, e[1])
            _lapack_ok(info, "dtpqrt")
            store["qr"] = (Ra, V, T)
        return store["qr"]

    def step(self, K: np.ndarray, Q: np.ndarray):
        """One iteration: ``(P_k, K_{k+1})`` as arrays, or ``None`` when a triangular factor is singular."""
        n, m, nm = self.n, self.m, self.nm
        e = self.entry(K, Q)
        Ra = self._qr(e)[0]
        k = _trs(Ra[:nm, :nm], Ra[:nm, nm])
        if k is None:
            return None
        Kn = k.reshape(m, n)
        y_x = (Kn.T @ e[3]).reshape(n * n)
        # r_top + 2 W_top' vec(K_{k+1}' R K_k) + G2 k, with r_top = -W_top' vec(Q_k): one fold and one product with
        # W_top's p x f rows
        rhs = self._fold(2 * y_x - e[2]) @ self.GTt + self.G2 @ k
        theta = _trs(self.RF, rhs)
        if theta is None:
            return None
        return theta[self.fi], Kn

    def rank_cond(self, K0: np.ndarray, Q: np.ndarray) -> float:
        """Condition estimate of the iteration matrix at ``K0`` from its triangular factor
        ``[[R_D[:p, :p], A_top], [0, qr(A_bot)]]`` (the first iteration's K-problem factor is kept for it)."""
        p, nm = self.p, self.nm
        e = self.entry(K0, Q)
        Ra = self._qr(e)[0]
        q = p + nm
        RG = np.empty((q, q), order="F")
        RG[:p, :p] = self.RF                                                  # (zero below the diagonal)
        RG[p:, :p] = 0.0
        Wm_t = np.take(self.GTt, self.fi, axis=0).reshape(self.n, self.n * p)  # W_top (n^2, f) as (n, n f)
        RG[:p, p:] = (self.C_Ut + (-2 * e[3]) @ Wm_t).reshape(nm, p).T        # A_top (p, nm)
        RG[p:, p:] = Ra[:nm, :nm]                                             # (dtpqrt keeps T0's zeros below it)
        return cond_estimate(RG)

    def residual(self, K: np.ndarray, Q: np.ndarray, K_next: np.ndarray) -> float:
        """Relative least-squares residual of the iteration at ``K_k = K`` solved by ``K_next``."""
        e = self.entry(K, Q)
        Xr, nm = e[1], self.nm
        k = K_next.reshape(nm)
        r = Xr[:, nm]
        nrm2 = blas.dnrm2
        res = math.hypot(nrm2(Xr[:, :nm] @ k - r), nrm2(self.C0 @ k))
        return res / max(math.hypot(nrm2(r), nrm2(self._fold(e[2]) @ self.GTt)), 1e-300)

    def first_order_error(self, K_prev: np.ndarray, K: np.ndarray, P: np.ndarray, Q: np.ndarray,
                          eta: float) -> float:
        """:meth:`arrl_torch.learn._Factored.first_order_error` (the same random draw: torch's generator, seed
        12345)."""
        f, nm, p = self.f, self.nm, self.p
        e = self.entry(K_prev, Q)
        RK = e[3]
        X = Q + K_prev.T @ RK - 2 * RK.T @ K
        w = np.concatenate([P.reshape(-1)[self.c["iab"]], self._fold(X),
                            (-2 * K.T @ self.R).reshape(-1)])                       # (d,)
        # sd_i^2 = sum_j D_ij^2 w_j^2, block by block (D = [dxx * w_p, Ixx, Ixu]): the squares of each block into one
        # buffer of the largest block's size and a matrix-vector product (half the time of a three-operand einsum)
        w2, B, w_p = w * w, self.blocks, self.c["w_p"]
        sq = np.empty(max(b.size for b in B))
        sd2 = np.multiply(B[0], B[0], out=sq[:B[0].size].reshape(B[0].shape)) @ (w2[:p] * w_p * w_p)
        sd2 += np.multiply(B[1], B[1], out=sq[:B[1].size].reshape(B[1].shape)) @ w2[p:2 * p]
        sd2 += np.multiply(B[2], B[2], out=sq[:B[2].size].reshape(B[2].shape)) @ w2[2 * p:]
        sd = np.sqrt(sd2)                                                               # (L,)
        g = (eta * sd * _noise(sd.shape[0])).reshape(-1, 1)
        g, _, info = lapack.dormqr("L", "T", self.H, self.tau, g, lwork=64)             # Q_D' e
        _lapack_ok(info, "dormqr")
        # The K-problem's Q' applied to rows f: of Q_D' e: Q0' on its constant rows, then the dtpqrt reflectors.
        top = np.zeros((nm + 1, 1), order="F")
        top[:nm], _, info = lapack.dormqr("L", "T", self.Q0[0], self.Q0[1], g[f + p:self.d], lwork=64)
        _lapack_ok(info, "dormqr")
        Ra, V, T = self._qr(e)
        top, _, info = lapack.dtpmqrt(0, V, T, top, g[f:f + p], side="L", trans="T")
        _lapack_ok(info, "dtpmqrt")
        dk = _trs(Ra[:nm, :nm], top[:nm, 0])
        if dk is None:
            return math.inf
        return blas.dnrm2(dk) / max(blas.dnrm2(K.reshape(-1)), 1e-300)


def _definite(P: np.ndarray, strict: bool, rtol: float) -> bool:
    """Whether every ``P_k`` of ``P : (k, n, n)`` passes the general path's test: smallest eigenvalue above
    ``rtol`` times the largest absolute one (``strict``), or not below minus that. Certified by one batched
    Cholesky factorisation of ``P_k - c I`` (``strict``, ``c = 1.001 rtol ||P_k||_F``, at least ``rtol`` times the
    largest absolute eigenvalue) or ``P_k + c I`` (``c = 0.999 rtol ||P_k||_F / sqrt(n)``, at most that): the
    margins of the factors 1.001 and 0.999 exceed the factorisation's rounding by three orders of magnitude.
    When it fails, the eigenvalues decide."""
    n = P.shape[-1]
    fro = np.sqrt(np.einsum("kij,kij->k", P, P))
    c = 1.001 * rtol * fro if strict else -0.999 * rtol * fro / math.sqrt(n)
    try:
        np.linalg.cholesky(P - c[:, None, None] * np.eye(n))
        return True
    except np.linalg.LinAlgError:
        pass
    ev = np.linalg.eigvalsh(P)
    lo, hi = ev[:, 0], np.abs(ev[:, -1])
    return not bool(((lo <= rtol * hi) if strict else (lo < -rtol * hi)).any())


def learn_single(data, Q: torch.Tensor, R: torch.Tensor, K0: torch.Tensor, *, algorithm: str, tol: float,
                 max_iter: int, rank_rtol: float, estimate_error: bool, data_err: float, q_definite: bool,
                 stopping, pd_rtol: float, error_safety: float) -> Optional[dict]:
    """The numbers of :func:`arrl_torch.learn.learn` for one regular problem (see the module docstring), with
    its stopping rule (``stopping(delta_k, delta_{k-1}, tol) -> (stop, threshold)``: learn's ``_stopping``),
    definiteness tolerance and error-estimate safety factor; or ``None``: the general path then solves the problem (and reports what this path does not). Returns
    the arrays ``K``, ``P``, ``K_history``, ``P_history``, and ``iterations``, ``converged``, ``residual``,
    ``cond``, ``rank``, ``K_error_estimate`` (None unless ``estimate_error``) and the data error ``eta``."""
    sol = Single(data, R, algorithm)
    if not sol.ok:
        return None
    Qn, K = _np(Q), _np(K0)
    cond = sol.rank_cond(K, Qn)
    if not (cond * rank_rtol < 1e-3):
        return None                                        # near the rank threshold: the exact test is there
    Ks, Ps, nrm2 = [K], [], blas.dnrm2
    P_prev, converged, it, delta_prev = None, False, 0, math.inf
    el_conv = False
    K_in = K
    for it in range(1, max_iter + 1):
        K_in = K
        out = sol.step(K, Qn)
        if out is None:
            return None
        P, K = out
        Ks.append(K)
        Ps.append(P)
        if P_prev is not None:
            num, den = nrm2((P - P_prev).reshape(-1)), nrm2(P.reshape(-1))
            delta = num / max(den, 1e-300)
            stop, threshold = stopping(delta, delta_prev, tol)
            el_conv = delta < threshold
            if stop:
                converged = el_conv = True
                break
            delta_prev = delta
        P_prev = P
    P_hist = np.stack(Ps)                                                     # (k, n, n)
    if not np.isfinite(P_hist).all() or not _definite(P_hist, q_definite, pd_rtol):
        return None                                        # the general path decides (and raises or flags)
    rel = sol.residual(K_in, Qn, K)
    if not (math.isfinite(rel) and bool(np.isfinite(K).all())):
        return None
    eta = max(rel, data_err)
    est = error_safety * sol.first_order_error(K_in, K, P, Qn, eta) if estimate_error else None
    return dict(K=K, P=P, K_history=np.stack(Ks), P_history=P_hist, iterations=it, converged=converged,
                element_converged=el_conv, residual=rel, cond=cond, rank=sol.p + sol.nm, K_error_estimate=est,
                eta=eta)
