"""The certified worst case over the defender's secret draw (docs/theory.md, section 14).

The record ``(x, u0)`` of an exploration with camouflage ``F(t) = D + F~(t)`` is also the record of the plant
``A + B D`` with camouflage ``F~(t)`` (docs/theory.md, section 7): an identifier learns at most ``A + B D`` and
the time-varying part ``F~``, never the constant ``D``. The camouflage protects only through a secret: the
defender draws ``D`` from a distribution it may publish (here: ``N`` equally likely constants ``E_1..E_N``
sharing one time-varying part, so that the part an identifier does see carries no information on the draw)
and keeps the draw.

The certified attacker knows the family and the distribution, identifies ``A + B E_i`` exactly, and attacks
with the compensation model ``A + B E_i - B G`` (``G``: its guess of the secret, which cannot depend on the
draw) and any unit-energy attack of the section-6 class. For a fixed guess the expected covert damage of any
such attacker, even one whose signal ``c`` adapted to the draw, is at most

    C(G) = (1/N) sum_i d_i(G),   d_i(G) = max { c'H_D,i c : ||c|| = 1, c'H_r,i c <= eps },          (14.2)

with ``H_D,i``, ``H_r,i`` the Gramians (6.4) of the true loop against the model of draw ``i``; every ``d_i`` is
exact through the dual (9.2). :func:`certified_damage` maximises ``C`` over the guess (the candidates
``0``, the mean and every ``E_j``, then gradient ascent from the best), and reports a lower bound: the best
draw-independent attack ``c`` (one of the per-draw maximisers), whose expected damage counts only the draws
on which it stays within the budget. The gap between the two is stated.

That maximum, the *class value* (``best_response``), bounds only attackers whose compensation model is
``A~ - B G``. A learned model with a small error elsewhere can spend the residual budget on extra damage and beat
it. The certified number (``value``) therefore drops the model: :func:`model_free_bound` gives, per hypothesis,
the largest damage of a unit-energy attack of the class together with ANY residual signal of energy ``eps``
(the sensor compensation is then arbitrary), through the Lagrangian dual over a finite-horizon Riccati equation
(docs/theory.md, (14.3)). It bounds every attacker that sees only the record; the stated gap to the class value
is what an optimal use of the budget adds.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Optional

import torch

from .._optim import Adam
from ..attacks import CovertDamage, attack_gramians, covert_damage
from ..errors import InfeasibleDesignError, ParameterError, ShapeError
from ..linalg import lqr
from ..signals import Camouflage, NormalizedCamouflage, schatten_norm, smooth_max
from .problem import DesignProblem
from .._checks import broadcast_shapes

__all__ = ["SecretCamouflage", "SecretGridDraw", "CertifiedDamage", "ModelFreeBound", "model_free_bound", "expected_covert_damage", "certified_damage", "constant_part",
           "sign_secret", "FEASIBLE_RTOL", "RESOLVE_RTOL", "LEARNED_ATTACKERS", "learned_damage", "SUPPORT_GROWTH",
           "support_abscissa", "abscissa_cap", "shrink_support", "sign_secret_family",
           "design_grid_values"]

# A draw-independent attack counts as covert on a draw when its residual energy is within this margin of eps.
FEASIBLE_RTOL = 1e-9
# The residual budget is resolvable in float64 when eps >= RESOLVE_RTOL * lambda_max(H_r) for every hypothesis; a
# model whose compensation grows by many orders over the window makes the constrained problem rounding noise.
RESOLVE_RTOL = 1e-10
# The model-free bound: multipliers tried (factor 1e4 each) to find one without a Riccati escape, and the
# width in log(mu) of the golden-section search below the bracket's top.
MF_BRACKET_TRIES = 40
MF_LOG_RANGE = 60.0
# The designer's support keeps every alternative plant A + B (E_i - E_j) within this factor of energy growth over
# the attack window beyond the real plant (docs/theory.md, section 14, (14.4)).
SUPPORT_GROWTH = 10.0
# Bisection steps on the shrink factor of the constants (2^-30 resolution).
SHRINK_ITERS = 30
# Gradient ascent on the guess stops when a step gains less than this fraction of the value.
ASCENT_RTOL = 1e-6


def _spectral_norm(G: torch.Tensor) -> torch.Tensor:
    """``||G||_2`` of ``(..., m, n)`` from the largest eigenvalue of the smaller Gram matrix: ``matrix_norm(ord=2)``
    up to rounding, a fraction of its cost on the long grids of the secrets (not for differentiation)."""
    M = G @ G.transpose(-1, -2) if G.shape[-2] <= G.shape[-1] else G.transpose(-1, -2) @ G
    return torch.linalg.eigvalsh(M)[..., -1].clamp_min(0).sqrt()


class SecretCamouflage(NormalizedCamouflage):
    """``N`` equally likely couplings ``F_i(t) = s (C_i + H(t))`` sharing one time-varying part ``H``.

    One common scale ``s = gamma / N`` with ``N`` a smooth upper bound (or, ``exact=True``, the maximum) of
    ``max_{i, t} ||C_i + H(t)||_2`` on ``t_grid``: every draw meets the ISS bound, and the time-varying part
    ``s H`` is the same for every draw (an identifier that sees it learns nothing about ``i``).

    Parameters
    ----------
    constants : (N, m, n) tensor, the raw constant parts ``C_i``
    time_part : None or an object with ``raw(t) -> (m, n)`` and ``raw_grid(t_grid) -> (T, m, n)`` (any family of
        :mod:`arrl_torch.signals`, only its raw values are used); None: constant couplings
    gamma : float, the ISS bound; t_grid : (T,) exploration grid; exact : bool

    Attributes
    ----------
    secrets : (N, m, n), the scaled constants ``s C_i`` (what the defender keeps secret); scale : 0-dim tensor.
    ``__call__(t)`` returns ``(N, m, n)`` and ``grid_values(t_grid)`` ``(N, T, m, n)``: the exploration runs every
    draw as one batch (a :class:`~arrl_torch.signals.NormalizedCamouflage`, so it is evaluated on whole grids).
    """

    def __init__(self, constants: torch.Tensor, time_part, gamma: float, t_grid: torch.Tensor, *,
                 exact: bool = False):
        if not gamma > 0:
            raise ParameterError(f"gamma: expected a positive ISS bound, got {gamma}")
        if constants.dim() != 3:
            raise ShapeError(f"constants: expected shape (N, m, n), got {tuple(constants.shape)}")
        self.C, self.time_part, self.gamma, self.exact = constants, time_part, float(gamma), exact
        self.N, self.m, self.n = constants.shape
        G = self._raw_grid(t_grid)                                            # (N, T, m, n)
        if exact:
            norm = _spectral_norm(G).amax()
        else:
            norm = smooth_max(smooth_max(schatten_norm(G), dim=-1), dim=-1)
        self.scale = self.gamma / norm.clamp_min(1e-300)

    def _H_grid(self, t_grid):
        if self.time_part is None:
            return self.C.new_zeros(t_grid.shape[0], self.m, self.n)
        H = self.time_part.raw_grid(t_grid)
        return H.reshape(t_grid.shape[0], self.m, self.n)

    def _raw_grid(self, t_grid):
        return self.C.unsqueeze(-3) + self._H_grid(t_grid)

    @property
    def secrets(self) -> torch.Tensor:
        return self.scale * self.C

    def _H(self, t):
        return 0 if self.time_part is None else self.time_part.raw(t).reshape(self.m, self.n)

    def raw(self, t):
        """``C_i + H(t)``, ``(N, m, n)``."""
        return self.C + self._H(t)

    def raw_grid(self, t_grid):
        """``C_i + H(t)`` on a grid, ``(N, T, m, n)``."""
        return self._raw_grid(t_grid)

    def draw_raw(self, i: int, t):
        """``C_i + H(t)`` of draw ``i`` alone, ``(m, n)`` (the same values as ``raw(t)[i]``, without the others)."""
        return self.C[i] + self._H(t)

    def draw_raw_grid(self, i: int, t_grid):
        """``C_i + H(t)`` of draw ``i`` on a grid, ``(T, m, n)`` (``raw_grid(t_grid)[i]`` without the others)."""
        return self.C[i].unsqueeze(-3) + self._H_grid(t_grid)

    def draw(self, i: int, *, on_grid: bool = False) -> "SecretDraw":
        """Draw ``i`` alone, ``F_i(t) = s (C_i + H(t))`` with the secret's common scale ``s``: a camouflage
        ``(m, n)`` (``grid_values`` ``(T, m, n)``), what the defender runs once the secret is drawn; its
        ``sup ||F_i||`` is at most the secret's ``gamma`` (the scale covers every draw).

        ``on_grid=True``: a :class:`SecretGridDraw`, which the simulator evaluates on a whole grid of stage times
        in one call (:func:`arrl_torch.signals.on_grid`) instead of time by time; the same values up to rounding
        (the grid's contraction over the time basis sums in another order: 1 ulp), at a fraction of the cost on
        long grids (a 16,000-step exploration: one call instead of 32,001)."""
        return SecretGridDraw(self, i) if on_grid else SecretDraw(self, i)

    def apparent(self) -> Camouflage:
        """The shared time-varying part ``s H(t)`` alone, ``(1, m, n)``: with it the apparent plant ``A~`` gives
        the same record as the plant ``A~ - B s C_i`` with ``F_i``, for every draw ``i`` (docs/theory.md, (7.1))."""
        from ..signals import FunctionCamouflage
        if self.time_part is None:
            return None
        return FunctionCamouflage(lambda t: self.scale * self.time_part.raw(t).reshape(1, self.m, self.n),
                                  self.m, self.n)


class SecretDraw(Camouflage):
    """One draw of a :class:`SecretCamouflage` (:meth:`SecretCamouflage.draw`): ``F(t) = s (C_i + H(t))``.

    Parameters
    ----------
    secret : SecretCamouflage; i : int, ``0 <= i < secret.N``

    ``__call__(t)`` returns ``(m, n)`` and ``grid_values(t_grid)`` ``(T, m, n)``.
    """

    def __init__(self, secret: SecretCamouflage, i: int):
        if not isinstance(i, int) or isinstance(i, bool) or not 0 <= i < secret.N:
            raise ParameterError(f"i: expected a draw index in [0, {secret.N}), got {i!r}")
        self.secret, self.i, self.m, self.n = secret, i, secret.m, secret.n
        self.gamma = secret.gamma

    def __call__(self, t):
        return self.secret.scale * self.secret.draw_raw(self.i, t)

    def grid_values(self, t_grid: torch.Tensor) -> torch.Tensor:
        return self.secret.scale * self.secret.draw_raw_grid(self.i, t_grid)


class SecretGridDraw(NormalizedCamouflage, SecretDraw):
    """One draw of a :class:`SecretCamouflage` evaluated on whole grids (:meth:`SecretCamouflage.draw` with
    ``on_grid=True``): the :class:`SecretDraw` ``F(t) = s (C_i + H(t))`` as a family of :mod:`arrl_torch.signals`
    (``raw``, ``raw_grid`` and the secret's common scale ``s``), so that the simulator asks for all its stage times
    at once (:func:`arrl_torch.signals.on_grid`)."""

    # (the attributes of a NormalizedCamouflage that signals.on_grid reads for its vectorised path)
    scale = property(lambda self: self.secret.scale)
    exact = property(lambda self: self.secret.exact)

    def raw(self, t):
        return self.secret.draw_raw(self.i, t)

    def raw_grid(self, t_grid):
        return self.secret.draw_raw_grid(self.i, t_grid)


def constant_part(values: torch.Tensor, basis: torch.Tensor) -> torch.Tensor:
    """The constant ``D`` of ``F(t) = D + sum_j g_j(t) F_j`` by least squares on a grid.

    values : (T, m, n) samples of ``F``; basis : (T, J) the time functions ``g_j`` (no constant). Returns
    ``(m, n)``: the part that an identifier whose basis spans the ``g_j`` must leave in its ``A~``.
    """
    T = values.shape[0]
    Phi = torch.cat([values.new_ones(T, 1), basis], -1)
    coef = torch.linalg.lstsq(Phi, values.reshape(T, -1), driver="gels").solution     # reproducible (not gelsy)
    return coef[0].reshape(values.shape[1:])


class _Fixed:
    """A time part given by a function of ``t``; its values on the grid ``t_grid`` (the tensor itself, held) are
    computed once (the support projection rebuilds the secret many times on that grid). ``grid_fn(t_grid) ->
    (T, ...)``, optional: the values on any other grid in one call (the simulation's stage times), instead of
    ``fn`` time by time."""

    def __init__(self, fn, t_grid: Optional[torch.Tensor] = None, grid_fn=None):
        self.fn, self.grid, self.values, self.grid_fn = fn, t_grid, None, grid_fn

    def raw(self, t):
        return self.fn(t)

    def _on(self, t_grid):
        if self.grid_fn is not None:
            return self.grid_fn(t_grid)
        return torch.stack([self.fn(t) for t in t_grid])

    def raw_grid(self, t_grid):
        if t_grid is self.grid:
            if self.values is None:
                self.values = self._on(t_grid)
            return self.values
        return self._on(t_grid)


def design_grid_values(cam, t_grid: torch.Tensor, shape: tuple) -> torch.Tensor:
    """A (fixed, unbatched) design's ``F`` on a grid, ``(T, *shape)``: the families of
    :mod:`arrl_torch.signals` and ``paper_f`` couplings at once, any other camouflage time by time."""
    from ..signals.camouflage import ScalarCamouflage, paper_f
    T = t_grid.shape[0]
    if isinstance(cam, NormalizedCamouflage) and type(cam).__call__ is NormalizedCamouflage.__call__:
        v = cam.grid_values(t_grid)
        return v.expand(*v.shape[:-3], T, *v.shape[-2:]).reshape(T, *shape)
    if type(cam) is ScalarCamouflage and cam.f is paper_f:
        return (paper_f(t_grid)[:, None, None] * cam.M).reshape(T, *shape)
    return torch.stack([cam(t).reshape(shape) for t in t_grid])


def sign_secret_family(cam, D: torch.Tensor, gamma: float, t_grid: torch.Tensor, *, exact: bool = True):
    """``rho -> sign_secret(cam, D, gamma, t_grid, shrink=rho)`` sharing one time part (the design's values on the
    grid are computed once: the support projection, :func:`shrink_support`, builds the secret many times)."""
    if cam is None:
        return lambda rho=1.0: SecretCamouflage(D.new_zeros(1, *D.shape), None, gamma, t_grid[:2], exact=True)
    part = _Fixed(lambda t: cam(t).reshape(D.shape) - D, t_grid,
                  grid_fn=lambda tg: design_grid_values(cam, tg, tuple(D.shape)) - D)
    part.values = part.grid_fn(t_grid)

    def make(rho: float = 1.0) -> SecretCamouflage:
        if not 0.0 <= rho <= 1.0:
            raise ParameterError(f"shrink: expected a factor in [0, 1], got {rho}")
        out = SecretCamouflage(torch.stack([D, -D]) * rho, part, gamma, t_grid, exact=exact)
        if float(out.scale) > 1.0:                # the design used less than the bound: keep it as it was
            out.scale = out.scale.new_tensor(1.0)
        return out
    return make


def sign_secret(cam, D: torch.Tensor, gamma: float, t_grid: torch.Tensor, *, exact: bool = True,
                shrink: float = 1.0) -> SecretCamouflage:
    """The one-bit secret of a fixed design: ``F_+(t) = s F(t)``, ``F_-(t) = s (F(t) - 2 D)`` (the sign of the
    constant part ``D`` drawn uniformly, the time-varying part ``F - D`` shared), ``s <= 1`` the common scale
    that keeps both draws within ``gamma``. ``cam=None`` (no camouflage): one draw, ``D = 0``. ``shrink``
    ``rho in [0, 1]``: the draws ``s (F - D +- rho D)`` (the support pulled towards the shared part, see
    :func:`shrink_support`; :func:`sign_secret_family` for many ``rho``)."""
    return sign_secret_family(cam, D, gamma, t_grid, exact=exact)(shrink)


def support_abscissa(P: DesignProblem, E: torch.Tensor) -> torch.Tensor:
    """The largest spectral abscissa of the alternative plants ``A + B (E_i - E_j)``, ``i != j``, of the secrets
    ``E : (N, m, n)`` (the plants a record of draw ``i`` is also consistent with, (14.1)); 0-dim, ``-inf`` for
    one draw (no alternative). Not differentiated (used by projection and backtracking only)."""
    _check_secrets(P, E)
    E = E.detach()
    N = E.shape[0]
    if N < 2:
        return E.new_tensor(float("-inf"))
    i, j = torch.triu_indices(N, N, 1, device=E.device)
    D = E[i] - E[j]                                                          # the differences come in pairs +-D
    A_alt = P.A + P.B @ torch.cat([D, -D])
    return torch.linalg.eigvals(A_alt).real.amax()


def abscissa_cap(P: DesignProblem, growth: float = SUPPORT_GROWTH) -> float:
    """The admissible abscissa of an alternative plant, (14.4): ``max(abscissa(A), 0) + ln(growth) / (2 T_w)``
    (an exact compensation under any hypothesis grows by at most ``growth`` in energy over the attack window
    ``T_w`` beyond what it does under the real plant, or under a marginally stable one)."""
    if not growth >= 1.0:
        raise ParameterError(f"growth: expected an energy-growth factor >= 1, got {growth}")
    a0 = float(torch.linalg.eigvals(P.A).real.amax())
    return max(a0, 0.0) + math.log(growth) / (2.0 * P.T_window)


def shrink_support(P: DesignProblem, make, *, cap: Optional[float] = None, iters: int = SHRINK_ITERS):
    """Project a secret on the admissible supports (14.4) along its constants.

    ``make(rho) -> SecretCamouflage`` builds the secret with its raw constants scaled by ``rho in [0, 1]`` (the
    shared time-varying part unchanged; at ``rho = 0`` every draw is the same, the only plant is ``A``, which
    meets the cap by construction). Returns ``(secret, rho, abscissa)``: ``rho = 1`` when ``make(1)`` is
    admissible, otherwise the largest admissible ``rho`` found by bisection (``iters`` halvings; the lower end
    of the bracket, admissible). ``cap`` defaults to :func:`abscissa_cap`.
    """
    cap = abscissa_cap(P) if cap is None else cap
    with torch.no_grad():
        sec = make(1.0)
        a = float(support_abscissa(P, sec.secrets))
        if a <= cap:
            return sec, 1.0, a
        lo, hi = 0.0, 1.0
        best = make(0.0)
        a_best = float(support_abscissa(P, best.secrets))
        if not a_best <= cap:
            raise InfeasibleDesignError(f"cap: the support shrunk to a single point still has an alternative plant "
                                        f"of abscissa {a_best:.4g} > cap {cap:.4g} (the real plant's abscissa must "
                                        f"be below the cap)")
        for _ in range(iters):
            mid = 0.5 * (lo + hi)
            s_mid = make(mid)
            a_mid = float(support_abscissa(P, s_mid.secrets))
            if a_mid <= cap:
                lo, best, a_best = mid, s_mid, a_mid
            else:
                hi = mid
    return best, lo, a_best


@dataclass
class CertifiedDamage:
    """Result of :func:`certified_damage`.

    value : float, the certified expected covert damage: the model-free bound (14.3) averaged over the
    hypotheses and the draws (an upper bound for every attacker that sees only the record, whatever its model);
    without ``model_free`` it is ``best_response``. best_response : float, ``max_G C(G)`` of (14.2), the best
    response within the class of models ``A~ - B G`` (not a bound for other models: a wrong model may spend the
    residual budget on extra damage); model_free_per_draw : (N,) the bound per record; guess : (m, n) the
    maximising guess ``G``; per_draw : (N,) the ``C`` per record at ``G``;
    lower : float, the expected covert damage of the best draw-independent attack found at ``G`` (achieved:
    a lower bound of the best response); gap : ``value - lower``; candidates : dict label -> ``C`` at the
    starting guesses; history : ``C`` along the ascent; realised : with the default apparent plants, the mean
    over the draws of ``d_i`` on the real plant alone (the hypothesis ``j = i``) at the best guesses: what the
    certified attacker's strategy does to the defender's actual plant (a diagnostic, not a bound); resolved :
    False when some hypothesis has ``eps < RESOLVE_RTOL lambda_max(H_r)`` (its compensation grows so much over the
    window that the budget is below the rounding of the residual form, or the model-free bound is not finite):
    the numbers are then not trustworthy, and unresolved_reason says why.
    """

    value: float
    guess: torch.Tensor
    per_draw: torch.Tensor
    lower: float
    gap: float
    candidates: dict = field(default_factory=dict)
    candidate_table: Optional[torch.Tensor] = None
    history: list = field(default_factory=list)
    realised: Optional[float] = None
    resolved: bool = True
    best_response: Optional[float] = None
    model_free_per_draw: Optional[torch.Tensor] = None
    unresolved_reason: Optional[str] = None

    def as_dict(self) -> dict:
        mf = None if self.model_free_per_draw is None else self.model_free_per_draw.tolist()
        return dict(value=self.value, best_response=self.best_response, model_free_per_draw=mf,
                    model_gap=None if self.best_response is None else self.value - self.best_response,
                    lower=self.lower, gap=self.gap, realised=self.realised, resolved=self.resolved,
                    unresolved_reason=self.unresolved_reason, per_draw=self.per_draw.tolist(),
                    guess_norm2=float(torch.linalg.matrix_norm(self.guess, ord=2).amax()), candidates=self.candidates,
                    ascent_history=self.history)


def _check_secrets(P: DesignProblem, E: torch.Tensor) -> None:
    if E.dim() != 3 or E.shape[-2:] != (P.m, P.n):
        raise ShapeError(f"secrets: expected shape (N, {P.m}, {P.n}), got {tuple(E.shape)}")


def _hypotheses(P: DesignProblem, E: torch.Tensor, apparent: torch.Tensor, gain_grad: bool = False):
    """The plants ``A~ - B E_j`` consistent with each apparent plant and their learner gains, ``(*a, N, ...)``;
    ``gain_grad``: the gains carry the derivative of the Riccati solution (implicit function theorem)."""
    A_j = apparent.unsqueeze(-3) - P.B @ E                                    # (*a, N, n, n)
    if gain_grad:
        return A_j, lqr(A_j, P.B.expand(*A_j.shape[:-2], P.n, P.m), P.Q, P.R).K
    with torch.no_grad():
        K_j = lqr(A_j.detach(), P.B.expand(*A_j.shape[:-2], P.n, P.m), P.Q, P.R).K
    return A_j, K_j


def expected_covert_damage(P: DesignProblem, E: torch.Tensor, guess: torch.Tensor, *, attack_dt: Optional[float] = None,
                           apparent: Optional[torch.Tensor] = None, gain_grad: bool = False):
    """``C(G)`` of (14.2) for secrets ``E : (N, m, n)``, apparent plants ``apparent : (*a, n, n)`` and guesses
    ``guess : (*g, m, n)`` (broadcast with ``*a``).

    An attacker whose record determines the apparent plant ``A~`` (default ``P.A + B E_i`` for every draw ``i``:
    the records the defender's draws produce, ``*a = (N,)``) must consider the plants ``A~ - B E_j`` (with the
    learner's gains ``K_j = lqr(A~ - B E_j, B, Q, R)``), equally likely; with the guess ``G`` its compensation
    model is ``A~ - B G``. Returns ``(value (*ga,) = mean over j of the exact d_j, the per-hypothesis
    CovertDamage of batch (*ga, N), Gramians)``; differentiable in ``guess`` and ``E`` (Danskin's theorem,
    docs/theory.md, section 9). The gains ``K_j`` depend on ``E`` too (the alternative plants move with the
    secret); ``gain_grad=False`` holds them fixed in the derivative (the attacker's gradient in ``guess`` does
    not need them), ``gain_grad=True`` differentiates through the Riccati equation (the designer's gradient).
    """
    _check_secrets(P, E)
    At = P.A + P.B @ E if apparent is None else apparent
    A_j, K_j = _hypotheses(P, E, At, gain_grad)
    A_m = (At - P.B @ guess).unsqueeze(-3)                                    # (*ga, 1, n, n)
    gr = attack_gramians(A_j, P.B, K_j, A_m, P.B, P.Q, T_window=P.T_window, n_harmonics=P.n_harmonics,
                         dt=P.attack_dt if attack_dt is None else attack_dt)
    cd = covert_damage(gr.H_D, gr.H_r, P.eps)
    return cd.value.mean(-1), cd, gr


def _lower_bound(P: DesignProblem, cd, gr) -> torch.Tensor:
    """Best draw-independent attack among the per-hypothesis maximisers: ``max_k (1/N) sum_j c_k'H_D,j c_k``
    over the hypotheses ``j`` on which ``c_k`` stays covert; ``(*ga,)``."""
    c = cd.c.detach()                                                         # (*ga, N, Nc)
    H_D, H_r = gr.H_D.detach(), gr.H_r.detach()                               # (*ga, N, Nc, Nc)
    d = torch.einsum("...ka,...jab,...kb->...kj", c, H_D, c)
    r = torch.einsum("...ka,...jab,...kb->...kj", c, H_r, c)
    ok = (r <= P.eps * (1 + FEASIBLE_RTOL)) & cd.feasible.detach().unsqueeze(-2)
    return (d * ok).mean(-1).amax(-1)


def certified_damage(P: DesignProblem, E: torch.Tensor, *, steps: int = 20, lr: Optional[float] = None,
                     attack_dt: Optional[float] = None, init: Optional[torch.Tensor] = None,
                     apparent: Optional[torch.Tensor] = None, model_free: bool = True,
                     model_free_options: Optional[dict] = None) -> CertifiedDamage:
    """The certified attacker's best response to the secret ``E : (N, m, n)`` (docs/theory.md, section 14).

    For every apparent plant (default: the ``N`` records the draws produce, ``P.A + B E_i``; or ``apparent :
    (a, n, n)``) the guess is chosen separately: ``C`` is evaluated at the guesses ``0``, the mean of the draws,
    every draw ``E_j`` and ``init`` (a warm start, ``(a, m, n)``), then ``steps`` Adam steps ascend ``C`` from the
    best (step ``lr``, default ``0.05 gamma``), keeping the best guess seen. The value is the mean over the
    apparent plants (over the defender's draws): ``best_response``. ``model_free`` (default): ``value`` is the
    model-free bound (14.3) averaged the same way (:func:`model_free_bound` on every hypothesis), the certified
    number that bounds every attacker whatever its model; otherwise ``value = best_response``.
    ``model_free_options``: keyword arguments of :func:`model_free_bound` (``steps``, ``iters``; default its
    defaults). Fewer golden-section ``iters`` give a valid but less tight bound (any multiplier bounds); fewer
    ``steps`` test for a Riccati escape at fewer times (the flow between them is exact). Detached result.
    """
    _check_secrets(P, E)
    E = E.detach()
    At = (P.A + P.B @ E if apparent is None else apparent).detach()
    if At.dim() == 2:
        At = At.unsqueeze(0)
    na = At.shape[0]
    lr = 0.05 * P.gamma if lr is None else lr
    cands = {"zero": torch.zeros_like(E[0]), "mean": E.mean(0)}
    cands.update({f"draw_{j}": E[j] for j in range(E.shape[0])})
    labels = list(cands)
    stack = torch.stack([cands[k].expand(na, P.m, P.n) for k in labels])      # (k, a, m, n)
    if init is not None:
        labels.append("warm")
        stack = torch.cat([stack, init.detach().reshape(1, na, P.m, P.n)])
    with torch.no_grad():
        vals, cd_c, gr_c = expected_covert_damage(P, E, stack, attack_dt=attack_dt, apparent=At)   # (k, a)
        gr_c = SimpleNamespace(H_D=gr_c.H_D, H_r=gr_c.H_r)                  # the forms only (not the responses)
    best_idx = vals.argmax(0)                                                 # (a,)
    best_v = vals.gather(0, best_idx[None])[0]
    best_g = stack[best_idx, torch.arange(na, device=stack.device)]                                # (a, m, n)
    cand_vals = {k: float(v.mean()) for k, v in zip(labels, vals)}
    hist = [float(best_v.mean())]
    ascended = False                                       # some Adam step beat the best candidate guess
    if steps and E.shape[0] > 1:
        g = best_g.clone().requires_grad_(True)
        opt = Adam([g], lr=lr)
        for _ in range(steps):
            v, _, _ = expected_covert_damage(P, E, g, attack_dt=attack_dt, apparent=At)
            vd = v.detach()
            better = vd > best_v
            ascended = ascended or bool(better.any())
            best_g = torch.where(better[:, None, None], g.detach(), best_g)
            gain = float((vd - best_v).clamp_min(0).mean())
            best_v = torch.maximum(best_v, vd)
            hist.append(float(vd.mean()))
            if len(hist) > 3 and 0 <= gain < ASCENT_RTOL * abs(float(best_v.mean())):
                break
            opt.zero_grad()
            (-(v / vd.abs().clamp_min(1e-12)).sum()).backward()
            if not bool(torch.isfinite(g.grad).all()):
                break
            opt.step()
    with torch.no_grad():
        if ascended:
            v, cd, gr = expected_covert_damage(P, E, best_g, attack_dt=attack_dt, apparent=At)
        else:                      # the best guess is a candidate: its forms are computed already, (k, a, ...) -> (a, ...)
            ar = torch.arange(na, device=best_idx.device)
            pick = lambda z: z[best_idx, ar]                                  # noqa: E731
            v = best_v
            cd = CovertDamage(*(pick(getattr(cd_c, f.name)) for f in dataclasses.fields(CovertDamage)))
            gr = SimpleNamespace(H_D=pick(gr_c.H_D), H_r=pick(gr_c.H_r))
        del cd_c, gr_c
        lower = float(_lower_bound(P, cd, gr).mean())
        lam_r = torch.linalg.matrix_norm(gr.H_r, ord=2)
        resolved = bool((torch.isfinite(lam_r) & (P.eps >= RESOLVE_RTOL * lam_r)).all())
        reasons = []
        if not resolved:
            A_h, _ = _hypotheses(P, E, At)
            absc = float(torch.linalg.eigvals(A_h).real.amax())
            reasons.append(f"the residual budget eps = {P.eps:g} is below {RESOLVE_RTOL:g} x the largest residual "
                           f"form lambda_max(H_r) = {float(lam_r.nan_to_num(float('inf')).amax()):.3g} of some "
                           f"hypothesis plant (largest spectral abscissa of the plants consistent with the record "
                           f"{absc:.3g}): its exact compensation grows by many orders over the window, so the "
                           f"constrained damage is float64 rounding noise")
    best_response = float(v.mean())
    realised = float(cd.value.detach().diagonal(dim1=-2, dim2=-1).mean()) if apparent is None else None
    value, mf_per = best_response, None
    if model_free:
        A_j, K_j = _hypotheses(P, E, At)                                      # (a, N, ...)
        mf = model_free_bound(A_j, P.B, K_j, P.Q, P.eps, T_window=P.T_window, n_harmonics=P.n_harmonics,
                              **(model_free_options or {}))
        mf_per = mf.value.mean(-1)                                            # (a,)
        value = float(mf_per.mean())
        if reasons and math.isfinite(value):
            reasons.append(f"the model-free bound (14.3), which does not use that residual form, is {value:.3g}: "
                           "finite but astronomically large, because a plant consistent with the record is unstable; "
                           "either way this secret certifies nothing useful")
        if not bool(torch.isfinite(mf.value).all()):
            resolved = False
            reasons.append("the Riccati equation of the model-free bound escapes or overflows for every residual "
                           "multiplier on some hypothesis plant: no finite bound")
    return CertifiedDamage(value=value, guess=best_g, per_draw=v.detach(), lower=lower,
                           gap=value - lower, candidates=cand_vals, candidate_table=vals.detach(), history=hist,
                           realised=realised,
                           resolved=resolved, best_response=best_response,
                           model_free_per_draw=mf_per, unresolved_reason="; ".join(reasons) or None)


# The learned attackers of the toolkit, by label: ("ls",), ("aware", n_legendre, n_sines, learn steps), ("subspace",).
LEARNED_ATTACKERS = {"ls": ("ls",), "aware_sine_4": ("aware", 0, 4, 10), "aware_sine_12": ("aware", 0, 12, 10),
                     "aware_legendre_3": ("aware", 3, 0, 0), "aware_legendre_6": ("aware", 6, 0, 0),
                     "subspace": ("subspace",)}


def _learned_model(P: DesignProblem, spec: tuple, traj, rec, eav):
    """The model ``(A~, B~) : (N, n, n), (N, n, m)`` of one learned attacker on every draw's record."""
    from ..identify import AwareIdentifier, identify_ls
    if spec[0] == "ls":
        mod = identify_ls(eav)
        return mod.A.detach(), mod.B.detach()
    if spec[0] == "aware":
        ident = AwareIdentifier(P.t0, P.T_explore, n_legendre=spec[1], n_sines=spec[2])
        if spec[3] and spec[2]:
            ident.learn(eav, rec, steps=spec[3])
        with torch.no_grad():
            mod = ident.fit(eav, rec)
        return mod.A.detach(), mod.B.detach()
    from ..subspace import identify_subspace
    As, Bs = [], []
    for i in range(traj.x.shape[0]):
        mod = identify_subspace(traj.x[i].detach(), traj.u[i].detach(), P.dt, input_hold="smooth")
        As.append(mod.A.to(P.A.dtype))
        Bs.append(mod.B.to(P.A.dtype))
    return torch.stack(As), torch.stack(Bs)


def learned_damage(P: DesignProblem, cam: SecretCamouflage, *, attackers: Optional[dict] = None,
                   substeps: Optional[int] = None, attack_dt: Optional[float] = None) -> dict:
    """The expected covert damage of every learned attacker over the defender's draws.

    Each draw's exploration is recorded (one batch); each attacker identifies its model ``(A~, B~)`` from the
    record ``(x, u0)`` of draw ``i``, which is also the record of every plant ``A + B (E_i - E_j)`` (the
    hypotheses of (14.1)); its damage is averaged over those hypotheses and over the draws ``i``, as the certified
    number is (``"realised"``: the average over the draws on the real plant alone, ``j = i``). The identifiers are (the LS eavesdropper, camouflage-aware identifiers with sine or Legendre bases,
    subspace identification from the samples) and attacks with the best signal of the class against the
    true loop (:func:`~arrl_torch.attacks.covert_damage` of its Gramians: an upper bound of what its own
    trained signal achieves). Returns ``{label: {"damage": mean, "per_draw": [...], "realised",
    "id_error": mean relative error of A~}}``; an identifier that fails on this record
    (:class:`~arrl_torch.errors.ArrlError`) is reported with ``"error"``.
    """
    from ..errors import ArrlError
    from ..metrics import attacker_id_error
    attackers = LEARNED_ATTACKERS if attackers is None else attackers
    E = cam.secrets.detach()
    A_j, K_j = _hypotheses(P, E, P.A + P.B @ E)                              # (N, N, ...)
    with torch.no_grad():
        traj, rec, data = P.explore(cam, substeps)
    eav = data.without_camouflage_record()
    out = {}
    for label, spec in attackers.items():
        try:
            A_t, B_t = _learned_model(P, spec, traj, rec, eav)
        except ArrlError as err:
            out[label] = dict(error=f"{type(err).__name__}: {err}")
            continue
        with torch.no_grad():
            gr = attack_gramians(A_j, P.B, K_j, A_t.unsqueeze(-3), B_t.unsqueeze(-3), P.Q, T_window=P.T_window,
                                 n_harmonics=P.n_harmonics, dt=P.attack_dt if attack_dt is None else attack_dt)
            cd = covert_damage(gr.H_D, gr.H_r, P.eps)
        out[label] = dict(damage=float(cd.value.mean()), per_draw=cd.value.mean(-1).tolist(),
                          realised=float(cd.value.diagonal().mean()),
                          id_error=float(attacker_id_error(A_t, P.A + P.B @ E).mean()))
    return out


# ----------------------------------------------------------------------------------------------------------------------
# The model-free bound (docs/theory.md, section 14, (14.3)): no attacker model at all, only the residual budget.

def _oscillator(m: int, T_window: float, n_harmonics: int, like: torch.Tensor):
    """``(S, L)`` with ``L exp(S tau) c = sum_il c_il e_i phi_l(tau)`` (the basis of :func:`attack_basis`, index
    ``i (2K+1) + l``): a harmonic oscillator per input channel, started at the coefficients ``c``."""
    q = 2 * n_harmonics + 1
    S1 = like.new_zeros(q, q)
    L1 = like.new_zeros(1, q)
    L1[0, 0] = 1 / math.sqrt(T_window)
    for k in range(1, n_harmonics + 1):
        w = 2 * math.pi * k / T_window
        a, b = 2 * k - 1, 2 * k                                     # (cos, sin) of harmonic k
        S1[a, b], S1[b, a] = w, -w
        L1[0, a] = math.sqrt(2 / T_window)
    eye = torch.eye(m, dtype=like.dtype, device=like.device)
    return torch.kron(eye, S1), torch.kron(eye, L1)


def _riccati_value(Ab: torch.Tensor, Fb: torch.Tensor, CC: torch.Tensor, mu: torch.Tensor, T: float, steps: int):
    """``P(0)`` of ``-P' = Ab'P + P Ab + CC + P Fb Fb' P / mu``, ``P(T) = 0`` and a flag: False where the solution
    escapes on ``[0, T]`` (then ``mu`` is below the squared finite-horizon gain). Exact steps of the Hamiltonian
    flow (``matrix_exp``), ``P = Y X^{-1}``; an escape shows as ``det X <= 0`` or a non-positive ``P``."""
    d = Ab.shape[-1]
    h = T / steps
    FF = (Fb @ Fb.transpose(-1, -2)) / mu[..., None, None]
    Ham = torch.cat([torch.cat([-Ab, -FF], -1), torch.cat([CC.expand_as(Ab), Ab.transpose(-1, -2)], -1)], -2)
    Phi = torch.linalg.matrix_exp(h * Ham)
    left, right = Phi[..., :, :d].contiguous(), Phi[..., :, d:].contiguous()     # [P11; P21], [P12; P22]
    P = torch.zeros_like(Ab)
    ok = torch.ones(Ab.shape[:-2], dtype=torch.bool, device=Ab.device)
    eye = torch.eye(d, dtype=Ab.dtype, device=Ab.device)
    rows = torch.arange(1, d + 1, dtype=torch.int32, device=Ab.device)
    for _ in range(steps):
        XY = left + right @ P                                        # [X; Y], one product
        X, Y = XY[..., :d, :], XY[..., d:, :]
        # one LU of X' gives both the sign of det X (the escape test) and P = Y X^{-1} (X' P' = Y')
        LU, piv, _ = torch.linalg.lu_factor_ex(X.transpose(-1, -2))
        dg = LU.diagonal(dim1=-2, dim2=-1)
        flips = (dg < 0).sum(-1) + (piv != rows).sum(-1)
        ok = ok & (flips % 2 == 0) & (dg != 0).all(-1)
        Pn = torch.linalg.lu_solve(LU, piv, Y.transpose(-1, -2)).transpose(-1, -2)
        Pn = 0.5 * (Pn + Pn.transpose(-1, -2))
        ok = ok & torch.isfinite(Pn).flatten(-2).all(-1)
        Pn = torch.where(ok[..., None, None], Pn, P)                 # a failed element keeps its last value
        tol = 1e-9 * torch.linalg.matrix_norm(Pn).clamp_min(1e-300)
        ok = ok & (torch.linalg.cholesky_ex(Pn + tol[..., None, None] * eye).info == 0)
        P = torch.where(ok[..., None, None], Pn, P)
    return P, ok


@dataclass
class ModelFreeBound:
    """Result of :func:`model_free_bound` (``(*b,)`` tensors): value, the bound (14.3); mu, the minimising
    multiplier of the residual budget; exact, ``lambda_max`` of the damage Gramian of the exact-model attack (the
    ``mu -> infinity`` limit, no residual spent); gain2, the lower end of the final search bracket in ``mu``
    (the squared finite-horizon gain from residual to damage when the minimiser sits at the Riccati escape, as
    on the consensus network without camouflage: ``mu`` about 1.1e4)."""

    value: torch.Tensor
    mu: torch.Tensor
    exact: torch.Tensor
    gain2: torch.Tensor


def model_free_bound(A: torch.Tensor, B: torch.Tensor, K: torch.Tensor, Q: torch.Tensor, eps: float, *,
                     T_window: float, n_harmonics: int, steps: int = 100, iters: int = 36) -> ModelFreeBound:
    """Largest damage of ANY covert attack on the loop ``(A, K)`` whose residual energy is within ``eps``.

    The attacker injects ``zeta`` (unit energy, coefficients ``c`` in the class of docs/theory.md, (6.4)) and
    subtracts any sensor signal ``x~``; whatever model produced ``x~``, the residual ``r = x_att - x~`` is some
    signal with ``int ||r||^2 <= eps`` and ``x_att' = A x_att + B zeta - B K r`` (section 6). So

        d_free = max { int x_att'Q x_att : ||c|| <= 1, int ||r||^2 <= eps },

    which bounds (9.1) for every attacker model. Its Lagrangian dual (weak duality, an upper bound),

        d_free <= min_{mu > 0}  lambda_max(P_ww(0; mu)) + mu eps,                                  (14.3)

    where ``P(0; mu)`` is the value matrix of ``sup_r int x_att'Q x_att - mu ||r||^2`` for the state
    ``(x_att, w)`` with ``w`` the oscillator that generates ``zeta`` from ``c`` (Riccati equation, finite
    horizon ``T_window``), ``P_ww`` its block on ``w``. The minimisation over ``mu`` is a golden-section
    search on ``log mu`` (the dual is convex in ``mu``); any ``mu`` gives a valid bound.

    Parameters
    ----------
    A : (*b, n, n); B : (*b, n, m) or (n, m); K : (*b, m, n); Q : (n, n); eps : float, the residual budget
    T_window, n_harmonics : the attack class; steps : Riccati steps over the window; iters : golden-section steps

    Returns
    -------
    ModelFreeBound with ``(*b,)`` tensors (detached).
    """
    if not eps > 0:
        raise ParameterError(f"eps: expected a positive residual-energy budget, got {eps}")
    A, B, K = A.detach(), B.detach(), K.detach()
    n, m = B.shape[-2:]
    batch = broadcast_shapes(A.shape[:-2], B.shape[:-2], K.shape[:-2])
    A, B, K = A.expand(*batch, n, n), B.expand(*batch, n, m), K.expand(*batch, m, n)
    S, L = _oscillator(m, T_window, n_harmonics, A)
    nw = S.shape[0]
    Ab = torch.cat([torch.cat([A, B @ L], -1), torch.cat([A.new_zeros(*batch, nw, n), S.expand(*batch, nw, nw)], -1)],
                   -2)
    Fb = torch.cat([-(B @ K), A.new_zeros(*batch, nw, n)], -2)
    CC = torch.zeros(n + nw, n + nw, dtype=A.dtype, device=A.device)
    CC[:n, :n] = Q.to(A)

    def lam_ok(mu):
        P, ok = _riccati_value(Ab, Fb, CC, mu, T_window, steps)
        return torch.linalg.eigvalsh(P[..., n:, n:])[..., -1], ok

    def f(mu):
        lam, ok = lam_ok(mu)
        return torch.where(ok & torch.isfinite(lam), lam + mu * eps, torch.full_like(lam, float("inf")))

    # a multiplier with no escape (the squared gain may be large on an unstable plant), then the mu -> infinity
    # limit (the exact-model damage) far above it
    big = A.new_full(batch, 1e8 / eps)
    for _ in range(MF_BRACKET_TRIES):
        lam, ok = lam_ok(big)
        if bool(ok.all()):
            break
        big = torch.where(ok, big, big * 1e4)
    exact, ok_x = lam_ok(big * 1e8)
    exact = torch.where(ok_x, exact, torch.full_like(exact, float("inf")))
    hi = torch.log(torch.maximum(big, ((exact.abs() + 1.0) / eps) * 1e3).nan_to_num(1e300, 1e300))
    lo = hi - MF_LOG_RANGE
    g = (5 ** 0.5 - 1) / 2
    a, b = hi - g * (hi - lo), lo + g * (hi - lo)
    fa, fb = f(torch.exp(a)), f(torch.exp(b))
    for _ in range(iters):
        # unimodal in log mu: +inf (escape) below the squared gain, then convex; an infinite left point moves right
        left = (fa <= fb) & torch.isfinite(fa)
        hi = torch.where(left, b, hi)
        lo = torch.where(left, lo, a)
        new = torch.where(left, hi - g * (hi - lo), lo + g * (hi - lo))
        fn = f(torch.exp(new))
        a, b, fa, fb = (torch.where(left, new, b), torch.where(left, a, new),
                        torch.where(left, fn, fb), torch.where(left, fa, fn))
    best = torch.minimum(fa, fb)
    mu = torch.exp(torch.where(fa <= fb, a, b))
    gain2 = torch.exp(lo)
    return ModelFreeBound(value=best, mu=mu, exact=exact, gain2=gain2)
