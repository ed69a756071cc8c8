"""Camouflage designs assessed on a nonlinear plant whose linearisation they were designed for
(docs/theory.md, sections 7, 9 and 12).

A design is made on the linear model ``z' = A z + B v`` of a :class:`~arrl_torch.design.DesignProblem`;
:func:`assess_nonlinear` runs every design on the nonlinear plant (e.g. the reduced flux-decay grid,
:meth:`arrl_torch.systems.grid.FluxDecayGrid.reduced_plant`) and reports, per design,

(a) the learner: the reduced ARRL gain learned from an *antithetic pair* of camouflaged explorations
    (probe ``+u0`` from the problem's ``x0`` and ``-u0`` from ``-x0``, the same ``F(t)``; ``x0 = 0``, the
    equilibrium, on the Kundur problem; :func:`antithetic_data`: the quadratic
    interval integrals added row by row, which cancels the leading bias of the quadratic nonlinearity),
    against the LQR gain of the linearisation; also from the ``+u0`` run alone;
(b) the eavesdropper: the least-squares model ``(A~, B~)`` from the camouflaged nonlinear record
    (``(x, u)`` without ``psi``; the same pair, its linear integrals subtracted), its error against the
    linearisation's ``A``; also from the ``+u0`` run alone;
(c) the covert attack built on that model: its most damaging unit-energy signal of the Fourier attack
    class (Lemma 1 as if ``(A~, B~)`` were exact; docs/theory.md, section 6), scaled to the energy
    ``attack_energy``, launched from the equilibrium on the nonlinear plant under the learned gain (under
    ``K_reference`` when ``learn_gain=False``). The
    residual-energy detector (docs/theory.md, section 8) with threshold ``eps * attack_energy`` (the
    design problem's covert budget ``eps`` is per unit attack energy; the linear residual scales with the
    energy) gives the detection time; optionally the chi-square residual test of the designer's own model
    under measurement noise gives a detection probability and the false-alarm rate;
(d) the ISS bound: ``||psi(t)||_2 <= gamma ||z(t)||_2`` at every RK4 stage of the nonlinear camouflaged
    trajectories (margin ``1 - max ||psi|| / (gamma ||z||)``), and the state bound of docs/theory.md,
    section 7 for the linearisation, when its small-gain condition holds.

Nothing here is specific to one grid: any plant with ``n, m, f(t, z, v)`` on the problem's coordinates (a
:class:`~arrl_torch.systems.grid.FluxDecayGrid` of any case through ``reduced_plant()``; :class:`ScaledPlant` when
the problem is posed in scaled coordinates ``S z``, e.g. states divided by their RMS).
"""
from __future__ import annotations

import math
import time
from typing import Mapping, Optional

import scipy.linalg
import torch

from ..attacks import attack_gramians, simulate_covert_attack
from ..data import IntervalData, interval_data
from ..detect import ResidualDetector, ResidualEnergyDetector, add_measurement_noise
from ..errors import (ConvergenceError, ISSBoundError, ParameterError, RankConditionError, ShapeError,
                      StabilityError)
from ..identify import identify_ls
from ..learn import learn
from ..metrics import detection_time, relative_error
from ..signals import FourierAttack, ScalarCamouflage, SumOfSines
from ..simulate import simulate, stage_times
from .problem import DesignProblem

__all__ = ["assess_nonlinear", "antithetic_data", "iss_ratio", "iss_state_bound", "ScaledPlant", "NONLINEAR_DEFAULTS"]

# Linearisation consistency: the plant's Jacobian at the equilibrium against the problem's (A, B).
LINEARISATION_RTOL = 1e-6
# Learning failures that are findings of a design on the nonlinear plant (the data's bias can make K0 look
# destabilising or the data rank-deficient), reported with their message instead of a number.
LEARN_FAILURES = (StabilityError, ConvergenceError, RankConditionError)

NONLINEAR_DEFAULTS = dict(substeps=10, attack_substeps=1, attack_energy=1e-3, noise_level=1e-3, n_noise_runs=0,
                          false_alarm=0.01, iss_rtol=1e-9)


# Fields of IntervalData that are quadratic in the state and input (even in the probe's sign) and linear (odd).
_EVEN = ("dxx", "Ixx", "Ixu", "Ixpsi")
_ODD = ("dx", "Ix", "Iu", "Ipsi")


def antithetic_data(plus: IntervalData, minus: IntervalData) -> IntervalData:
    """The interval data of an antithetic pair: explorations from the equilibrium with the probe ``+u0`` and ``-u0``.

    The quadratic integrals (``dxx, Ixx, Ixu, Ixpsi``: even in the probe's sign at first order) are *added* row
    by row and the linear ones (``dx, Ix, Iu, Ipsi``: odd) *subtracted*. Either combination doubles the
    small-signal part and cancels the terms of the other parity in the probe amplitude ``a``: for a plant with
    a quadratic nonlinearity, the ``a^3`` bias of the quadratic integrals (against their ``a^2`` signal) and
    the ``a^2`` bias of the linear ones (against ``a``), so the learner (quadratic integrals) and the
    least-squares identifier (linear ones) are both left with a bias one order higher. (Adding the linear
    integrals would cancel their signal: ``u0`` drops out.)

    Parameters
    ----------
    plus, minus : IntervalData, the same batch shape, ``L``, ``n``, ``m``, ``T`` and camouflage presence

    Returns
    -------
    IntervalData (``rel_error`` the larger of the two)

    Raises
    ------
    ShapeError
        The two data sets differ in a shape, or one carries a camouflage record and the other not.
    ParameterError
        Different interval lengths ``T``.
    """
    if (plus.Ixpsi is None) != (minus.Ixpsi is None):
        raise ShapeError("minus: expected a camouflage record exactly when plus has one")
    if abs(plus.T - minus.T) > 1e-12 * max(abs(plus.T), 1.0):
        raise ParameterError(f"minus: interval length T = {minus.T} s, expected plus's {plus.T} s")
    out = {}
    for name in _EVEN + _ODD:
        a, b = getattr(plus, name), getattr(minus, name)
        if a is None:
            out[name] = None
            continue
        if a.shape != b.shape:
            raise ShapeError(f"minus.{name}: expected shape {tuple(a.shape)} (plus's), got {tuple(b.shape)}")
        out[name] = a + b if name in _EVEN else a - b
    errs = [e for e in (plus.rel_error, minus.rel_error) if e is not None]
    return IntervalData(**out, T=plus.T, rel_error=max(errs) if errs else None)


def iss_ratio(t: torch.Tensor, x: torch.Tensor, psi: torch.Tensor, gamma: float, *,
              x_floor: float = 0.0) -> torch.Tensor:
    """``max_t ||psi(t)||_2 / (gamma ||x(t)||_2)`` per batch element (1 is the ISS bound ``gamma``).

    Parameters
    ----------
    t : (T,) tensor, times (only its length is checked)
    x : (*batch, T, n) tensor, states; psi : (*batch, T, m) tensor, the camouflage ``F(t) x(t)``
    gamma : float > 0
    x_floor : float >= 0, times with ``||x|| <= x_floor`` are skipped (``psi = 0`` there; at the equilibrium the
        ratio is undefined)

    Returns
    -------
    (*batch,) tensor (0 where every state is below the floor)
    """
    if not gamma > 0:
        raise ParameterError(f"gamma: expected a positive ISS bound, got {gamma}")
    if x.dim() < 2 or psi.dim() < 2 or x.shape[-2] != t.shape[-1] or psi.shape[-2] != t.shape[-1]:
        raise ShapeError(f"x, psi: expected (*batch, {t.shape[-1]}, n) and (*batch, {t.shape[-1]}, m), got "
                         f"{tuple(x.shape)} and {tuple(psi.shape)}")
    nx = torch.linalg.vector_norm(x, dim=-1)
    npsi = torch.linalg.vector_norm(psi, dim=-1)
    ok = nx > x_floor
    r = torch.where(ok, npsi / (gamma * torch.where(ok, nx, torch.ones_like(nx))), torch.zeros_like(nx))
    return r.amax(-1)


def iss_state_bound(A_s: torch.Tensor, B: torch.Tensor, gamma: float, u_sup: float, *, n_lambda: int = 19,
                    horizon: Optional[float] = None, n_t: int = 2000, x0_norm: float = 0.0) -> dict:
    """The state bound of docs/theory.md, section 7 for ``x' = (A_s + B F(t)) x + B u0``, ``||x(0)|| = x0_norm``.

    With ``||exp(A_s t)||_2 <= kappa exp(-lambda t)`` and ``sup ||F(t)||_2 <= gamma``, Gronwall's inequality gives
    ``||x(t)|| <= kappa ||x(0)|| + kappa ||B|| sup||u0|| / (lambda - kappa ||B|| gamma)`` when
    ``kappa ||B|| gamma < lambda``.
    ``kappa(lambda) = max_t ||exp(A_s t)|| exp(lambda t)`` is evaluated on ``n_t`` times over ``horizon``
    (default 30 / alpha, ``alpha = -max Re eig(A_s)``) for ``n_lambda`` values ``lambda = alpha k / (n_lambda + 1)``;
    the smallest small-gain ratio ``kappa ||B|| gamma / lambda`` is kept.

    Parameters
    ----------
    A_s : (n, n) tensor, Hurwitz; B : (n, m) tensor; gamma : float >= 0; u_sup : float >= 0, ``sup ||u0(t)||_2``
    x0_norm : float >= 0, ``||x(0)||_2`` (0: from the equilibrium)

    Returns
    -------
    dict: ``alpha``, ``lambda``, ``kappa``, ``small_gain_ratio`` (< 1: the bound holds), ``bound`` (None when
    the small-gain condition fails)

    Raises
    ------
    StabilityError
        ``A_s`` is not Hurwitz.
    """
    if A_s.dim() != 2 or A_s.shape[0] != A_s.shape[1] or B.dim() != 2 or B.shape[0] != A_s.shape[0]:
        raise ShapeError(f"A_s, B: expected (n, n) and (n, m), got {tuple(A_s.shape)} and {tuple(B.shape)}")
    alpha = float(-torch.linalg.eigvals(A_s).real.max())
    if not alpha > 0:
        raise StabilityError(f"A_s: expected a Hurwitz matrix (the exploration loop), got spectral abscissa {-alpha:.4g}")
    T = 30.0 / alpha if horizon is None else float(horizon)
    h = T / n_t
    step = scipy.linalg.expm(A_s.detach().cpu().double().numpy() * h)
    import numpy as np
    M = np.eye(A_s.shape[0])
    norms = np.empty(n_t + 1)
    norms[0] = 1.0
    for k in range(1, n_t + 1):
        M = M @ step
        norms[k] = np.linalg.norm(M, 2)
    ts = h * np.arange(n_t + 1)
    nB = float(torch.linalg.matrix_norm(B.detach(), ord=2))
    best = None
    for k in range(1, n_lambda + 1):
        lam = alpha * k / (n_lambda + 1)
        kappa = float((norms * np.exp(lam * ts)).max())
        ratio = kappa * nB * gamma / lam
        if best is None or ratio < best["small_gain_ratio"]:
            best = dict(alpha=alpha, **{"lambda": lam}, kappa=kappa, small_gain_ratio=ratio)
    holds = best["small_gain_ratio"] < 1
    best["bound"] = (best["kappa"] * float(x0_norm) + best["kappa"] * nB * u_sup
                     / (best["lambda"] * (1 - best["small_gain_ratio"]))) if holds else None
    best["norm_B"] = nB
    return best


class _Stacked:
    """``F(t)`` of several designs stacked: ``(D, m, n)`` (zeros for ``None``).

    The values on ``t_grid`` (the simulator's RK4 stage times) are computed once, vectorised per design; a call
    at one of those times is a look-up, any other time is evaluated."""

    def __init__(self, cams, m, n, t_grid, dtype, device):
        self.cams, self.m, self.n = list(cams), m, n
        self._zero = torch.zeros(m, n, dtype=dtype, device=device)
        self.t_grid = t_grid
        self._t = t_grid.tolist()
        self._step = self._t[1] - self._t[0] if len(self._t) > 1 else 1.0
        with torch.no_grad():
            self.values = torch.stack([_on_times(c, t_grid, m, n) for c in self.cams])       # (D, T, m, n)

    def _one(self, cam, t):
        if cam is None:
            return self._zero
        F = cam(t)
        if F.shape[-2:] != (self.m, self.n) or F.numel() != self.m * self.n:
            raise ShapeError(f"designs: a camouflage returned F(t) of shape {tuple(F.shape)}, expected "
                             f"({self.m}, {self.n}) (a batch of one design is accepted)")
        return F.reshape(self.m, self.n)

    def __call__(self, t):
        tf = float(t)
        k = int(round((tf - self._t[0]) / self._step))
        if 0 <= k < len(self._t) and abs(self._t[k] - tf) <= 1e-9 * self._step:
            return self.values[:, k]
        return torch.stack([self._one(c, t) for c in self.cams])


def _on_times(cam, t: torch.Tensor, m: int, n: int) -> torch.Tensor:
    """``F`` of one design on the times ``t (T,)``: ``(T, m, n)`` (zeros without camouflage)."""
    if cam is None:
        return t.new_zeros(t.shape[0], m, n)
    if hasattr(cam, "grid_values"):
        F = cam.grid_values(t)
    elif isinstance(cam, ScalarCamouflage):
        F = cam.f(t)[..., None, None] * cam.M
    else:
        F = torch.stack([cam(tk) for tk in t])
    if F.numel() == m * n:                                         # a constant family gives one time
        return F.reshape(1, m, n).expand(t.shape[0], m, n)
    if F.numel() != t.shape[0] * m * n:
        raise ShapeError(f"designs: a camouflage gave values of shape {tuple(F.shape)} on {t.shape[0]} times, "
                         f"expected ({t.shape[0]}, {m}, {n}) (a batch of one design is accepted)")
    return F.reshape(t.shape[0], m, n)


class _SignedProbe:
    """The probe with a sign per leading batch element: ``(2, 1, m)`` for signs ``(+1, -1)``."""

    def __init__(self, probe, signs):
        self.probe, self.signs = probe, signs
        self.freq = getattr(probe, "freq", None)

    def __call__(self, t):
        return self.signs[:, None, None] * self.probe(t)


class ScaledPlant:
    """A plant in scaled coordinates ``y = S z`` (``S = diag(scale)``): ``y' = S f(t, S^-1 y, v)``.

    For a design problem posed in normalised coordinates (states divided by their exploration RMS, as a learner
    on a stiff grid needs); its linearisation is ``(S A S^-1, S B)`` when the plant's is ``(A, B)``.

    Parameters
    ----------
    plant : a grid with ``reduced_plant()`` or a plant with ``n``, ``m``, ``f(t, z, v)`` (optionally ``linearize()``)
    scale : (n,) tensor, positive finite

    Raises
    ------
    ShapeError
        ``scale`` is not ``(n,)``.
    ParameterError
        A non-positive or non-finite entry of ``scale``.
    """

    def __init__(self, plant, scale: torch.Tensor):
        self.plant = _as_plant(plant)
        self.n, self.m = self.plant.n, self.plant.m
        if not isinstance(scale, torch.Tensor) or scale.shape != (self.n,):
            raise ShapeError(f"scale: expected a tensor of shape ({self.n},), got "
                             f"{tuple(scale.shape) if isinstance(scale, torch.Tensor) else type(scale).__name__}")
        if not bool(torch.isfinite(scale).all() & (scale > 0).all()):
            raise ParameterError(f"scale: expected positive finite entries, got min {float(scale.min()):.3g}, "
                                 f"max {float(scale.max()):.3g}")
        self.scale = scale
        self.dtype = getattr(self.plant, "dtype", scale.dtype)
        self.device = getattr(self.plant, "device", scale.device)

    def f(self, t, y: torch.Tensor, v: Optional[torch.Tensor] = None) -> torch.Tensor:
        """``dy/dt`` for ``y (*batch, n)``, ``v (*batch, m)`` -> ``(*batch, n)``."""
        s = self.scale.to(y)
        return self.plant.f(t, y / s, v) * s

    def linearize(self):
        """``(S A S^-1 (n, n), S B (n, m))`` from the plant's ``linearize()``."""
        if not hasattr(self.plant, "linearize"):
            raise ParameterError(f"plant: {type(self.plant).__name__} has no linearize()")
        A, B = self.plant.linearize()
        s = self.scale.to(A)
        return s[:, None] * A / s[None, :], s[:, None] * B


def _as_plant(plant):
    if hasattr(plant, "reduced_plant") and callable(plant.reduced_plant):
        return plant.reduced_plant()
    for a in ("n", "m", "f"):
        if not hasattr(plant, a):
            raise ParameterError(f"plant: expected a grid with reduced_plant() or a plant with n, m, f(t, x, v), "
                                 f"got {type(plant).__name__} without {a!r}")
    return plant


def _check_linearisation(plant, P: DesignProblem):
    if (plant.n, plant.m) != (P.n, P.m):
        raise ShapeError(f"plant: {plant.n} states and {plant.m} inputs, the design problem has n = {P.n}, m = {P.m}")
    if not hasattr(plant, "linearize"):
        return None
    A, B = plant.linearize()
    eA = float(relative_error(A.to(P.A), P.A))
    eB = float(relative_error(B.to(P.B), P.B))
    if max(eA, eB) > LINEARISATION_RTOL:
        raise ParameterError(f"plant: its linearisation differs from the design problem's model (relative error "
                             f"A {eA:.3g}, B {eB:.3g}; expected <= {LINEARISATION_RTOL:g}): the designs were made for "
                             "another plant")
    return max(eA, eB)


def assess_nonlinear(plant, problem: DesignProblem, designs: Mapping[str, object], *,
                     n_samples: Optional[int] = None, substeps: int = 10, attack_dt: Optional[float] = None,
                     attack_substeps: int = 1, attack_energy: float = 1e-3, noise_level: float = 1e-3,
                     n_noise_runs: int = 0, false_alarm: float = 0.01, seed: int = 0, iss_rtol: float = 1e-9,
                     on_violation: str = "raise", K_reference: Optional[torch.Tensor] = None,
                     attack_horizon: Optional[float] = None, single: bool = True, n_t_bound: int = 2000,
                     learn_gain: bool = True) -> dict:
    """Assess camouflage designs on the nonlinear plant (module docstring, items (a)-(d)).

    Parameters
    ----------
    plant : a grid with ``reduced_plant()`` (e.g. :class:`~arrl_torch.systems.kundur.KundurGrid`, or
        :class:`~arrl_torch.systems.grid.FluxDecayGrid` of any case) or a plant with ``n``, ``m``, ``f(t, z, v)``
        on the problem's coordinates (deviations from the equilibrium; :class:`ScaledPlant` for scaled ones); with a
        ``linearize()`` method its Jacobian must match ``problem.A, problem.B`` (relative 1e-6)
    problem : DesignProblem, the linear design problem (probe, initial state ``x0`` (the ``-u0`` run starts from
        ``-x0``), exploration feedback ``K_explore``, ``dt``, weights, ``K0``, ``gamma``, attack window and class,
        ``eps``)
    designs : mapping name -> camouflage ``F(t) -> (m, n)`` (or ``(1, m, n)``), or None (no camouflage)
    n_samples : exploration samples of each run of the pair (default the problem's)
    substeps : RK4 steps per sample of the nonlinear explorations
    attack_dt : attack-window sample step (default ``problem.attack_dt_eval``); attack_substeps : RK4 steps per sample
    attack_energy : ``int ||zeta||^2 dt`` of the attack (its effect on the nonlinear plant depends on the size)
    noise_level : detector noise std per state, relative to the state's RMS in the ``+u0`` exploration
    n_noise_runs : noisy Monte Carlo runs of the chi-square test (0: no noise study)
    false_alarm : stated false-alarm probability per run of the chi-square test
    seed : noise seed
    iss_rtol : relative tolerance of the ISS check
    on_violation : ``"raise"`` (ISSBoundError) or ``"flag"`` (``iss_respected`` False) when
        ``||psi|| > gamma (1 + iss_rtol) ||z||`` at some stage
    K_reference : (m, n) gain the learned ones are compared with (default ``problem.K_model``, the LQR gain of the
        linearisation)
    attack_horizon : seconds of the attack window simulated (default the whole window ``problem.T_window``; a
        shorter horizon reports the detection, damage and energies over its first ``attack_horizon`` seconds)
    single : also learn and identify from the ``+u0`` run alone (the ``*_single`` entries; None otherwise)
    n_t_bound : time points of the state bound's ``kappa`` (:func:`iss_state_bound`)
    learn_gain : learn the reduced ARRL gains (False: a smoke run on data too short to learn from; the
        ``reduced_arrl_*`` entries are None, ``gain_learned`` False, and the attack runs under ``K_reference``)

    Returns
    -------
    dict: ``designs`` (name -> dict of numbers: ``reduced_arrl_K_error``, ``reduced_arrl_K_error_single``,
    ``eavesdropper_error``, ``eavesdropper_error_single``, ``eavesdropper_B_error``, ``attack_detected``,
    ``detection_time_s`` (seconds after the attack start, None if never), ``residual_energy``, ``detector_threshold``,
    ``attack_damage`` (``int z'Q z`` on the plant over the horizon), ``attack_damage_predicted`` (the same of the
    attacker's model state ``x~``: what its model predicts), ``attack_damage_predicted_window`` (its model's
    ``lambda_max(H_D)`` times the energy, the whole window), ``hidden_energy``, ``detection_probability``,
    ``false_alarm_rate`` (with ``n_noise_runs``), ``sup_norm_F``, ``iss_ratio``, ``iss_margin``, ``iss_respected``,
    ``state_max``, ``state_bound_margin``, ``max_abs_state`` (per state, both runs), ...), ``state_bound`` (:func:`iss_state_bound`), ``setup`` (the numbers used) and
    ``_objects`` (tensors: ``t``, ``z_plus`` (D, S+1, n) the ``+u0`` explorations, ``K`` and ``models`` per design
    (the learned gain from the pair or None, the eavesdropper's :class:`~arrl_torch.identify.IdentifiedModel`),
    ``attack`` (the attack runs' times, states, residual energies, threshold))

    Raises
    ------
    ParameterError
        Empty ``designs``, an unknown ``on_violation``, non-positive ``attack_energy``, a plant whose
        linearisation is not the problem's.
    ISSBoundError
        ``on_violation="raise"`` and a design exceeds ``gamma`` on the nonlinear trajectory.
    """
    if not designs:
        raise ParameterError("designs: expected at least one design (name -> camouflage or None)")
    if on_violation not in ("raise", "flag"):
        raise ParameterError(f"on_violation: expected 'raise' or 'flag', got {on_violation!r}")
    if attack_horizon is not None and not 0 < attack_horizon <= problem.T_window:
        raise ParameterError(f"attack_horizon: expected a time in (0, T_window = {problem.T_window:g}] s, got "
                             f"{attack_horizon}")
    if not attack_energy > 0:
        raise ParameterError(f"attack_energy: expected a positive attack energy, got {attack_energy}")
    if not noise_level >= 0:
        raise ParameterError(f"noise_level: expected >= 0, got {noise_level}")
    P = problem
    plant = _as_plant(plant)
    lin_err = _check_linearisation(plant, P)
    names = list(designs)
    D, n, m = len(names), P.n, P.m
    kw = dict(dtype=P.A.dtype, device=P.A.device)
    S = P.n_samples if n_samples is None else int(n_samples)
    adt = P.attack_dt_eval if attack_dt is None else float(attack_dt)
    K_ref = P.K_model if K_reference is None else torch.as_tensor(K_reference, **kw)
    if K_ref.shape != (m, n):
        raise ShapeError(f"K_reference: expected shape ({m}, {n}), got {tuple(K_ref.shape)}")

    clock = {"start": time.process_time()}
    # (a), (b): one batched exploration, (sign, design); the -u0 run starts from -x0.
    signs = torch.tensor([1.0, -1.0], **kw)
    t_stages = stage_times(P.t0, P.dt, S, substeps, **kw)
    cam = _Stacked([designs[k] for k in names], m, n, t_stages, **kw)
    probe = (SumOfSines(signs.reshape(2, 1, 1, 1) * P.probe.amplitude, P.probe.freq, P.probe.phase)
             if type(P.probe) is SumOfSines else _SignedProbe(P.probe, signs))
    with torch.no_grad():
        x0 = signs[:, None, None] * P.x0.to(**kw).reshape(1, 1, n).expand(2, D, n)
        traj = simulate(plant, x0, dt=P.dt, n_samples=S, substeps=substeps,
                        probe=probe, camouflage=cam, t0=P.t0, K=P.K_explore,
                        record_stages=True)
    data = interval_data(traj)
    clock["explore"] = time.process_time()
    plus, minus = data.batch_element(0), data.batch_element(1)
    pair = antithetic_data(plus, minus)
    st = traj.stages
    ts = st.t.reshape(-1)
    zs = st.x.reshape(2, D, -1, n)
    psis = st.psi.reshape(2, D, -1, m)
    x_floor = 1e-12 * float(zs.abs().max())
    ratio = iss_ratio(ts, zs, psis, P.gamma, x_floor=x_floor).amax(0)                         # (D,)
    supF = torch.linalg.matrix_norm(cam.values, ord=2).amax(-1)                                  # (D,)
    A_s = P.A - P.B @ P.K_explore if P.K_explore is not None else P.A
    u0 = st.u[0, 0].reshape(-1, m)                       # the +u0 run: recorded u = u0 - K_explore z
    if P.K_explore is not None:
        u0 = u0 + st.x[0, 0].reshape(-1, n) @ P.K_explore.mT
    u_sup = float(torch.linalg.vector_norm(u0, dim=-1).max())
    sb = iss_state_bound(A_s, P.B, P.gamma, u_sup, n_t=n_t_bound, x0_norm=float(torch.linalg.vector_norm(P.x0)))
    violations = [(names[d], float(ratio[d])) for d in range(D) if float(ratio[d]) > 1 + iss_rtol]
    if violations and on_violation == "raise":
        k, r = violations[0]
        raise ISSBoundError(f"designs[{k!r}]: ||psi(t)||_2 reaches {r:.6g} gamma ||z(t)||_2 on the nonlinear "
                            f"trajectory (gamma = {P.gamma:.6g}, tolerance {iss_rtol:g}); expected <= gamma ||z||")

    clock["iss"] = time.process_time()
    rows, objs = {}, dict(t=traj.t, z_plus=traj.x[0], names=names)
    Ks, models = [], []
    for d, name in enumerate(names):
        r = {}
        for tag, dd in (("", pair.batch_element(d)), ("_single", plus.batch_element(d) if single else None)):
            if dd is None:
                for key in ("reduced_arrl_K_error", "reduced_arrl_failure", "eavesdropper_error", "eavesdropper_B_error"):
                    r[key + tag] = None
                continue
            try:
                if not learn_gain:
                    K = K_ref
                    r[f"reduced_arrl_K_error{tag}"] = r[f"reduced_arrl_failure{tag}"] = None
                else:
                    K = learn(dd, P.Q, P.R, P.K0, algorithm="reduced", tol=1e-12).K
                    r[f"reduced_arrl_K_error{tag}"] = float(relative_error(K, K_ref))
                    r[f"reduced_arrl_failure{tag}"] = None
            except LEARN_FAILURES as exc:
                K = None
                r[f"reduced_arrl_K_error{tag}"] = None
                r[f"reduced_arrl_failure{tag}"] = f"{type(exc).__name__}: {exc}"
            if tag == "":
                Ks.append(K)
            eav = dd.without_camouflage_record()
            mod = identify_ls(eav)
            r[f"eavesdropper_error{tag}"] = float(relative_error(mod.A, P.A))
            r[f"eavesdropper_B_error{tag}"] = float(relative_error(mod.B, P.B))
            if tag == "":
                models.append(mod)
        if not learn_gain:
            r["gain_learned"] = False
        r["sup_norm_F"] = float(supF[d])
        r["iss_ratio"] = float(ratio[d])
        r["iss_margin"] = 1.0 - float(ratio[d])
        r["iss_respected"] = float(ratio[d]) <= 1 + iss_rtol
        zmax = float(torch.linalg.vector_norm(zs[:, d], dim=-1).max())
        r["state_max"] = zmax
        r["state_bound_margin"] = None if sb["bound"] is None else 1.0 - zmax / sb["bound"]
        xa = traj.x[:, d].abs().amax((0, 1))
        r["max_abs_state"] = xa.tolist()
        rows[name] = r

    objs["K"] = dict(zip(names, Ks))
    objs["models"] = dict(zip(names, models))
    clock["learn_identify"] = time.process_time()
    # (c): the attack of each design's eavesdropper on the nonlinear plant, under the learned gain.
    att = [d for d in range(D) if Ks[d] is not None]
    objs["attack"] = {}
    if att:
        Kb = torch.stack([Ks[d] for d in att])
        At = torch.stack([models[d].A for d in att])
        Bt = torch.stack([models[d].B for d in att])
        with torch.no_grad():
            G = attack_gramians(At, Bt, Kb, At, Bt, P.Q, T_window=P.T_window, n_harmonics=P.n_harmonics, dt=adt)
            finite = torch.isfinite(G.H_D.flatten(-2)).all(-1)
            HD = torch.where(finite[:, None, None], G.H_D, torch.eye(G.H_D.shape[-1], **kw))
            lam, V = torch.linalg.eigh(0.5 * (HD + HD.mT))
            c = V[..., -1] * math.sqrt(attack_energy)
            atk = FourierAttack(c, m, T_window=P.T_window, n_harmonics=P.n_harmonics)
            T_end = P.T_window if attack_horizon is None else float(attack_horizon)
            run = simulate_covert_attack(plant, torch.zeros(len(att), n, **kw), Kb, At, Bt, atk, t_start=0.0,
                                         T_end=T_end, dt=adt, substeps=attack_substeps)
        thr = P.eps * attack_energy
        det = ResidualEnergyDetector(thr)
        res = run.residual
        stat = det.statistic(run.t, res)
        alarm = stat > thr
        tdet = detection_time(run.t, alarm, 0.0)
        w = torch.ones_like(run.t)
        w[0] = w[-1] = 0.5
        trap = lambda e: float((e * w).sum() * adt)                                      # noqa: E731
        if n_noise_runs:
            sigma = noise_level * torch.sqrt((traj.x[0] ** 2).mean(-2)).clamp_min(1e-300)   # (D, n)
        for j, d in enumerate(att):
            r = rows[names[d]]
            td = float(tdet[j])
            r["attack_model_finite"] = bool(finite[j])
            r["attack_detected"] = not math.isnan(td)
            r["detection_time_s"] = None if math.isnan(td) else td
            r["residual_energy"] = float(stat[j, -1])
            r["detector_threshold"] = thr
            r["attack_damage"] = trap(torch.einsum("ti,ij,tj->t", run.x[j], P.Q, run.x[j]))
            # what the attacker's model predicts: with x_free = 0 and a covert attack, x = x~
            r["attack_damage_predicted"] = trap(torch.einsum("ti,ij,tj->t", run.x_tilde[j], P.Q, run.x_tilde[j]))
            r["attack_damage_predicted_window"] = float(lam[j, -1]) * attack_energy
            r["hidden_energy"] = trap((run.x_tilde[j] ** 2).sum(-1))
            r["attack_max_abs_state"] = run.x[j].abs().amax(0).tolist()
            if n_noise_runs:
                designer = identify_ls(pair.batch_element(d), input="total")
                rd = ResidualDetector.design(designer.A, designer.B, Ks[d], adt, sigma[d], (0.0, T_end),
                                             false_alarm=false_alarm)
                free = add_measurement_noise(run.x_attack_free[j], sigma[d], n_runs=n_noise_runs, seed=seed)
                attacked = run.xbar[j] + (free - run.x_attack_free[j])
                a_att = (rd.chi2_statistic(run.t, attacked) > rd.chi2_threshold).any(-1)
                a_free = (rd.chi2_statistic(run.t, free) > rd.chi2_threshold).any(-1)
                r["detection_probability"] = float(a_att.double().mean())
                r["false_alarm_rate"] = float(a_free.double().mean())
                r["noise_runs"] = int(n_noise_runs)
        objs["attack"] = dict(names=[names[d] for d in att], t=run.t, x=run.x, residual_energy=stat,
                              threshold=thr)
    clock["attack"] = time.process_time()
    for name in names:
        rows[name].setdefault("attack_detected", None)
        rows[name].setdefault("detection_time_s", None)
    setup = dict(n_samples=S, dt=P.dt, substeps=substeps, attack_dt=adt, attack_substeps=attack_substeps,
                 attack_energy=attack_energy, detector_threshold=P.eps * attack_energy, noise_level=noise_level,
                 n_noise_runs=n_noise_runs, false_alarm=false_alarm, gamma=P.gamma, iss_rtol=iss_rtol,
                 linearisation_error=lin_err, u_sup=u_sup, exploration_s=S * P.dt, T_window=P.T_window,
                 attack_horizon=P.T_window if attack_horizon is None else float(attack_horizon))
    if not learn_gain:
        setup["gain_learned"] = False
    keys = list(clock)
    setup["cpu_seconds"] = {k: clock[k] - clock[keys[i - 1]] for i, k in enumerate(keys) if i}
    return dict(designs=rows, state_bound=sb, setup=setup, _objects=objs)
