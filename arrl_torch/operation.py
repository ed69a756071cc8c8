"""The sampled-data operation phase: the learned gain in feedback, a defence's additions, sensor noise and
the attacks a defence must face (docs/theory.md, section 13).

After exploration the controller samples its sensors every ``dt`` seconds and holds its output (zero-order
hold), so the plant is exactly the discrete system

    x_{k+1} = Ad x_k + Bd (u_k + w_k + zeta_k) + p_k,      Ad = expm(A dt),  Bd = int_0^dt expm(A s) ds B,

with ``u_k = -K ybar_k`` computed from the *reported* measurement ``ybar_k``, ``w_k`` the defender's private
input (a watermark; zero otherwise), ``zeta_k`` the attacker's actuator input and ``p_k`` optional
process noise. The sensors read ``y_k = x_k + v_k`` (white Gaussian ``v_k``). An auxiliary system of a
moving-target defence, when present, is driven by the true plant state,
``xa_{k+1} = Aa_k xa_k + Ma_k x_k``, and read by its own sensors ``ya_k = Ca_k xa_k + va_k``.

Attacks (the attacker controls the actuator channel and every sensor channel; it knows each defence's
structure, never its secret draw):

* :class:`CovertAttack` (Lemma 1 in sampled data): from step ``k_a`` the attacker runs its model
  ``xt_{k+1} = Ad~ xt_k + Bd~ zeta_k`` (``xt_{k_a} = 0``, the ZOH discretisation of its identified
  ``(A~, B~)``) and reports ``ybar_k = y_k - xt_k``. With an exact model ``ybar`` is the attack-free
  measurement exactly. The auxiliary sensors are left untouched: the auxiliary coupling has zero mean,
  so the attacker's best guess of its response to the attack is zero.
* :class:`ReplayAttack` (Mo & Sinopoli, "Secure control against replay attacks", Allerton 2009): the
  attacker records every sensor channel (plant and auxiliary) from step ``k_r`` and from step ``k_a``
  reports the recording in place of the live sensors, ``ybar_{k_a + j} = y_{k_r + j}``, while injecting
  ``zeta``; the recording must be complete before it is replayed (``k_r + T - k_a < k_a``).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Union

import numpy as np
import scipy.linalg
import torch

from ._checks import ShapeError, as_tensor, check_finite, check_matrix, check_square
from .errors import AttackConfigError, ParameterError

__all__ = ["discretize", "AuxiliarySecret", "OperationRecord", "CovertAttack", "ReplayAttack", "simulate_operation"]


def discretize(A, B, dt: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Zero-order-hold discretisation ``(Ad, Bd)`` of ``x' = A x + B u`` at period ``dt``.

    ``expm([[A, B], [0, 0]] dt) = [[Ad, Bd], [0, I]]`` (Van Loan), by scipy's ``expm`` (torch's matrix
    exponential is less accurate on small matrices, see :mod:`arrl_torch.detect`). Not differentiable.

    Parameters
    ----------
    A : (n, n) tensor, B : (n, m) tensor, dt : float > 0

    Returns
    -------
    Ad : (n, n) tensor, Bd : (n, m) tensor, dtype and device of ``A``
    """
    A = as_tensor(A, "A")
    B = as_tensor(B, "B", dtype=A.dtype, device=A.device)
    check_square(A, "A")
    check_matrix(B, "B", rows=A.shape[-1])
    if A.dim() != 2 or B.dim() != 2:
        raise ShapeError(f"A, B: expected unbatched (n, n) and (n, m) matrices, got {tuple(A.shape)}, {tuple(B.shape)}")
    check_finite(A, "A")
    check_finite(B, "B")
    if not dt > 0:
        raise ParameterError(f"dt: expected a sample period > 0, got {dt}")
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A.detach().cpu().numpy(), B.detach().cpu().numpy()
    E = scipy.linalg.expm(M * dt)
    return (torch.as_tensor(E[:n, :n], dtype=A.dtype, device=A.device),
            torch.as_tensor(E[:n, n:], dtype=A.dtype, device=A.device))


@dataclass
class AuxiliarySecret:
    """One draw of a moving-target defence's auxiliary system, held over segments of ``hold`` steps.

    Attributes
    ----------
    Aa : (runs, J, p, p) tensor, Ma : (runs, J, p, n) tensor, Ca : (runs, J, q, p) tensor; segment ``j``
        covers steps ``j * hold .. (j + 1) * hold - 1``
    hold : int, steps per segment
    sigma : float, auxiliary sensor noise standard deviation
    """

    Aa: torch.Tensor
    Ma: torch.Tensor
    Ca: torch.Tensor
    hold: int
    sigma: float

    def at(self, k: int):
        j = min(k // self.hold, self.Aa.shape[-3] - 1)
        return self.Aa[:, j], self.Ma[:, j], self.Ca[:, j]


@dataclass
class OperationRecord:
    """The operation phase, ``T`` steps from ``t[0]``.

    Attributes
    ----------
    t : (T + 1,) tensor, sample times
    x : (runs, T + 1, n) tensor, true plant state
    y : (runs, T + 1, n) tensor, reported plant measurement (what the controller and the detector see)
    u : (runs, T, m) tensor, controller output ``-K ybar_k``
    w : (runs, T, m) tensor, the defender's private input (zeros without a watermark)
    zeta : (runs, T, m) tensor, the attacker's input
    x_tilde : (runs, T + 1, n) tensor, the covert attacker's model state (zeros otherwise)
    ya : (runs, T + 1, q) tensor or None, reported auxiliary measurement
    xa : (runs, T + 1, p) tensor or None, true auxiliary state
    dt : float
    """

    t: torch.Tensor
    x: torch.Tensor
    y: torch.Tensor
    u: torch.Tensor
    w: torch.Tensor
    zeta: torch.Tensor
    x_tilde: torch.Tensor
    ya: Optional[torch.Tensor]
    xa: Optional[torch.Tensor]
    dt: float

    def cost(self, Q, R, window=None) -> torch.Tensor:
        """``sum_k (x_k'Q x_k + v_k'R v_k) dt`` over the steps ``k`` with ``t_k`` in ``window`` (default all),
        ``v = u + w + zeta`` the plant input: (runs,) tensor."""
        Q = as_tensor(Q, "Q", dtype=self.x.dtype, device=self.x.device)
        R = as_tensor(R, "R", dtype=self.x.dtype, device=self.x.device)
        tk = self.t[:-1]
        if window is None:
            mask = torch.ones_like(tk, dtype=torch.bool)
        else:
            mask = (tk >= window[0] - 1e-9) & (tk < window[1] - 1e-9)
        x = self.x[:, :-1][:, mask]
        v = (self.u + self.w + self.zeta)[:, mask]
        return (torch.einsum("rki,ij,rkj->r", x, Q, x) + torch.einsum("rki,ij,rkj->r", v, R, v)) * self.dt


def _samples(zeta, T: int, m: int, dtype, device) -> torch.Tensor:
    z = as_tensor(zeta, "zeta", dtype=dtype, device=device)
    if z.dim() not in (2, 3) or z.shape[-2:] != (T, m):
        raise ShapeError(f"zeta: expected shape (T, m) or (runs, T, m) = (.., {T}, {m}), got {tuple(z.shape)}")
    return z


@dataclass
class CovertAttack:
    """The covert attack of Lemma 1 on the attacker's discretised model (module docstring).

    Attributes
    ----------
    Ad_tilde : (n, n) tensor, Bd_tilde : (n, m) tensor, the attacker's ZOH model (:func:`discretize` of its
        ``(A~, B~)``)
    zeta : (T, m) or (runs, T, m) tensor, the attack input at every step (zero before ``start``)
    start : int, first attacked step ``k_a``
    """

    Ad_tilde: torch.Tensor
    Bd_tilde: torch.Tensor
    zeta: torch.Tensor
    start: int


@dataclass
class ReplayAttack:
    """Record every sensor channel from step ``record_start``, report the recording from step ``start``
    (module docstring) while injecting ``zeta``.

    Attributes
    ----------
    zeta : (T, m) or (runs, T, m) tensor
    start : int, first replayed step ``k_a``
    record_start : int, first recorded step ``k_r``; the recording must end before it is needed:
        ``record_start + (T + 1 - start) <= start``
    """

    zeta: torch.Tensor
    start: int
    record_start: int


def simulate_operation(Ad, Bd, K, x_start, n_steps: int, *, dt: float, t_start: float = 0.0, noise=None,
                       w=None, auxiliary: Optional[AuxiliarySecret] = None, aux_noise=None, process_noise=None,
                       attack: Union[CovertAttack, ReplayAttack, None] = None) -> OperationRecord:
    """Simulate the sampled-data closed loop with a defence's additions and an attack (module docstring).

    Parameters
    ----------
    Ad : (n, n), Bd : (n, m) tensors, the true plant discretised (:func:`discretize`)
    K : (m, n) tensor, the applied gain
    x_start : (n,) or (runs, n) tensor, state at ``t_start``
    n_steps : int, ``T``
    dt : float, sample period; t_start : float, time of step 0
    noise : (runs, T + 1, n) tensor, plant sensor noise ``v`` (default zero, one run)
    w : (runs, T, m) tensor, the defender's private input (watermark), optional
    auxiliary : AuxiliarySecret, optional (moving-target defence)
    aux_noise : (runs, T + 1, q) tensor, auxiliary sensor noise (default zero)
    process_noise : (runs, T, n) tensor, optional
    attack : CovertAttack, ReplayAttack or None

    Returns
    -------
    OperationRecord

    Raises
    ------
    AttackConfigError
        An attack starting outside ``[0, T]`` or a replay that needs samples not recorded yet.
    ShapeError
        Mismatched shapes.
    """
    Ad = as_tensor(Ad, "Ad")
    dtype, device = Ad.dtype, Ad.device
    Bd, K, x_start = (as_tensor(z, nm, dtype=dtype, device=device)
                      for z, nm in ((Bd, "Bd"), (K, "K"), (x_start, "x_start")))
    n, m = Bd.shape
    T = int(n_steps)
    if T < 1:
        raise ParameterError(f"n_steps: expected an integer >= 1, got {n_steps}")
    if K.shape != (m, n):
        raise ShapeError(f"K: expected shape ({m}, {n}), got {tuple(K.shape)}")
    runs = 1
    for z in (noise, w, aux_noise, process_noise):
        if z is not None:
            runs = max(runs, z.shape[0])
    if x_start.dim() == 2:
        runs = max(runs, x_start.shape[0])
    zeros_n = torch.zeros(runs, T + 1, n, dtype=dtype, device=device)
    v = zeros_n if noise is None else as_tensor(noise, "noise", dtype=dtype, device=device).expand(runs, T + 1, n)
    w_given = w is not None
    w = torch.zeros(runs, T, m, dtype=dtype, device=device) if w is None else \
        as_tensor(w, "w", dtype=dtype, device=device).expand(runs, T, m)
    zeta = torch.zeros(runs, T, m, dtype=dtype, device=device)
    k_a = T + 1
    if attack is not None:
        zeta = _samples(attack.zeta, T, m, dtype, device).expand(runs, T, m)
        k_a = int(attack.start)
        if not 0 <= k_a <= T:
            raise AttackConfigError(f"attack.start: expected a step in [0, {T}], got {attack.start}")
        if isinstance(attack, ReplayAttack):
            k_r = int(attack.record_start)
            if k_r < 0 or k_r + (T + 1 - k_a) > k_a:
                raise AttackConfigError(f"attack.record_start = {k_r}: the replay of steps {k_a}..{T} needs the "
                                        f"recording of steps {k_r}..{k_r + T - k_a}, which must end before {k_a}")
        elif not isinstance(attack, CovertAttack):
            raise TypeError(f"attack: expected CovertAttack, ReplayAttack or None, got {type(attack).__name__}")
    x = x_start.expand(runs, n).clone()
    xt = torch.zeros(runs, n, dtype=dtype, device=device)
    aux = auxiliary
    if aux is not None:
        p, q = aux.Aa.shape[-1], aux.Ca.shape[-2]
        xa = torch.zeros(runs, p, dtype=dtype, device=device)
        va = torch.zeros(runs, T + 1, q, dtype=dtype, device=device) if aux_noise is None else \
            as_tensor(aux_noise, "aux_noise", dtype=dtype, device=device).expand(runs, T + 1, q)
    xs, ys, us, xts, yas, xas = [], [], [], [], [], []
    mv = lambda M, z: (M @ z.unsqueeze(-1)).squeeze(-1)           # noqa: E731  (batched matrix-vector)
    # The loop is per step, so every tensor op counts: the transposes are taken once, the per-step slices come
    # from one unbind, and the plant input skips the additions of inputs that are zero by construction (no
    # watermark, no attack: adding exact zeros changes no bit of the result).
    KT, AdT, BdT = K.T, Ad.T, Bd.T
    covert = isinstance(attack, CovertAttack)
    if covert:
        AtT, BtT = attack.Ad_tilde.T, attack.Bd_tilde.T
    v_k = v.unbind(1)
    w_k = w.unbind(1) if w_given else None
    zeta_k = zeta.unbind(1) if attack is not None else None
    p_k = process_noise.unbind(1) if process_noise is not None else None
    for k in range(T + 1):
        y = x + v_k[k]
        ya = None
        if aux is not None:
            Aa, Ma, Ca = aux.at(k)
            ya = mv(Ca, xa) + va[:, k]
        if k >= k_a:
            if covert:
                y = y - xt
            else:                                               # replay: the recorded sensors
                j = attack.record_start + (k - k_a)
                y = ys[j]
                if aux is not None:
                    ya = yas[j]
        xs.append(x)
        ys.append(y)
        xts.append(xt)
        if aux is not None:
            yas.append(ya)
            xas.append(xa)
        if k == T:
            break
        u = -(y @ KT)
        us.append(u)
        b = u
        if w_k is not None:
            b = b + w_k[k]
        if zeta_k is not None:
            b = b + zeta_k[k]
        x_next = x @ AdT + b @ BdT
        if p_k is not None:
            x_next = x_next + p_k[k]
        if covert and k >= k_a:
            xt = xt @ AtT + zeta_k[k] @ BtT
        if aux is not None:
            xa = mv(Aa, xa) + mv(Ma, x)
        x = x_next
    t = t_start + dt * torch.arange(T + 1, dtype=dtype, device=device)
    st = lambda zs: torch.stack(zs, 1)                           # noqa: E731
    return OperationRecord(t, st(xs), st(ys), st(us), w, zeta, st(xts), st(yas) if aux is not None else None,
                           st(xas) if aux is not None else None, float(dt))
