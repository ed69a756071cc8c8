"""The covert attack of Lemma 1 and the covert attack class: simulation, Gramians, exact best attack and
the attacker's gradient-trained signal (docs/theory.md, section 6; the dual, section 9).

Covert attack
-------------
From ``T_a`` the plant input is ``u + zeta`` and the sensors report ``xbar = x - x~`` with the
attacker's model ``x~' = A~ x~ + B~ zeta``, ``x~(T_a) = 0``; the controller uses ``u = -K xbar``. Then

    xbar' = (A - B K) xbar + (A - A~) x~ + (B - B~) zeta,

the attack-free loop when ``(A~, B~) = (A, B)`` (Lemma 1), a visible residual otherwise.
:func:`simulate_covert_attack` integrates the attacked loop and the attack-free loop together with the
package's RK4 (:func:`~arrl_torch.simulate.odeint_rk4`). RK4 is linear, so the discrete ``xbar`` is the
attack-free one to rounding in the exact-model case, not only to the integrator's accuracy. The attack
is an :class:`~arrl_torch.signals.AttackSignal` (a fixed waveform) or a
:class:`~arrl_torch.signals.FourierAttack` (a member of the attack class below).

Attack class and damage
-----------------------
Over a window of length ``T_window`` the attack is ``zeta = sum c_il e_i phi_l`` in the orthonormal
basis :func:`~arrl_torch.signals.attack_basis`. :func:`attack_gramians` gives the damage and residual
energies as quadratic forms of ``c``; :func:`covert_damage` is the exact best unit-energy attack whose
residual energy stays within ``eps`` (by duality); :func:`train_stealthy_attack` is the attacker's signal
trained by gradient.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Union

import torch

from ._checks import ShapeError, as_tensor, check_finite, check_matrix, check_plant
from ._optim import Adam
from .errors import AttackConfigError, ParameterError
from .signals.attack import AttackSignal, FourierAttack, attack_basis
from .simulate import _is_linear, _lti_rk4_samples, odeint_rk4
from ._checks import broadcast_shapes

__all__ = ["CovertAttackRun", "simulate_covert_attack", "AttackGramians", "attack_gramians", "CovertDamage",
           "covert_damage", "StealthyAttack", "train_stealthy_attack"]

# Times closer than this fraction of dt count as equal (grid alignment of the attack start).
GRID_RTOL = 1e-9
# The dual multiplier's upper bracket is doubled at most this many times.
BRACKET_DOUBLINGS = 200
# The dual multiplier's root search (false position + bisection) stops after at most this many steps.
DUAL_BISECTIONS = 200
# A unit-energy attack is feasible when its residual energy is within this relative margin of eps.
FEASIBLE_RTOL = 1e-9
# The trained attack aims at eps (1 - ATTACK_MARGIN): primal-dual iterates reach the constraint from outside.
ATTACK_MARGIN = 1e-4


@dataclass
class CovertAttackRun:
    """The closed loop ``u = -K xbar`` from ``t_start`` to ``T_end``, attack from ``T_attack``.

    Attributes
    ----------
    t : (T,) tensor, sample times (``t[0] = t_start``)
    x : (*batch, T, n) tensor, actual plant state
    x_tilde : (*batch, T, n) tensor, attacker's internal model state (zero before ``T_attack``)
    xbar : (*batch, T, n) tensor, measured state ``x - x~``
    u : (*batch, T, m) tensor, controller output ``-K xbar``
    zeta : (*batch, T, m) tensor, attack input
    x_attack_free : (*batch, T, n) tensor, the same closed loop without attack (measured = actual)
    u_attack_free : (*batch, T, m) tensor
    T_attack : float or None (no attack)
    """

    t: torch.Tensor
    x: torch.Tensor
    x_tilde: torch.Tensor
    xbar: torch.Tensor
    u: torch.Tensor
    zeta: torch.Tensor
    x_attack_free: torch.Tensor
    u_attack_free: torch.Tensor
    T_attack: Optional[float]

    @property
    def xbar_attack_free(self) -> torch.Tensor:
        return self.x_attack_free

    @property
    def residual(self) -> torch.Tensor:
        """(*batch, T, n) ``r = xbar - xbar_attack_free``, what a detector of the attack-free loop sees."""
        return self.xbar - self.x_attack_free


def _grid_steps(a: float, b: float, dt: float, what: str) -> int:
    k = (b - a) / dt
    if abs(k - round(k)) > GRID_RTOL * max(1.0, abs(k)):
        raise AttackConfigError(f"{what}: {b} s is not on the sample grid {a} + k * {dt} s")
    return int(round(k))


def _attack_on(attack, t_grid: torch.Tensor) -> torch.Tensor:
    """The attack signal at the times ``t_grid : (T,)``, ``(*b, T, m)``: a FourierAttack in one call, any other
    time by time."""
    if isinstance(attack, FourierAttack):
        return attack.on_grid(t_grid)
    return torch.stack(torch.broadcast_tensors(*[attack(t) for t in t_grid]), -2)


def simulate_covert_attack(system, x_start, K, A_tilde, B_tilde, attack: Optional[Union[AttackSignal, FourierAttack]],
                           *, t_start: float, T_end: float, dt: float = 0.01, substeps: int = 2) -> CovertAttackRun:
    """Simulate the feedback phase ``u = -K xbar`` and the covert attack (Lemma 1), differentiably.

    Parameters
    ----------
    system : LinearSystem or any object with ``n``, ``m``, ``f(t, x, v)`` (the true plant;
        :func:`~arrl_torch._checks.check_plant`)
    x_start : (*batch, n) tensor, state at ``t_start`` (end of exploration)
    K : (*batch, m, n) tensor, the gain the controller applies to the measurements
    A_tilde : (*batch, n, n) tensor, B_tilde : (*batch, n, m) tensor, the attacker's model
    attack : AttackSignal, FourierAttack or None; the attack starts at ``attack.start`` with ``x~ = 0``
    t_start, T_end : float, seconds; ``attack.start`` must lie in ``[t_start, T_end)`` on the grid
    dt : float, output sample period
    substeps : int, RK4 steps per sample

    Returns
    -------
    CovertAttackRun on ``T = (T_end - t_start) / dt + 1`` samples. The attack-free loop is the same
    integration without ``zeta`` (it shares the pre-attack segment).

    Raises
    ------
    AttackConfigError
        The attack starts before ``t_start`` (before exploration ends) or not before ``T_end``, or a time
        is off the sample grid.
    ShapeError
        ``x_start``, ``K``, ``A_tilde``, ``B_tilde`` do not match the plant's ``n``, ``m``.
    """
    n, m, dtype, device = check_plant(system)
    x_start = as_tensor(x_start, "x_start", dtype=dtype, device=device)
    K = as_tensor(K, "K", dtype=dtype, device=device)
    A_tilde = as_tensor(A_tilde, "A_tilde", dtype=dtype, device=device)
    B_tilde = as_tensor(B_tilde, "B_tilde", dtype=dtype, device=device)
    if x_start.dim() < 1 or x_start.shape[-1] != n:
        raise ShapeError(f"x_start: expected shape (*batch, {n}), got {tuple(x_start.shape)}")
    check_matrix(K, "K", rows=m, cols=n, what=f"(*batch, {m}, {n})")
    check_matrix(A_tilde, "A_tilde", rows=n, cols=n, what=f"(*batch, {n}, {n})")
    check_matrix(B_tilde, "B_tilde", rows=n, cols=m, what=f"(*batch, {n}, {m})")
    for z, nm in ((x_start, "x_start"), (K, "K"), (A_tilde, "A_tilde"), (B_tilde, "B_tilde")):
        check_finite(z, nm)
    if not (dt > 0) or substeps < 1:
        raise AttackConfigError(f"dt > 0 and substeps >= 1 expected, got dt={dt}, substeps={substeps}")
    if not T_end > t_start:
        raise AttackConfigError(f"T_end: expected T_end > t_start = {t_start} s, got {T_end} s")
    n_total = _grid_steps(t_start, T_end, dt, "T_end")
    if attack is not None:
        if not isinstance(attack, (AttackSignal, FourierAttack)):
            raise TypeError(f"attack: expected AttackSignal, FourierAttack or None, got {type(attack).__name__}")
        if attack.m != m:
            raise ShapeError(f"attack: has {attack.m} channels, the plant has m = {m} inputs")
        if attack.start < t_start - GRID_RTOL * dt:
            raise AttackConfigError(f"attack.start = {attack.start} s is before the end of exploration "
                                    f"t_start = {t_start} s: the attacker's covert attack of Lemma 1 starts after "
                                    f"the gain is learned and applied")
        if attack.start >= T_end:
            raise AttackConfigError(f"attack.start = {attack.start} s is not before T_end = {T_end} s")
        n_pre = _grid_steps(t_start, attack.start, dt, "attack.start")
    else:
        n_pre = n_total
    t_grid = t_start + dt * torch.arange(n_total + 1, dtype=dtype, device=device)

    def Kx(Kb, x):
        return (Kb @ x.unsqueeze(-1)).squeeze(-1)

    def free(t, x):
        return system.f(t, x, -Kx(K, x))

    linear = _is_linear(system)
    h = dt / substeps
    if linear:                   # the same RK4 through its step map (docs/theory.md, section 4)
        Acl = system.A - system.B @ K
        seg_pre = _lti_rk4_samples(Acl, x_start, n_pre, substeps, h)
    else:
        seg_pre = odeint_rk4(free, x_start, t_grid[:n_pre + 1], substeps=substeps)     # (*b, n_pre+1, n)
    if attack is None or n_pre == n_total:
        x_free = seg_pre
        batch = x_free.shape[:-2]
        zeros_n = torch.zeros_like(x_free)
        zeros_m = x_free.new_zeros(*batch, n_total + 1, m)
        u_free = -Kx(K.unsqueeze(-3), x_free)
        return CovertAttackRun(t_grid, x_free, zeros_n, x_free, u_free, zeros_m, x_free, u_free, None)

    t_post = t_grid[n_pre:]
    x_a = seg_pre[..., -1, :]

    def attacked(t, y):
        # y = [x, x~, x_attack_free]: the attacked loop and the attack-free loop in one integration.
        x, xt, xf = y[..., :n], y[..., n:2 * n], y[..., 2 * n:]
        z = attack(t)
        dx = system.f(t, x, z - Kx(K, x - xt))
        dxt = (A_tilde @ xt.unsqueeze(-1)).squeeze(-1) + (B_tilde @ z.unsqueeze(-1)).squeeze(-1)
        dxf = free(t, xf)
        b = broadcast_shapes(dx.shape[:-1], dxt.shape[:-1], dxf.shape[:-1])
        return torch.cat([dx.expand(*b, n), dxt.expand(*b, n), dxf.expand(*b, n)], -1)

    y0 = torch.cat([x_a, torch.zeros_like(x_a), x_a], -1)                                 # x~(T_a) = 0
    if linear:
        # y = [x, x~, x_attack_free]: y' = M y + N zeta, M = [[A-BK, BK, 0], [0, A~, 0], [0, 0, A-BK]], N = [B; B~; 0]
        n_post = n_total - n_pre
        tg = t_post[0] + (h / 2) * torch.arange(2 * n_post * substeps + 1, dtype=dtype, device=device)
        zg = _attack_on(attack, tg)
        BK = system.B @ K
        bM = broadcast_shapes(Acl.shape[:-2], BK.shape[:-2], A_tilde.shape[:-2], B_tilde.shape[:-2])
        ex = lambda Z: Z.expand(*bM, *Z.shape[-2:])                  # noqa: E731
        Z = torch.zeros(*bM, n, n, dtype=dtype, device=device)
        M = torch.cat([torch.cat([ex(Acl), ex(BK), Z], -1), torch.cat([Z, ex(A_tilde), Z], -1),
                       torch.cat([Z, Z, ex(Acl)], -1)], -2)
        N = torch.cat([ex(system.B), ex(B_tilde), torch.zeros(*bM, n, m, dtype=dtype, device=device)], -2)
        y_post = _lti_rk4_samples(M, y0, n_post, substeps, h, N, zg)
    else:
        y_post = odeint_rk4(attacked, y0, t_post, substeps=substeps)
    b = broadcast_shapes(seg_pre.shape[:-2], y_post.shape[:-2])
    pre = seg_pre.expand(*b, *seg_pre.shape[-2:])[..., :-1, :]
    y_post = y_post.expand(*b, *y_post.shape[-2:])
    x = torch.cat([pre, y_post[..., :n]], -2)
    xt = torch.cat([torch.zeros_like(pre), y_post[..., n:2 * n]], -2)
    x_free = torch.cat([pre, y_post[..., 2 * n:]], -2)
    xbar = x - xt
    zeta = _attack_on(attack, t_grid)
    zeta = zeta.expand(*b, *zeta.shape[-2:])
    Ku = K.unsqueeze(-3)
    return CovertAttackRun(t_grid, x, xt, xbar, -Kx(Ku, xbar), zeta, x_free, -Kx(Ku, x_free), attack.start)


@dataclass
class AttackGramians:
    """Quadratic forms of the attack coefficients ``c : (N_c,)``, ``N_c = m (2K+1)``, index ``i (2K+1) + l``
    (input channel ``i``, basis function ``l``).

    H_D : (*batch, N_c, N_c), damage ``int x_att' Q x_att``; H_r : residual energy ``int ||r||^2``;
    tau : (T,) window time grid; Yx, Yr : (*batch, N_c, T, n) responses to the basis signals.
    """

    H_D: torch.Tensor
    H_r: torch.Tensor
    tau: torch.Tensor
    Yx: torch.Tensor
    Yr: torch.Tensor
    T_window: float
    n_harmonics: int


def _simpson(dt: float, T: int, dtype, device=None) -> torch.Tensor:
    if (T - 1) % 2:
        raise ParameterError(f"Simpson's rule needs an even number of steps, got {T - 1}")
    w = torch.ones(T, dtype=dtype, device=device)
    w[1:-1:2], w[2:-1:2] = 4.0, 2.0
    return w * dt / 3


def attack_gramians(A, B, K, A_tilde, B_tilde, Q, *, T_window: float = 5.0, n_harmonics: int = 3,
                    dt: float = 0.01) -> AttackGramians:
    """Damage and residual Gramians of the covert attack class over the attack window.

    Attack-induced dynamics (everything linear, so the attack-free trajectory separates out):
    ``x_att' = A x_att + B (-K r + zeta)``, ``x~' = A~ x~ + B~ zeta``, ``r = x_att - x~`` (the residual
    ``xbar - xbar_attack_free``), ``x_att(T_a) = x~(T_a) = 0``, ``zeta = sum c_il e_i phi_l``
    (:func:`~arrl_torch.signals.attack_basis`: ``int ||zeta||^2 = ||c||^2``). Then ``int x_att'Q x_att = c' H_D c`` and
    ``int ||r||^2 = c' H_r c``. Responses by RK4 (step ``dt``), integrals by Simpson's rule on the same grid.

    Parameters
    ----------
    A : (*b, n, n); B : (*b, n, m); K : (*b, m, n); A_tilde : (*b, n, n); B_tilde : (*b, n, m), the
    attacker's model; Q : (n, n)
    """
    A, B, K, A_tilde, B_tilde = [as_tensor(z, nm) for z, nm in
                                 ((A, "A"), (B, "B"), (K, "K"), (A_tilde, "A_tilde"), (B_tilde, "B_tilde"))]
    n, m = B.shape[-2:]
    steps = int(round(T_window / dt))
    tau = dt * torch.arange(steps + 1, dtype=A.dtype, device=A.device)
    q = 2 * n_harmonics + 1
    batch = broadcast_shapes(A.shape[:-2], B.shape[:-2], K.shape[:-2], A_tilde.shape[:-2], B_tilde.shape[:-2])
    ex = lambda Z: Z.expand(*batch, *Z.shape[-2:])                  # noqa: E731
    top = torch.cat([ex(A - B @ K), ex(B @ K)], -1)
    bot = torch.cat([ex(torch.zeros_like(A_tilde)), ex(A_tilde)], -1)
    M = torch.cat([top, bot], -2)                                   # (*b, 2n, 2n)
    N = torch.cat([ex(B), ex(B_tilde)], -2)                           # (*b, 2n, m)
    # RK4 for the linear, time-invariant M with drive N phi(t) is an affine step map (docs/theory.md, section 4):
    # Xi_{k+1} = Xi_k Phi' + phi(t_k)' D0' + phi(t_k + h/2)' Dh' + phi(t_k + h)' D1', with
    # Phi = I + hM + (hM)^2/2 + (hM)^3/6 + (hM)^4/24 and D0, Dh, D1 the stage weights of the drive pushed
    # through the stages. Rows of Xi are the responses to the N_c basis signals (index i (2K+1) + l).
    d = 2 * n
    eye = torch.eye(d, dtype=A.dtype, device=A.device)
    hM = dt * M
    hM2 = hM @ hM
    hM3 = hM2 @ hM
    Phi = eye + hM + hM2 / 2 + hM3 / 6 + hM3 @ hM / 24
    D0 = (dt / 6) * (eye + hM + hM2 / 2 + hM3 / 4) @ N                # (*b, 2n, m)
    Dh = (dt / 6) * (4 * eye + 2 * hM + hM2 / 2) @ N
    D1 = (dt / 6) * N
    tg = (dt / 2) * torch.arange(2 * steps + 1, dtype=A.dtype, device=A.device)
    phi = attack_basis(tg, T_window, n_harmonics)                    # (2 steps + 1, q)
    # drive of step k for row (i, l): D0[:, i] phi_l(t_k) + Dh[:, i] phi_l(t_k + h/2) + D1[:, i] phi_l(t_k + h)
    drive = (torch.einsum("kl,...di->...ilkd", phi[0:-1:2], D0) + torch.einsum("kl,...di->...ilkd", phi[1::2], Dh)
             + torch.einsum("kl,...di->...ilkd", phi[2::2], D1))
    drive = drive.reshape(*batch, m * q, steps, d)                   # (*b, N_c, steps, 2n)
    PhiT = Phi.transpose(-1, -2).expand(*batch, d, d)
    Xi = torch.zeros(*batch, m * q, d, dtype=A.dtype, device=A.device)
    ys = [Xi]
    for dk in drive.unbind(-2):                                     # unbind: one backward node, not one per step
        Xi = Xi @ PhiT + dk
        ys.append(Xi)
    Y = torch.stack(ys, -2)                                         # (*b, N_c, T, 2n)
    Yx, Yr = Y[..., :n], Y[..., :n] - Y[..., n:]
    w = _simpson(dt, steps + 1, A.dtype, A.device)
    Q = as_tensor(Q, "Q", dtype=A.dtype, device=A.device)
    # the window integrals as one contraction over (time, state) each
    Nc, T = m * q, steps + 1
    wYx = ((Yx @ Q) * w[:, None]).reshape(*batch, Nc, T * n)
    H_D = wYx @ Yx.reshape(*batch, Nc, T * n).transpose(-1, -2)
    Yr_flat = Yr.reshape(*batch, Nc, T * n)
    H_r = (Yr * w[:, None]).reshape(*batch, Nc, T * n) @ Yr_flat.transpose(-1, -2)
    sym = lambda H: 0.5 * (H + H.transpose(-1, -2))                 # noqa: E731
    return AttackGramians(sym(H_D), sym(H_r), tau, Yx, Yr, float(T_window), n_harmonics)


@dataclass
class CovertDamage:
    """Result of :func:`covert_damage`. value : (*b,) (differentiable); c : (*b, N_c) maximiser;
    mu : (*b,) dual multiplier; residual_energy : (*b,) ``c'H_r c``; unconstrained : (*b,) ``lambda_max(H_D)``;
    feasible : (*b,) bool (False: no unit-energy attack of the class stays under eps; value 0)."""

    value: torch.Tensor
    c: torch.Tensor
    mu: torch.Tensor
    residual_energy: torch.Tensor
    unconstrained: torch.Tensor
    feasible: torch.Tensor


def covert_damage(H_D: torch.Tensor, H_r: torch.Tensor, eps: float) -> CovertDamage:
    """Largest damage of a unit-energy attack of the class whose residual energy stays within ``eps``.

    ``d(eps) = max_c c' H_D c  s.t.  c'c = 1,  c' H_r c <= eps``.

    The joint range ``{(c'H_D c, c'H_r c) : ||c|| = 1}`` is convex for ``N_c >= 3`` (Brickman), so the
    Lagrangian dual is exact: ``d(eps) = min_{mu >= 0} lambda_max(H_D - mu H_r) + mu eps``, a convex
    scalar problem solved by bisection on its derivative ``eps - v(mu)' H_r v(mu)`` (``v``: top
    eigenvector). The value is returned as ``v'H_D v - mu (v'H_r v - eps)`` with ``v, mu`` detached: by
    Danskin's theorem its gradient is the gradient of ``d(eps)`` (unique maximiser assumed). Without
    camouflage-induced model error (``H_r = 0``) this is ``lambda_max(H_D)``, the best unconstrained
    unit-energy attack (Lemma 1). If even the least detectable direction has ``c'H_r c > eps`` no covert
    attack exists and the value is 0.
    """
    if not eps > 0:
        raise ParameterError(f"eps: expected a positive residual-energy budget, got {eps}")
    # A model so unstable that its compensation x~ overflows over the window hides nothing: value 0.
    ok = (torch.isfinite(H_D).all(-1).all(-1) & torch.isfinite(H_r).all(-1).all(-1)
          & torch.isfinite(torch.linalg.matrix_norm(H_D.detach()))
          & torch.isfinite(torch.linalg.matrix_norm(H_r.detach())))
    if not bool(ok.all()):
        eye = torch.eye(H_D.shape[-1], dtype=H_D.dtype, device=H_D.device)
        H_D = torch.where(ok[..., None, None], H_D, eye)
        H_r = torch.where(ok[..., None, None], H_r, eye)
    # Scale both forms to unit norm (the problem is invariant: d = s_D max c'(H_D/s_D)c s.t.
    # c'(H_r/s_r)c <= eps/s_r); eigh on forms of norm 1e40 does not converge otherwise.
    s_D = torch.linalg.matrix_norm(H_D.detach()).clamp_min(1e-300)
    s_r = torch.linalg.matrix_norm(H_r.detach()).clamp_min(1e-300)
    out = _covert_damage_scaled(H_D / s_D[..., None, None], H_r / s_r[..., None, None], eps / s_r)
    out.value = out.value * s_D
    out.mu = out.mu * s_D / s_r
    out.residual_energy = out.residual_energy * s_r
    out.unconstrained = out.unconstrained * s_D
    if not bool(ok.all()):
        out.value = torch.where(ok, out.value, out.value * 0)
        out.feasible = out.feasible & ok
        out.unconstrained = torch.where(ok, out.unconstrained, torch.full_like(out.unconstrained, math.inf))
    return out


def _covert_damage_scaled(H_D: torch.Tensor, H_r: torch.Tensor, eps: torch.Tensor) -> CovertDamage:
    """:func:`covert_damage` on forms of unit norm; ``eps : (*b,)`` tensor."""
    Hd, Hr = H_D.detach(), H_r.detach()

    def top(mu):
        lam, V = torch.linalg.eigh(Hd - mu[..., None, None] * Hr)
        v = V[..., -1]
        return lam[..., -1], v, torch.einsum("...a,...ab,...b->...", v, Hr, v)

    batch = Hd.shape[:-2]
    zero = Hd.new_zeros(batch)
    lam0, v0, r0 = top(zero)
    active = r0 > eps * (1 + FEASIBLE_RTOL)
    lam_min_r = torch.linalg.eigvalsh(Hr)[..., 0]
    feasible = lam_min_r <= eps
    hi = torch.where(active, lam0.abs() / eps + 1.0, zero)
    lo = zero.clone()
    f_lo = r0 - eps
    for _ in range(BRACKET_DOUBLINGS):                            # bracket: g(hi) >= 0
        _, _, rh = top(hi)
        need = active & feasible & (rh > eps)
        if not bool(need.any()):
            break
        lo, f_lo = torch.where(need, hi, lo), torch.where(need, rh - eps, f_lo)
        hi = torch.where(need, 2 * hi, hi)
    f_hi = rh - eps
    # Root of phi(mu) = v(mu)'H_r v(mu) - eps (non-increasing) in [lo, hi]: false position with the Illinois
    # weight halving, and a bisection every third step (so the bracket at least halves every three steps);
    # the same tolerance as plain bisection in a fraction of its eigendecompositions.
    # Only the batch elements whose bracket is still open are decomposed.
    Nc = Hd.shape[-1]
    Hd_f, Hr_f = Hd.reshape(-1, Nc, Nc), Hr.reshape(-1, Nc, Nc)
    eps_f = torch.broadcast_to(eps, batch).reshape(-1)
    lo, hi, f_lo, f_hi = [z.reshape(-1).clone() for z in torch.broadcast_tensors(lo, hi, f_lo, f_hi)]
    side = torch.zeros_like(lo)
    for it in range(DUAL_BISECTIONS):
        open_ = ~((hi - lo) <= 1e-15 * hi.clamp_min(1e-300))
        if not bool(open_.any()):
            break
        half = 0.5 * (lo + hi)
        fp = hi - f_hi * (hi - lo) / (f_hi - f_lo)
        ok = torch.isfinite(fp) & (fp > lo) & (fp < hi) & (f_lo > 0) & (f_hi <= 0)
        mid = half if it % 3 == 2 else torch.where(ok, fp, half)
        idx = open_.nonzero().squeeze(-1)
        lam_s, V_s = torch.linalg.eigh(Hd_f[idx] - mid[idx, None, None] * Hr_f[idx])
        v_s = V_s[..., -1]
        f_mid = torch.zeros_like(mid)
        f_mid[idx] = torch.einsum("...a,...ab,...b->...", v_s, Hr_f[idx], v_s) - eps_f[idx]
        up = open_ & (f_mid > 0)                                 # the root lies above mid
        down = open_ & ~(f_mid > 0)
        lo, f_lo = torch.where(up, mid, lo), torch.where(up, f_mid, f_lo)
        hi, f_hi = torch.where(down, mid, hi), torch.where(down, f_mid, f_hi)
        f_hi = torch.where(up & (side > 0), 0.5 * f_hi, f_hi)     # Illinois: the end kept twice counts half
        f_lo = torch.where(down & (side < 0), 0.5 * f_lo, f_lo)
        side = torch.where(up, torch.ones_like(side), torch.where(down, -torch.ones_like(side), side))
    lo, hi = lo.reshape(batch), hi.reshape(batch)
    mu = torch.where(active, hi, zero)
    _, v, r = top(mu)
    value = torch.einsum("...a,...ab,...b->...", v, H_D, v) - mu * (
        torch.einsum("...a,...ab,...b->...", v, H_r, v) - eps)
    value = torch.where(feasible, value, value * 0)
    return CovertDamage(value=value, c=v, mu=mu, residual_energy=r, unconstrained=lam0, feasible=feasible)


@dataclass
class StealthyAttack:
    """A trained attack. c : (*b, N_c) unit coefficients (best feasible iterate); damage, residual_energy :
    (*b,); history : (damage, residual_energy) every 50 steps (summed over the batch); mu : final
    multiplier (for warm starts)."""

    c: torch.Tensor
    damage: torch.Tensor
    residual_energy: torch.Tensor
    history: list
    mu: Optional[torch.Tensor] = None


def train_stealthy_attack(H_D: torch.Tensor, H_r: torch.Tensor, eps: float, *, steps: int = 1500,
                          lr: float = 0.01, kappa: float = 0.02, mu0: float = 0.1,
                          init: Optional[torch.Tensor] = None, init_mu: Optional[torch.Tensor] = None
                          ) -> StealthyAttack:
    """The attacker's signal, trained by gradient (primal-dual, Arrow-Hurwicz).

    Unit energy by parametrisation, ``c = v / ||v||``. Each step: one Adam step on ``v`` ascending the
    Lagrangian ``c'H_D c - mu (c'H_r c - eps)`` (the detector statistic is the residual energy
    ``c'H_r c``, threshold ``eps``), then a multiplicative dual step
    ``mu <- mu exp(kappa clip(c'H_r c / eps' - 1, -1, 1))``, ``eps' = eps (1 - ATTACK_MARGIN)``. Starts from
    ``init`` or from the Lemma-1 attack (top eigenvector of ``H_D``) with ``mu = mu0 lambda_max(H_D) / eps``.
    Returns the best iterate that is feasible (``c'H_r c <= eps``); zero damage if none was. Measured on the
    consensus case with the paper's camouflage: 94 % of the exact optimum (:func:`covert_damage`) after 1000
    steps, 100 % after 3000.
    """
    Hd, Hr = H_D.detach(), H_r.detach()
    lam, V = torch.linalg.eigh(Hd)
    scale = lam[..., -1].abs().clamp_min(1e-300)
    v = (V[..., -1] if init is None else init.detach()).clone().requires_grad_(True)
    mu = (mu0 * scale / eps) if init_mu is None else init_mu.detach().clone()
    opt = Adam([v], lr=lr)
    best_c = torch.zeros_like(v.detach())
    best_d = torch.full(Hd.shape[:-2], -1.0, dtype=Hd.dtype, device=Hd.device)
    best_r = torch.zeros_like(best_d)
    hist = []
    # Primal-dual iterates approach the threshold from outside; aim just inside it.
    target = eps * (1 - ATTACK_MARGIN)
    for k in range(steps + 1):
        c = v / torch.linalg.vector_norm(v, dim=-1, keepdim=True)
        d = torch.einsum("...a,...ab,...b->...", c, Hd, c)
        r = torch.einsum("...a,...ab,...b->...", c, Hr, c)
        with torch.no_grad():
            ok = (r <= eps) & (d > best_d)
            best_c = torch.where(ok[..., None], c, best_c)
            best_d, best_r = torch.where(ok, d, best_d), torch.where(ok, r, best_r)
        if k % 50 == 0:
            hist.append((float(d.detach().sum()), float(r.detach().sum())))
        if k == steps:
            break
        loss = (-(d - mu * (r - target)) / scale).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
        with torch.no_grad():
            mu = mu * torch.exp(kappa * torch.clamp(r / target - 1, -1, 1))
    return StealthyAttack(c=best_c, damage=best_d.clamp_min(0.0), residual_energy=best_r, history=hist,
                          mu=mu.detach())
