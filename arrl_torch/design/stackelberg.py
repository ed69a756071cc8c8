"""A camouflage game that settles: the designer leads with a secret distribution, the certified attacker
best-responds (docs/theory.md, section 14).

The designer's variables are the raw constants ``C_1..C_N`` of its secret and the shared time-varying part
(Fourier harmonics, no constant) of a :class:`~arrl_torch.design.certified.SecretCamouflage`; the attacker's
variable is its guess ``G`` of the secret (its compensation model ``A~ - B G``), and the value is the certified
expected covert damage ``C(G)`` of (14.2) plus the exploration constraint penalty of the explorations (the real plant with every draw). Methods:

* ``"stackelberg"``: a bilevel descent. The designer's objective is its true one, ``f(theta) = log V*(theta) +
  penalty(theta)`` with ``V*`` the attacker's best-response damage (:func:`~arrl_torch.design.certified.certified_damage`,
  warm-started); its gradient is the gradient of ``log C(theta, G) + penalty`` at the maximiser ``G = G*(theta)``
  (envelope theorem); the step is a projected Armijo backtracking line search on ``f`` itself, so ``V*`` (with a
  zero penalty) decreases monotonically;
* ``"simultaneous"``: one gradient step each, at the same point (descent for the designer, ascent for the
  attacker);
* ``"extragradient"``: both extrapolate half a step, then step from the start with the gradients there;
* ``"optimistic"``: both step along ``2 g_k - g_(k-1)``.

Every round reports the exploitability gap ``max_G C(G) - C(G_k)`` (the best response minus what the attacker
in play achieves) and the best-response damage. The attacker in play is the gradient player's guess in the
gradient methods; in the Stackelberg game it is the previous best response as a policy (per record the same
bet on a draw, ``0`` or the mean, with the same offset, against the new published distribution: the attacker
knows the distribution, so a bet on draw ``j`` moves with ``E_j``), and ``stale_gap`` is the gap of the previous
best response held as a fixed matrix. Stopping rule (docs/theory.md, section 14): the game has *settled* when the
gap is below ``tol`` times the damage and the designer's problem is stationary in Goldstein's sense: the min-norm
element ``g`` of the convex hull of the gradients of ``f`` sampled in the ball of radius ``GOLDSTEIN_RADIUS
||theta||`` (plus the support's outward normal with a non-negative multiplier when the cap is within reach) has
``||g|| ||theta||`` below ``stat_tol`` (the decrease of ``f`` per unit relative step anywhere in the ball; ``f``
is invariant to the scale of ``theta``), or no relative step down to ``lr_min`` gives an Armijo decrease. ``f``
has kinks the piece table does not show (the inner maxima over the attack signal inside every ``d_j`` of (14.2)),
so the norm of one gradient is not a stationarity measure; the bundle is also the descent direction. Every
bundle element is a gradient at a point of the ball and the normal is the largest abscissa's alone, so the
measure is never below the exact Goldstein one (conservative).

Every designer iterate is projected on the admissible supports (14.4) (``cap``): the constants are shrunk
towards the shared part until every alternative plant ``A + B (E_i - E_j)`` has spectral abscissa at most ``cap``
(:func:`~arrl_torch.design.certified.shrink_support`).

The game is played on the class value (14.2) (``certified_damage(..., model_free=False)``): it is
differentiable and it is where the secret acts. The certified number of the returned design is the model-free
bound (14.3) of :func:`~arrl_torch.design.certified.certified_damage`, computed after the game.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Optional

import torch

from ..errors import ParameterError
from ..signals import FourierCamouflage
from .certified import SecretCamouflage, abscissa_cap, certified_damage, expected_covert_damage, shrink_support
from .problem import DesignProblem

__all__ = ["GAME_METHODS", "StackelbergResult", "FourierTimePart", "secret_builder", "play_stackelberg",
           "STAT_TOL", "ARMIJO_C", "LR_MIN", "GOLDSTEIN_RADIUS"]

GAME_METHODS = ("stackelberg", "simultaneous", "extragradient", "optimistic")
# Stationarity of the designer's problem: ||grad f|| ||theta|| below this (a relative step of 1 % lowers the
# log-damage by at most 1e-4 to first order).
STAT_TOL = 0.01
# Armijo's sufficient-decrease fraction and the smallest relative step of the line search.
ARMIJO_C = 1e-4
LR_MIN = 1e-4
# Projected-gradient iterations of the min-norm subgradient problem (a few pieces: converges in far fewer).
QP_ITERS = 300
# The line search starts each round from twice the last accepted step, at most this.
LR_MAX = 0.5
# Goldstein stationarity (docs/theory.md, section 14): the radius of the ball (relative to ||theta||) whose
# gradients enter the designer's bundle, the most gradients sampled per round, the bundle's size, and the
# iterations of its min-norm problem.
GOLDSTEIN_RADIUS = 0.01
MAX_SAMPLES = 3
BUNDLE_MAX = 12
BUNDLE_QP_ITERS = 3000


class FourierTimePart:
    """The shared time-varying part: Fourier harmonics ``(m, n, 2K)`` (``[a1, b1, ..., aK, bK]``, no constant)
    on the exploration window, raw values only."""

    def __init__(self, harmonics: torch.Tensor, t_grid: torch.Tensor, *, t0: float, T_window: float):
        coef = torch.cat([harmonics[..., :1] * 0, harmonics], -1).unsqueeze(0)
        self.fc = FourierCamouflage(coef, 1.0, t_grid[:2], t0=t0, T_window=T_window)

    def raw(self, t):
        return self.fc.raw(t)[0]

    def raw_grid(self, t_grid):
        return self.fc.raw_grid(t_grid)[0]


def secret_builder(P: DesignProblem, mask: Optional[torch.Tensor] = None, *, exact: bool = False,
                   substeps: Optional[int] = None) -> Callable[[list], SecretCamouflage]:
    """``params = [C (N, m, n)]`` or ``[C, harmonics (m, n, 2K)]`` -> :class:`SecretCamouflage` normalised on the
    problem's exploration grid; ``mask`` (m, n) restricts the entries the designer may use."""
    tg = P.t_grid(substeps)
    mk = 1.0 if mask is None else mask

    def build(ps):
        tp = None if len(ps) < 2 else FourierTimePart(ps[1] * (mk if mask is None else mask[..., None]), tg,
                                                       t0=P.t0, T_window=P.T_explore)
        return SecretCamouflage(ps[0] * mk, tp, P.gamma, tg, exact=exact)
    return build


@dataclass
class StackelbergResult:
    """params : the designer's final parameters; log : per-round dicts (``round``, ``damage`` = best-response
    damage, ``gap``, ``stale_gap``, ``attacker_damage``, ``penalty``, ``objective`` = ``log damage + penalty``,
    ``stationarity`` (Goldstein, the stopping rule's measure), ``stationarity_point`` (the norm of the min-norm
    element at the point alone), ``bundle`` (gradients in the ball), ``samples`` (new ones this round),
    ``cap_active``, ``pieces`` (the active pieces: record, piece, value, gradient norm, weight), ``step``,
    ``backtracks``, ``support_abscissa``, ``shrink``, ``seconds``); gap_history, damage_history,
    stationarity_history, stale_gap_history : lists; settled : bool (the stopping rule of the module docstring);
    stop_reason : str; guess : the attacker's final guess; cap : the abscissa cap of the support (None: none);
    seconds."""

    params: list
    log: list
    gap_history: list
    damage_history: list
    settled: bool
    guess: torch.Tensor
    seconds: float
    stop_reason: str = ""
    stationarity_history: list = field(default_factory=list)
    stale_gap_history: list = field(default_factory=list)
    cap: Optional[float] = None


def _value(P, build, params, G, attack_dt):
    cam = build(params)
    v, _, _ = expected_covert_damage(P, cam.secrets, G, attack_dt=attack_dt, gain_grad=True)
    _, _, data = P.explore(cam)                       # the real plant, one exploration per draw
    return v, P.constraints(data).penalty.mean()


def _penalty(P, build, params) -> float:
    with torch.no_grad():
        _, _, data = P.explore(build(params))
        return float(P.constraints(data).penalty.mean())


def _norm(ts: list) -> float:
    return math.sqrt(sum(float((t ** 2).sum()) for t in ts))


def _normalised(params: list, grads: list, lr: float) -> list:
    """A step of relative length ``lr`` along ``-grads`` (the coupling is invariant to the parameters' scale)."""
    gn, pn = _norm(grads), _norm(params)
    if not gn > 0 or not math.isfinite(gn):
        return [p.detach().clone() for p in params]
    return [(p - lr * pn / gn * g).detach() for p, g in zip(params, grads)]


def _simplex_qp(Gram: torch.Tensor, lin: torch.Tensor, groups: list, iters: int = QP_ITERS,
                cone: tuple = ()) -> torch.Tensor:
    """``argmin_lam lam'Gram lam + 2 lin'lam`` over a product of simplices (``groups``: index lists) and, for the
    indices in ``cone``, ``lam >= 0`` (a cone of normals), by projected gradient with step
    ``1 / (2 lambda_max(Gram))`` (small dense problems: numpy)."""
    import numpy as np
    Gm, b = Gram.detach().cpu().numpy(), lin.detach().cpu().numpy()
    lam = np.zeros(Gm.shape[0])
    for gi in groups:
        lam[gi] = 1.0 / len(gi)
    cone = list(cone)
    L = 2 * float(np.linalg.eigvalsh(Gm)[-1])
    if not L > 0:                                     # every piece's gradient is zero: any weights do
        return torch.as_tensor(lam, dtype=Gram.dtype, device=Gram.device)
    for _ in range(iters):
        y = lam - (2 * Gm @ lam + 2 * b) / L
        if cone:
            lam[cone] = np.maximum(y[cone], 0.0)
        for gi in groups:                             # Euclidean projection on each simplex
            u = np.sort(y[gi])[::-1]
            css = np.cumsum(u) - 1
            r = int(np.nonzero(u - css / np.arange(1, len(gi) + 1) > 0)[0].max())
            lam[gi] = np.maximum(y[gi] - css[r] / (r + 1), 0.0)
    return torch.as_tensor(lam, dtype=Gram.dtype, device=Gram.device)


def _min_norm_subgradient(P, build, params, br, rtol, attack_dt, info=None):
    """The designer's steepest-descent direction at a kink of ``f = log V* + penalty``: the min-norm element of
    the convex hull of the gradients of the ``rtol``-active pieces (docs/theory.md, section 14).

    ``V* = (1/N) sum_i max_G C_i(G)`` (one guess per record ``i``); its pieces are ``C_i`` at the attacker's
    candidate guesses as functions of the secret: the bets ``0``, the mean and every draw ``E_j`` (which move with
    the secret) and the best response of ``br``, its nearest bet ``E_j`` plus the ascent's offset held fixed. At a
    converged best response the offset's derivative vanishes and this is the envelope theorem's gradient; at an
    unconverged one it is the derivative of the attacker's actual policy (bet, then the same offset). A piece is
    active when it is within ``rtol`` of its record's maximum. Returns ``(direction list, number of
    active pieces)``; one active piece per record gives the plain envelope gradient."""
    ps = [p.clone().requires_grad_(True) for p in params]
    cam = build(ps)
    E = cam.secrets
    N = E.shape[0]
    Ed = E.detach()
    # the pieces' values per record, from the best response (no new evaluation): row 0 the refined best guess,
    # then the bets 0, the mean and every E_j (certified_damage's candidate order; the stale warm start is no bet)
    tab = torch.cat([br.per_draw.detach()[None], br.candidate_table[:N + 2]])                  # (k, N)
    top = tab.amax(0)
    V = float(top.mean())
    # the attacker's guesses as functions of the secret, as certified_damage forms them: the bets E_j and the mean
    # move with the secret, 0 does not; the refined best guess is its nearest candidate (its origin) plus the
    # ascent's offset, and replaces that candidate
    Gb = br.guess.detach()                                                                      # (N, m, n)
    cands = _candidates(N)
    origin = [int(torch.stack([torch.linalg.matrix_norm(Gb[i] - c(Ed)) for c in cands]).argmin()) for i in range(N)]
    active = [(k, i) for i in range(N) for k in range(tab.shape[0]) if k != origin[i] + 1
              and (k == 0 or tab[k, i] >= top[i] - rtol * abs(float(top[i])))]

    def guess(k, i):
        if k == 0:
            c = cands[origin[i]]
            return c(E) + (Gb[i] - c(Ed))
        return cands[k - 1](E)
    ii = torch.tensor([i for _, i in active], device=E.device)
    vals, _, _ = expected_covert_damage(P, E, torch.stack([guess(k, i) for k, i in active]), attack_dt=attack_dt,
                                        apparent=P.A + P.B @ E[ii], gain_grad=True)             # (pieces,)
    _, _, data = P.explore(cam)
    pen = P.constraints(data).penalty.mean()
    w = 1.0 / (N * max(V, 1e-300))
    if info is not None:
        info["pieces"] = [dict(record=i, piece=k, value=float(tab[k, i]), top=float(top[i])) for k, i in active]
    if len(active) == N:                              # one piece per record: the plain (envelope) gradient
        g = torch.autograd.grad(w * vals.sum() + pen, ps, allow_unused=True)
        return [(z if z is not None else torch.zeros_like(p)).detach() for z, p in zip(g, params)], N
    flat = []
    for a in range(len(active)):
        g = torch.autograd.grad(w * vals[a], ps, retain_graph=True, allow_unused=True)
        flat.append(torch.cat([(z if z is not None else torch.zeros_like(p)).reshape(-1) for z, p in zip(g, ps)]))
    gpen = torch.autograd.grad(pen, ps, allow_unused=True) if pen.requires_grad else [None] * len(ps)
    b = torch.cat([(z if z is not None else torch.zeros_like(p)).reshape(-1) for z, p in zip(gpen, ps)]).detach()
    A = torch.stack(flat).detach()                                                              # (pieces, dim)
    groups = [[a for a, (k, i) in enumerate(active) if i == r] for r in range(N)]
    # the pieces of one record: the hull of their gradients; the records add (each with its own weights)
    lam = _simplex_qp(A @ A.T, A @ b, groups)
    d = lam @ A + b
    if info is not None:
        for a, pc in enumerate(info["pieces"]):
            pc.update(grad_norm=float(A[a].norm()), weight=float(lam[a]))
        info["penalty_grad_norm"] = float(b.norm())
    out, o = [], 0
    for p in params:
        out.append(d[o:o + p.numel()].reshape(p.shape).to(p))
        o += p.numel()
    return out, len(active)


def _candidates(N: int) -> list:
    """The attacker's candidate guesses as functions of the secrets ``E : (N, m, n)``, in certified_damage's
    order: 0, the mean of the draws, every draw ``E_j`` (a bet on draw ``j``)."""
    return [lambda X: torch.zeros_like(X[0]), lambda X: X.mean(0)] + [lambda X, j=j: X[j] for j in range(N)]


def _policy(G: torch.Tensor, E: torch.Tensor):
    """The best response ``G : (N, m, n)`` (one guess per record) at the secrets ``E`` as a policy: per record its
    nearest candidate (a bet) plus the offset. Returns ``E' -> (N, m, n)``, the same bets with the same offsets
    against new secrets ``E'`` (the attacker knows the published distribution, so its bet moves with it)."""
    cands = _candidates(E.shape[0])
    origin = [int(torch.stack([torch.linalg.matrix_norm(G[i] - c(E)) for c in cands]).argmin()) for i in range(G.shape[0])]
    offset = torch.stack([G[i] - cands[o](E) for i, o in enumerate(origin)])
    return lambda E2: torch.stack([cands[o](E2) for o in origin]) + offset


def _projector(P, build, cap):
    """``params -> (params, rho, abscissa)``: the constants ``params[0]`` shrunk on the admissible supports."""
    def project(ps):
        if cap is None:
            return ps, 1.0, float("nan")
        _, rho, a = shrink_support(P, lambda r: build([ps[0] * r, *ps[1:]]), cap=cap)
        return [ps[0] * rho, *ps[1:]], rho, a
    return project


def _flat(ts: list) -> torch.Tensor:
    return torch.cat([t.detach().reshape(-1) for t in ts])


def _unflat(v: torch.Tensor, like: list) -> list:
    out, o = [], 0
    for p in like:
        out.append(v[o:o + p.numel()].reshape(p.shape).to(p))
        o += p.numel()
    return out


def _support_normal(P, build, params):
    """``(abscissa, gradient)``: the largest spectral abscissa of the alternative plants ``A + B (E_i - E_j)`` and
    its gradient in the designer's parameters (flat; None when it is not finite, e.g. at a repeated eigenvalue)."""
    ps = [p.detach().clone().requires_grad_(True) for p in params]
    E = build(ps).secrets
    N = E.shape[0]
    if N < 2:
        return float("-inf"), None
    i, j = torch.triu_indices(N, N, 1, device=E.device)
    D = E[i] - E[j]
    a = torch.linalg.eigvals(P.A + P.B @ torch.cat([D, -D])).real.amax()
    g = torch.autograd.grad(a, ps, allow_unused=True)
    g = _flat([z if z is not None else torch.zeros_like(p) for z, p in zip(g, ps)])
    return float(a.detach()), (g if bool(torch.isfinite(g).all()) else None)


def _bundle_direction(grads: list, normal: Optional[torch.Tensor]) -> torch.Tensor:
    """The min-norm element of ``conv(grads) + cone(normal)`` (flat vectors; ``normal`` None: no cone): the
    Goldstein direction of docs/theory.md, section 14, with the admissible supports' outward normal when the cap
    is within reach."""
    Am = torch.stack(grads + ([normal] if normal is not None else []))
    k = len(grads)
    lam = _simplex_qp(Am @ Am.T, torch.zeros(Am.shape[0], dtype=Am.dtype, device=Am.device), [list(range(k))],
                      iters=BUNDLE_QP_ITERS, cone=(k,) if normal is not None else ())
    return lam @ Am


def play_stackelberg(P: DesignProblem, build: Callable[[list], SecretCamouflage], params: list, *,
                     method: str = "stackelberg", rounds: int = 20, lr: float = 0.05, lr_attacker: Optional[float] = None,
                     tol: float = 0.01, br_steps: int = 10, attack_dt: Optional[float] = None, cap="default",
                     stat_tol: float = STAT_TOL, lr_min: float = LR_MIN,
                     log: Optional[Callable[[str], None]] = None) -> StackelbergResult:
    """Play the game of the module docstring for at most ``rounds`` designer steps.

    ``lr``: the designer's relative step (the first trial step of the Stackelberg line search; the fixed step of
    the gradient methods); ``lr_attacker``: the attacker's step in the gradient methods (default ``0.1 gamma``,
    along its normalised gradient); ``br_steps``: ascent steps of every best response (:func:`certified_damage`);
    ``tol``: the gap tolerance relative to the damage; ``stat_tol``, ``lr_min``: the stationarity tolerance and
    the smallest line-search step; ``cap``: the abscissa cap of the support, ``"default"``
    (:func:`~arrl_torch.design.certified.abscissa_cap`), a float, or None (no constraint).
    """
    if method not in GAME_METHODS:
        raise ParameterError(f"method: expected one of {GAME_METHODS}, got {method!r}")
    if not rounds >= 0:
        raise ParameterError(f"rounds: expected a non-negative number of designer steps, got {rounds}")
    cap = abscissa_cap(P) if isinstance(cap, str) and cap == "default" else cap
    project = _projector(P, build, cap)
    lr_a = 0.1 * P.gamma if lr_attacker is None else lr_attacker
    params, rho, absc = project([p.detach().clone() for p in params])
    with torch.no_grad():
        n_draws = build(params).N
    G = torch.zeros(n_draws, P.m, P.n, dtype=P.A.dtype, device=P.A.device)
    t_start = time.time()

    def grads(ps, g):
        ps = [p.clone().requires_grad_(True) for p in ps]
        g = g.clone().requires_grad_(True)
        v, pen = _value(P, build, ps, g, attack_dt)
        v = v.mean()
        scale = max(abs(float(v.detach())), 1e-12)
        gp = torch.autograd.grad(v / scale + pen, ps, retain_graph=True)
        gg = torch.autograd.grad(v, g)[0]
        return list(gp), gg, float(v.detach()), float(pen.detach())

    def best_response(ps, init):
        with torch.no_grad():
            secrets = build(ps).secrets
        return certified_damage(P, secrets, steps=br_steps, init=init, attack_dt=attack_dt, model_free=False)

    def row(rnd, br, pen, step, backtracks, ps, stale=None):
        cur = br.candidates["warm"]                   # the attacker in play against this design
        gap = max(br.value - cur, 0.0)
        if stale is None:
            stale_gap = gap
        else:                                         # the previous best response as a fixed matrix
            with torch.no_grad():
                v, _, _ = expected_covert_damage(P, build(ps).secrets, stale, attack_dt=attack_dt)
            stale_gap = max(br.value - float(v.mean()), 0.0)
        r = dict(round=rnd, damage=br.value, gap=gap, stale_gap=stale_gap, attacker_damage=cur, lower=br.lower, penalty=pen,
                 objective=math.log(max(br.value, 1e-300)) + pen, stationarity=None, step=step, backtracks=backtracks,
                 support_abscissa=absc, shrink=rho, seconds=time.time() - t_start)
        if log:
            log(f"  [{method}] round {rnd:3d}  best response {br.value:.6g}  attacker {cur:.6g}  gap {gap:.3g} "
                f"({gap / max(br.value, 1e-300):.2%}; fixed-matrix {stale_gap / max(br.value, 1e-300):.2%})  step {step:.3g}  "
                f"abscissa {absc:.3g}  ({r['seconds']:.0f} s)")
        return r

    br = best_response(params, G)
    rows = [row(0, br, _penalty(P, build, params), 0.0, 0, params)]
    settled, reason = False, f"round limit {rounds} reached"
    step, prev, bundle = lr, None, []
    for rnd in range(1, rounds + 2):
        last = rows[-1]
        gap_ok = last["gap"] <= tol * last["damage"]
        if rnd > rounds and not gap_ok:
            break                                     # not settled whatever the stationarity: no gradient needed
        if method != "stackelberg":
            gp, gg, _, _ = grads(params, G)
            stat = _norm(gp) * _norm(params)
            last["stationarity"] = stat
            if log:
                log(f"  [{method}] round {rnd - 1:3d}  stationarity ||grad f|| ||theta|| = {stat:.3g}")
            if gap_ok and stat <= stat_tol:
                settled, reason = True, f"gap below {tol:g} x damage and stationarity {stat:.3g} <= {stat_tol:g}"
                break
            if rnd > rounds:
                break
        else:
            G = br.guess.clone()
            with torch.no_grad():
                policy = _policy(G, build(params).secrets)
            # the designer's bundle (docs/theory.md, section 14): the min-norm element of the rtol-active pieces
            # here, every gradient sampled within the Goldstein ball of radius GOLDSTEIN_RADIUS ||theta|| (kept
            # from earlier rounds while their points stay inside), and the support's outward normal when the cap
            # is within reach of the ball
            info = {}
            g0, n_active = _min_norm_subgradient(P, build, params, br, tol, attack_dt, info=info)
            x = _flat(params)
            r_ball = GOLDSTEIN_RADIUS * float(x.norm())
            bundle = [(pt, g) for pt, g in bundle if float((pt - x).norm()) <= r_ball][-(BUNDLE_MAX - 1):]
            bundle.append((x, _flat(g0)))
            a_sup, n_sup = _support_normal(P, build, params) if cap is not None else (float("-inf"), None)
            normal = n_sup if (n_sup is not None and cap - a_sup <= r_ball * float(n_sup.norm())) else None

            def direction():
                d = _bundle_direction([g for _, g in bundle], normal)
                return d, float(d.norm()) * float(x.norm())
            d, stat = direction()
            stat_point = _norm(g0) * float(x.norm())
            samples = 0
            # Sample the ball on its boundary along the direction when the line search works on the ball's scale
            # (the last accepted step at most 4 radii: the first-order model has been failing nearby), while a
            # sample lowers the measure by at least 10 %.
            if rnd > 1 and step <= 4 * GOLDSTEIN_RADIUS and not (gap_ok and stat <= stat_tol):
                while samples < MAX_SAMPLES:
                    sp = project(_normalised(params, _unflat(d, params), GOLDSTEIN_RADIUS))[0]
                    if not float((_flat(sp) - x).norm()) <= r_ball * (1 + 1e-9):
                        break
                    with torch.no_grad():
                        E_s = build(sp).secrets
                    g_s, _ = _min_norm_subgradient(P, build, sp, best_response(sp, policy(E_s)), tol, attack_dt)
                    bundle.append((_flat(sp), _flat(g_s)))
                    samples += 1
                    d, stat_new = direction()
                    drop = stat_new < 0.9 * stat
                    stat = stat_new
                    if not drop or (gap_ok and stat <= stat_tol):
                        break
            last.update(active_pieces=n_active, pieces=info.get("pieces"), stationarity=stat,
                        stationarity_point=stat_point, bundle=len(bundle), cap_active=normal is not None)
            if log:
                log("    pieces " + "; ".join(f"r{q['record']} k{q['piece']} {q['value']:.6g}"
                                             + (f" |g| {q['grad_norm']:.3g} w {q['weight']:.2f}" if 'weight' in q else "")
                                             for q in info["pieces"]) + f"  shrink {rho:.4g}")
                log(f"  [{method}] round {rnd - 1:3d}  stationarity (Goldstein, {len(bundle)} gradients"
                    f"{', cap normal' if normal is not None else ''}) {stat:.3g}; at the point alone {stat_point:.3g}")
            if gap_ok and stat <= stat_tol:
                settled, reason = True, (f"gap below {tol:g} x damage and Goldstein stationarity {stat:.3g} <= "
                                         f"{stat_tol:g} (radius {GOLDSTEIN_RADIUS:g} ||theta||)")
                break
            if rnd > rounds:
                break
            # projected Armijo backtracking on the designer's true objective f = log V* + penalty; a trial that
            # fails at a step of at most twice the radius adds a gradient sampled in the ball (at the trial when it
            # lies inside, else on the ball's boundary along the direction) and retries the same step with the new
            # bundle direction (a null step); larger failed steps are halved
            backtracks = 0
            step = min(2.0 * step, LR_MAX) if rnd > 1 else lr
            while True:
                d_list = _unflat(d, params)
                trial, rho_t, absc_t = project(_normalised(params, d_list, step))
                with torch.no_grad():
                    E_t = build(trial).secrets
                br_t = best_response(trial, policy(E_t))
                pen_t = _penalty(P, build, trial)
                f_t = math.log(max(br_t.value, 1e-300)) + pen_t
                pred = float((d * (x - _flat(trial))).sum())
                if math.isfinite(f_t) and f_t <= last["objective"] - ARMIJO_C * max(pred, 0.0):
                    break
                if samples < MAX_SAMPLES and step <= 2 * GOLDSTEIN_RADIUS:
                    # the first-order model failed on the ball's scale: sample the ball
                    sp, br_s = trial, br_t
                    if float((_flat(trial) - x).norm()) > r_ball:
                        sp = project(_normalised(params, d_list, GOLDSTEIN_RADIUS))[0]
                        with torch.no_grad():
                            E_s = build(sp).secrets
                        br_s = best_response(sp, policy(E_s))
                    if float((_flat(sp) - x).norm()) <= r_ball * (1 + 1e-9):
                        g_s, _ = _min_norm_subgradient(P, build, sp, br_s, tol, attack_dt)
                        bundle.append((_flat(sp), _flat(g_s)))
                        samples += 1
                        d, stat = direction()
                        last.update(stationarity=stat, bundle=len(bundle))
                        if log:
                            log(f"    null step at {step:.3g}: sampled a gradient in the ball, Goldstein "
                                f"stationarity {stat:.3g} ({len(bundle)} gradients)")
                        if gap_ok and stat <= stat_tol:
                            br_t = "settled"
                            break
                        continue
                backtracks += 1
                step *= 0.5
                if step < lr_min:
                    br_t = None
                    break
            if isinstance(br_t, str):
                settled, reason = True, (f"gap below {tol:g} x damage and Goldstein stationarity {stat:.3g} <= "
                                         f"{stat_tol:g} (radius {GOLDSTEIN_RADIUS:g} ||theta||)")
                break
            if br_t is None:
                settled = gap_ok
                reason = (f"no Armijo decrease for relative steps down to {lr_min:g} (stationary to that resolution; "
                          f"Goldstein stationarity {stat:.3g}); gap {'below' if gap_ok else 'above'} {tol:g} x damage")
                break
            last.update(samples=samples)
            params, br, rho, absc = trial, br_t, rho_t, absc_t
            rows.append(row(rnd, br, pen_t, step, backtracks, params, stale=G))
            continue
        if method == "simultaneous":
            params, G = _normalised(params, gp, lr), _ascent(G, gg, lr_a)
        elif method == "extragradient":
            p_half, G_half = _normalised(params, gp, 0.5 * lr), _ascent(G, gg, 0.5 * lr_a)
            p_half = project(p_half)[0]
            gp2, gg2, _, _ = grads(p_half, G_half)
            params, G = _normalised(params, gp2, lr), _ascent(G, gg2, lr_a)
        else:                                                                 # optimistic
            if prev is not None:
                gp_o = [2 * a - b for a, b in zip(gp, prev[0])]
                gg_o = 2 * gg - prev[1]
            else:
                gp_o, gg_o = gp, gg
            prev = (gp, gg)
            params, G = _normalised(params, gp_o, lr), _ascent(G, gg_o, lr_a)
        params, rho, absc = project(params)
        br = best_response(params, G)
        rows.append(row(rnd, br, _penalty(P, build, params), lr, 0, params))
    return StackelbergResult(params=params, log=rows, gap_history=[r["gap"] for r in rows],
                             damage_history=[r["damage"] for r in rows], settled=settled, guess=G,
                             seconds=time.time() - t_start, stop_reason=reason,
                             stationarity_history=[r["stationarity"] for r in rows],
                             stale_gap_history=[r["stale_gap"] for r in rows], cap=cap)


def _ascent(G: torch.Tensor, g: torch.Tensor, step: float) -> torch.Tensor:
    n = float(torch.linalg.vector_norm(g))
    if not n > 0 or not math.isfinite(n):
        return G.detach().clone()
    return (G + step * g / n).detach()
