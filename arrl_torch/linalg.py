"""Linear algebra in torch: symmetric reduction, vec, Lyapunov, CARE and LQR.

Conventions
-----------
* ``vec`` stacks **columns** (the paper's convention): ``vec(M)[j*r + i] = M[i, j]`` for ``M : (r, c)``.
  Identity used: ``vec(A X B) = (B' (x) A) vec(X)``.
* The symmetric reduction of ``x (x) x`` keeps the ``p = n(n+1)/2`` products ``x_a x_b`` with
  ``a <= b`` in ``torch.triu_indices(n, n)`` order (row-major upper triangle). Then for symmetric
  ``P``: ``x'Px = sum_{a<=b} (2 - delta_ab) P_ab x_a x_b``.

All functions are batched over leading dimensions and differentiable. Derivations: docs/theory.md, section 1
(Lyapunov, CARE, implicit gradients, Kleinman) and the conventions at its top. Differences from
python-control are listed in the README, section "Conventions".
"""
from __future__ import annotations

import warnings
from typing import NamedTuple

import torch

from ._checks import (ConvergenceError, StabilityError, _batch_indices, as_tensor, check_count,
                      check_finite, check_hurwitz_input, check_matrix, check_square, check_weights,
                      broadcast_batch)
from .errors import ParameterError
from ._checks import broadcast_shapes

__all__ = ["vec", "unvec", "sym_pairs", "sym_quad", "sym_weights", "sym_to_full", "full_to_sym", "lyap_cost",
           "lyap", "care", "lqr", "kleinman", "LQRSolution", "CARESolution", "is_hurwitz"]


def vec(M: torch.Tensor) -> torch.Tensor:
    """Column-stacking vec. ``M : (*batch, r, c)`` -> ``(*batch, r*c)``."""
    return M.transpose(-1, -2).reshape(*M.shape[:-2], M.shape[-1] * M.shape[-2])


def unvec(v: torch.Tensor, rows: int, cols: int) -> torch.Tensor:
    """Inverse of :func:`vec`. ``v : (*batch, rows*cols)`` -> ``(*batch, rows, cols)``."""
    return v.reshape(*v.shape[:-1], cols, rows).transpose(-1, -2)


_PAIRS: dict = {}


def sym_pairs(n: int, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Row and column indices ``(a, b)``, ``a <= b``, of the ``n(n+1)/2`` symmetric pairs."""
    key = (n, str(device))
    if key not in _PAIRS:
        iu = torch.triu_indices(n, n, device=device)
        _PAIRS[key] = (iu[0], iu[1])
    return _PAIRS[key]


def sym_quad(x: torch.Tensor) -> torch.Tensor:
    """Products ``x_a x_b`` for ``a <= b``, row-major (the order of :func:`sym_pairs`). ``x : (*batch, n)`` ->
    ``(*batch, n(n+1)/2)``."""
    n = x.shape[-1]
    if 0 < n <= 32:
        # Row a of the triangle is x_a times the slice x_{a:}: n products and one concatenation, the same products
        # as gathering x_a and x_b by index, which tensor indexing does element by element (for a batch of 1024
        # trajectories of 201 states, n = 6, about twice as long). (No out= products: forward-mode AD and
        # vmap do not take them.)
        return torch.cat([x[..., a:a + 1] * x[..., a:] for a in range(n)], -1)
    a, b = sym_pairs(n, x.device)
    return x[..., a] * x[..., b]


def sym_weights(n: int, *, dtype=torch.float64, device=None) -> torch.Tensor:
    """Weights ``2 - delta_ab`` of the symmetric pairs, ``(n(n+1)/2,)``."""
    a, b = sym_pairs(n, device)
    return torch.where(a == b, 1.0, 2.0).to(dtype)


def sym_to_full(s: torch.Tensor, n: int) -> torch.Tensor:
    """Symmetric matrix from its upper-triangle entries. ``(*batch, p)`` -> ``(*batch, n, n)``."""
    return s[..., _full_index(n, s.device)].reshape(*s.shape[:-1], n, n)


_GATHER: dict = {}
_SYMW: dict = {}


def _sym_weights_cached(n: int, dtype, device) -> torch.Tensor:
    """:func:`sym_weights` (cached per size, dtype and device; never written to)."""
    key = (n, dtype, str(device))
    if key not in _SYMW:
        _SYMW[key] = sym_weights(n, dtype=dtype, device=device)
    return _SYMW[key]


def _sym_gather(n: int, device, dtype):
    """Flat indices ``a n + b`` of the symmetric pairs and the weights ``1/2`` (diagonal) or ``1`` (cached)."""
    key = (n, str(device), dtype)
    if key not in _GATHER:
        a, b = sym_pairs(n, device)
        _GATHER[key] = (a * n + b, torch.where(a == b, 0.5, 1.0).to(dtype))
    return _GATHER[key]


_FULL: dict = {}


def _full_index(n: int, device) -> torch.Tensor:
    # Position in the upper-triangle list of entry (i, j) of an n x n symmetric matrix, row-major.
    key = (n, str(device))
    if key not in _FULL:
        a, b = sym_pairs(n, device)
        pos = torch.empty(n, n, dtype=torch.long, device=device)
        k = torch.arange(a.numel(), device=device)
        pos[a, b] = k
        pos[b, a] = k
        _FULL[key] = pos.reshape(-1)
    return _FULL[key]


def full_to_sym(M: torch.Tensor) -> torch.Tensor:
    """Upper-triangle entries of ``M : (*batch, n, n)`` -> ``(*batch, p)`` (no symmetrisation)."""
    a, b = sym_pairs(M.shape[-1], M.device)
    return M[..., a, b]


def _lyap_operator(A: torch.Tensor) -> torch.Tensor:
    # Row-major vec here (internal): (A'X + XA)[i, j] = sum_k A[k, i] X[k, j] + sum_l X[i, l] A[l, j].
    n = A.shape[-1]
    eye = torch.eye(n, dtype=A.dtype, device=A.device)
    L = torch.einsum("...ki,jl->...ijkl", A, eye) + torch.einsum("ik,...lj->...ijkl", eye, A)
    return L.reshape(*A.shape[:-2], n * n, n * n)


def lyap_cost(A: torch.Tensor, Q: torch.Tensor) -> torch.Tensor:
    """Solve ``A'X + XA + Q = 0`` (the policy-evaluation form; ``control.lyap(A', Q)``).

    For Hurwitz ``A``, ``X = int_0^inf e^{A't} Q e^{At} dt`` is the cost matrix of ``x' = A x`` under the
    running cost ``x'Qx``: ``int_0^inf x'Qx dt = x(0)' X x(0)``. Kleinman's policy evaluation is
    ``P_k = lyap_cost(A - B K_k, Q + K_k' R K_k)`` (docs/theory.md, section 1).

    Parameters
    ----------
    A : (*batch, n, n) tensor
    Q : (*batch, n, n) tensor

    Returns
    -------
    X : (*batch, n, n) tensor (symmetrised when ``Q`` is exactly symmetric)

    Notes
    -----
    Solved as one ``n^2 x n^2`` linear system per batch element (fine up to ``n`` of about 60), so it is
    differentiable in ``A`` and ``Q`` by ordinary autograd. python-control's ``lyap(A, Q)`` solves the
    other form, ``A X + X A' + Q = 0``; ``lyap_cost(A.mT, Q)`` is that.
    """
    A = as_tensor(A, "A")
    Q = as_tensor(Q, "Q", dtype=A.dtype, device=A.device)
    check_square(A, "A")
    check_square(Q, "Q", A.shape[-1])
    broadcast_batch([A.shape[:-2], Q.shape[:-2]], ["A", "Q"])
    check_finite(A, "A", core=2)
    check_finite(Q, "Q", core=2)
    return _lyap_solve(A, Q)


def _lyap_solve(A: torch.Tensor, Q: torch.Tensor) -> torch.Tensor:
    # A'X + XA + Q = 0 without validation (internal callers pass checked tensors).
    n = A.shape[-1]
    batch = broadcast_shapes(A.shape[:-2], Q.shape[:-2])
    L = _lyap_operator(A).expand(*batch, n * n, n * n)
    rhs = -Q.expand(*batch, n, n).reshape(*batch, n * n, 1)
    X = torch.linalg.solve(L, rhs).reshape(*batch, n, n)
    return 0.5 * (X + X.transpose(-1, -2)) if _is_sym(Q) else X


def lyap(A: torch.Tensor, Q: torch.Tensor) -> torch.Tensor:
    """Deprecated: use :func:`lyap_cost` (same equation, ``A'X + XA + Q = 0``).

    This name is shared with ``control.lyap``, which solves ``A X + X A' + Q = 0`` (the transpose form);
    it keeps its old meaning and warns, so that no caller silently gets the other equation.
    """
    warnings.warn("arrl_torch.lyap is deprecated: it solves A'X + XA + Q = 0, whereas control.lyap(A, Q) "
                  "solves A X + X A' + Q = 0. Use arrl_torch.lyap_cost(A, Q) for this equation "
                  "(lyap_cost(A.mT, Q) for python-control's)", DeprecationWarning, stacklevel=2)
    return lyap_cost(A, Q)


def _is_sym(Q: torch.Tensor) -> bool:
    return bool(torch.allclose(Q.detach(), Q.detach().transpose(-1, -2), rtol=0, atol=0))


def is_hurwitz(A: torch.Tensor) -> torch.Tensor:
    """``(*batch,)`` bool: all eigenvalues of ``A : (*batch, n, n)`` have negative real part.

    Raises
    ------
    ShapeError
        ``A`` is not ``(*batch, n, n)``.
    NonFiniteError
        ``A`` has a NaN or infinite entry (named by batch index; never passed to the eigenvalue routine).
    """
    A = as_tensor(A, "A")
    check_hurwitz_input(A, "A")
    return _hurwitz(A)


def _hurwitz(A: torch.Tensor) -> torch.Tensor:
    # Internal: A already validated (finite). Non-finite input must never reach LAPACK's eigvals.
    return torch.linalg.eigvals(A.detach()).real.amax(-1) < 0


class LQRSolution(NamedTuple):
    """Result of :func:`lqr`, in the order of ``control.lqr``'s ``(K, S, E)``.

    K : (*batch, m, n) tensor, the gain (``u = -K x``)
    P : (*batch, n, n) tensor, the stabilising CARE solution (python-control's ``S``)
    poles : (*batch, n) complex tensor, eigenvalues of ``A - BK`` (python-control's ``E``), detached
    """

    K: torch.Tensor
    P: torch.Tensor
    poles: torch.Tensor


class CARESolution(NamedTuple):
    """Result of :func:`care`, the order and meaning of ``control.care``'s ``(X, L, G)``.

    X : (*batch, n, n) tensor, the stabilising solution of ``A'X + XA - X B R^-1 B' X + Q = 0``
    L : (*batch, n) complex tensor, eigenvalues of ``A - B G`` (detached)
    G : (*batch, m, n) tensor, ``R^-1 B' X`` (the LQR gain)
    """

    X: torch.Tensor
    L: torch.Tensor
    G: torch.Tensor


def _care_residual(P, A, B, Q, Rinv):
    PB = P @ B
    return A.transpose(-1, -2) @ P + P @ A - PB @ Rinv @ PB.transpose(-1, -2) + Q


def _care_x(A, B, Q, R, *, newton_steps: int = 50, tol: float = 1e-14) -> torch.Tensor:
    """Validated, broadcast stabilising CARE solution ``X`` with implicit-function gradients."""
    check_square(A, "A")
    n = A.shape[-1]
    check_matrix(B, "B", rows=n, what=f"(*batch, {n}, m)")
    m = B.shape[-1]
    for M, nm in ((A, "A"), (B, "B")):
        check_finite(M, nm, core=2)
    check_weights(Q, R, n, m)
    batch = broadcast_batch([A.shape[:-2], B.shape[:-2], Q.shape[:-2], R.shape[:-2]], ["A", "B", "Q", "R"])
    A, B = A.expand(*batch, n, n), B.expand(*batch, n, m)
    Q, R = Q.expand(*batch, n, n), R.expand(*batch, m, m)
    Rinv = torch.linalg.inv(R)
    with torch.no_grad():
        Ad, Bd, Qd, Rid = A.detach(), B.detach(), Q.detach(), Rinv.detach()
        S = Bd @ Rid @ Bd.transpose(-1, -2)
        H = torch.cat([torch.cat([Ad, -S], -1), torch.cat([-Qd, -Ad.transpose(-1, -2)], -1)], -2)
        lam, V = torch.linalg.eig(H)
        if bool((lam.real.abs() < 1e-10 * (1 + lam.abs())).any()):
            raise StabilityError("care: the Hamiltonian has eigenvalues on the imaginary axis; (A, B) is not "
                                 "stabilisable or (Q, A) has an undamped unobservable mode, no stabilising "
                                 "solution exists")
        idx = torch.argsort(lam.real, dim=-1)[..., :n]
        Vs = torch.gather(V, -1, idx.unsqueeze(-2).expand(*batch, 2 * n, n))
        X1, X2 = Vs[..., :n, :], Vs[..., n:, :]
        Pt, info = torch.linalg.solve_ex(X1.transpose(-1, -2), X2.transpose(-1, -2))
        cond = torch.linalg.cond(X1)
        singular = (info != 0) | ~torch.isfinite(cond) | (cond > 1e14)
        if bool(singular.any()):
            raise StabilityError("lqr/care: the stable invariant subspace of the Hamiltonian is not a graph "
                                 "(singular basis); (A, B) is not stabilisable, no stabilising solution exists"
                                 + (f"; at {_batch_indices(singular)}" if singular.dim() else "")
                                 + " (control.lqr refuses such a pair too)")
        P = Pt.transpose(-1, -2).real
        P = 0.5 * (P + P.transpose(-1, -2))
        for _ in range(newton_steps):
            K = Rid @ Bd.transpose(-1, -2) @ P
            Ak = Ad - Bd @ K
            Pn = _lyap_solve(Ak, Qd + K.transpose(-1, -2) @ R.detach() @ K)
            delta = torch.linalg.matrix_norm(Pn - P).max() / torch.linalg.matrix_norm(Pn).max().clamp_min(1e-300)
            P = Pn
            if delta < tol:
                break
        if not bool(torch.isfinite(P).all()):
            raise ConvergenceError("care: no finite stabilising solution found")
        Acl = Ad - Bd @ Rid @ Bd.transpose(-1, -2) @ P
        _check_stabilising(Acl, P)
    if not (A.requires_grad or B.requires_grad or Q.requires_grad or R.requires_grad):
        return P
    # One Newton correction with grad: value unchanged (G(P*) ~ 0), derivative = implicit derivative.
    G = _care_residual(P, A, B, Q, Rinv)
    X = _lyap_solve(Acl, -G)  # Acl' X + X Acl = G
    return P - X


def _check_stabilising(Acl: torch.Tensor, P: torch.Tensor) -> None:
    """The CARE result must give a Hurwitz closed loop and a PSD ``P`` (else (A, B) is not stabilisable)."""
    if not bool(torch.isfinite(Acl).all()):
        raise ConvergenceError("care: no finite stabilising solution found; (A, B) may not be stabilisable")
    stable = _hurwitz(Acl)
    ev = torch.linalg.eigvalsh(P)
    psd = ev.amin(-1) >= -1e-9 * ev.abs().amax(-1).clamp_min(1.0)
    bad = ~(stable & psd)
    if bool(bad.any()):
        where = _batch_indices(bad)
        raise StabilityError("lqr/care: no stabilising solution; the closed loop A - B K is not Hurwitz or P is "
                             "not positive semi-definite, so (A, B) is not stabilisable (an unstable mode the "
                             "input cannot reach)" + (f"; at {where}" if where else "")
                             + " (control.lqr refuses such a pair too)")


def care(A, B, Q, R=None, *, newton_steps: int = 50, tol: float = 1e-14) -> CARESolution:
    """Stabilising solution of the CARE ``A'X + XA - X B R^-1 B' X + Q = 0``, as ``control.care``.

    Parameters
    ----------
    A : (*batch, n, n) tensor
    B : (*batch, n, m) tensor
    Q : (*batch, n, n) tensor, symmetric positive semi-definite
    R : (*batch, m, m) tensor, symmetric positive definite; default the identity (as ``control.care``)
    newton_steps : int, maximum Newton-Kleinman polishing steps
    tol : float, relative change of ``X`` at which the polishing stops

    Returns
    -------
    CARESolution
        ``(X, L, G)`` in python-control's order: ``X : (*batch, n, n)``, ``L : (*batch, n)`` the
        closed-loop eigenvalues ``eig(A - B G)`` (complex, detached), ``G = R^-1 B' X : (*batch, m, n)``.

    Raises
    ------
    StabilityError
        No stabilising solution exists (Hamiltonian eigenvalues on the imaginary axis, or the computed
        closed loop is not Hurwitz / ``X`` not PSD: ``(A, B)`` is not stabilisable); names batch indices.
    NonFiniteError, ShapeError, WeightError
        Invalid input (weights are checked per batch element, relative to each element's norm).

    Notes
    -----
    The value comes from the stable invariant subspace of the Hamiltonian matrix, polished by
    Newton-Kleinman steps; both run without autograd. The returned ``X`` is then
    ``X* - L^-1(G(X*))`` with ``G`` the CARE residual evaluated with grad and ``L`` the (detached)
    Lyapunov operator of the closed loop: its value is ``X*`` and its first derivatives are the exact
    implicit-function derivatives of the CARE solution with respect to ``A, B, Q, R``
    (docs/theory.md, section 1).
    """
    A = as_tensor(A, "A")
    B = as_tensor(B, "B", dtype=A.dtype, device=A.device)
    Q = as_tensor(Q, "Q", dtype=A.dtype, device=A.device)
    if R is None:
        check_matrix(B, "B", what="(*batch, n, m)")
        R = torch.eye(B.shape[-1], dtype=A.dtype, device=A.device)
    R = as_tensor(R, "R", dtype=A.dtype, device=A.device)
    X = _care_x(A, B, Q, R, newton_steps=newton_steps, tol=tol)
    G = torch.linalg.solve(R, B.transpose(-1, -2) @ X)
    L = torch.linalg.eigvals((A - B @ G).detach())
    return CARESolution(X, L, G)


def _as_system(sys, what: str):
    """``(A, B)`` of a state-space object (``LinearSystem``, ``control.StateSpace``, anything with ``A``, ``B``)."""
    dt = getattr(sys, "dt", None)
    if dt is not None and dt is not False and dt != 0:
        raise ParameterError(f"{what}: got a discrete-time system (dt = {dt}); lqr designs continuous-time "
                             f"gains only (python-control calls dlqr here)")
    A = as_tensor(sys.A, f"{what}.A")
    B = as_tensor(sys.B, f"{what}.B", dtype=A.dtype, device=A.device)
    return A, B


def _is_system(obj) -> bool:
    return not isinstance(obj, torch.Tensor) and hasattr(obj, "A") and hasattr(obj, "B")


def lqr(A, B=None, Q=None, R=None) -> LQRSolution:
    """Continuous-time LQR, same convention as ``control.lqr``: ``u = -K x``, ``K = R^-1 B' P``.

    Called as ``lqr(A, B, Q, R)`` or, like ``control.lqr(sys, Q, R)``, with a system first:
    ``lqr(sys, Q, R)`` (also ``lqr(sys, Q=Q, R=R)``), where ``sys`` is a
    :class:`~arrl_torch.systems.LinearSystem` or any object with attributes ``A`` and ``B`` (a
    continuous-time ``control.StateSpace``, the grid's ``ReducedLinearModel``).

    Parameters
    ----------
    A : (*batch, n, n) tensor, or a system
    B : (*batch, n, m) tensor (with a system first: ``Q``)
    Q : (*batch, n, n) tensor, symmetric positive semi-definite (with a system first: ``R``)
    R : (*batch, m, m) tensor, symmetric positive definite

    Returns
    -------
    LQRSolution
        ``K : (*batch, m, n)``, ``P : (*batch, n, n)``, ``poles : (*batch, n)`` (eigenvalues of ``A - BK``),
        in the order of python-control's ``(K, S, E)``.

    Raises
    ------
    ParameterError
        Missing weights, a discrete-time system, or a fourth matrix after a system (python-control's
        cross weight ``N``, not supported).
    StabilityError
        ``(A, B)`` is not stabilisable (checked on the result: ``A - BK`` Hurwitz and ``P`` PSD), as
        ``control.lqr`` refuses; the message names the batch indices.
    NonFiniteError, ShapeError, WeightError
        Invalid input, named by argument and batch index.
    """
    if _is_system(A):
        sys = A
        if B is not None:
            if Q is not None and R is not None:
                raise ParameterError("lqr(sys, Q, R, N): the cross weight N is not supported; pass lqr(sys, Q, R)")
            Qw, Rw = B, (Q if Q is not None else R)
        else:
            Qw, Rw = Q, R
        if Qw is None or Rw is None:
            raise ParameterError("lqr(sys, Q, R): expected both weights Q and R after the system")
        A, B = _as_system(sys, "sys")
        Q, R = Qw, Rw
    elif B is None or Q is None or R is None:
        raise ParameterError("lqr: expected lqr(A, B, Q, R) or lqr(sys, Q, R); "
                             f"got A {'and B ' if B is not None else ''}with "
                             f"{sum(z is not None for z in (Q, R))} of the 2 weights")
    A = as_tensor(A, "A")
    B, Q, R = (as_tensor(M, nm, dtype=A.dtype, device=A.device) for M, nm in ((B, "B"), (Q, "Q"), (R, "R")))
    P = _care_x(A, B, Q, R)
    K = torch.linalg.solve(R, B.transpose(-1, -2) @ P)
    poles = torch.linalg.eigvals((A - B @ K).detach())
    return LQRSolution(K, P, poles)


def kleinman(A, B, Q, R, K0, *, iterations: int = 20) -> tuple[torch.Tensor, torch.Tensor]:
    """Model-based Kleinman policy iteration (the reference the data-driven iterates must follow).

    ``P_k = lyap_cost(A - B K_k, Q + K_k' R K_k)``, ``K_{k+1} = R^-1 B' P_k`` (docs/theory.md, section 1).

    Parameters
    ----------
    A : (*batch, n, n) tensor
    B : (*batch, n, m) tensor
    Q, R : weights
    K0 : (*batch, m, n) tensor, with ``A - B K0`` Hurwitz
    iterations : int

    Returns
    -------
    K_history : (*batch, iterations + 1, m, n) tensor, ``K_0 ... K_iterations``
    P_history : (*batch, iterations, n, n) tensor, ``P_0 ... P_{iterations-1}``

    Raises
    ------
    StabilityError
        ``A - B K0`` is not Hurwitz (names the batch indices).
    NonFiniteError, ShapeError, WeightError, ParameterError
        Invalid input (NaN/inf never reaches the eigenvalue routine); ``iterations`` not an integer >= 1.
    """
    A = as_tensor(A, "A")
    B, Q, R, K = (as_tensor(M, nm, dtype=A.dtype, device=A.device)
                  for M, nm in ((B, "B"), (Q, "Q"), (R, "R"), (K0, "K0")))
    iterations = check_count(iterations, "iterations", minimum=1)
    check_square(A, "A")
    n = A.shape[-1]
    check_matrix(B, "B", rows=n, what=f"(*batch, {n}, m)")
    m = B.shape[-1]
    check_matrix(K, "K0", rows=m, cols=n, what=f"(*batch, {m}, {n})")
    broadcast_batch([A.shape[:-2], B.shape[:-2], Q.shape[:-2], R.shape[:-2], K.shape[:-2]],
                    ["A", "B", "Q", "R", "K0"])
    for M, nm in ((A, "A"), (B, "B"), (K, "K0")):
        check_finite(M, nm, core=2)
    check_weights(Q, R, n, m)
    stable = _hurwitz(A - B @ K)
    if not bool(stable.all()):
        where = _batch_indices(~stable)
        raise StabilityError("kleinman: K0 does not stabilise the model (A - B K0 is not Hurwitz)"
                             + (f" at {where}" if where else ""))
    Ks, Ps = [K], []
    for _ in range(iterations):
        P = _lyap_solve(A - B @ K, Q + K.transpose(-1, -2) @ R @ K)
        K = torch.linalg.solve(R, B.transpose(-1, -2) @ P)
        Ps.append(P)
        Ks.append(K)
    return torch.stack(Ks, -3), torch.stack(Ps, -3)
