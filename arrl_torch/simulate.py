"""Batched fixed-step RK4 simulation with the ADP interval integrals as extra states.

The plant is anything with ``n``, ``m`` and ``f(t, x, v) -> dx/dt`` (``x : (*batch, n)``,
``v : (*batch, m)``); :class:`~arrl_torch.systems.LinearSystem` is one. During exploration the plant
receives ``v = u + psi`` with the recorded control ``u = u0(t) - K_expl x`` and the camouflage
``psi = F(t) x``. All inputs are evaluated at the RK stages (continuous in time).

The integrands ``x (x) x`` (symmetric reduction), ``x (x) u``, ``x (x) psi``, ``x`` and ``u`` are
integrated as extra states of the same ODE and reset at every sample, so the per-sample integrals
are exactly what RK4 on the augmented system gives: as accurate as the state itself. They are formed
from the stage values of each sample in two contractions (RK4 on a quadrature state is the
stage-weighted sum, below), not stage by stage.

Two paths give the same RK4 (equal up to rounding, both checked against ``solve_ivp`` in the tests):
any plant runs stage by stage, with the probe and camouflage of each sample evaluated on its stage
times in one call; a :class:`~arrl_torch.systems.LinearSystem` runs through the RK4 step maps: with
``M(t) = A - B K + B F(t)`` one step is affine, ``x_{k+1} = Phi_k x_k + c_k``, and so is every stage
argument, so the maps of all steps are built in a few batched operations and only the recurrence over
samples is sequential (blocks of samples bound the memory of large batches). When ``A``, ``B``, ``K`` and
``F(t)`` carry no batch dims (a batch of initial states, probes or noise draws on one plant), the maps of
each block are built once for all systems and the batch runs in tiles of (samples x systems) that stay in
cache; for no, constant or scalar camouflage ``F(t) = f(t) F0`` the integrals involving ``u = u0 - K x`` and
``psi = F(t) x`` are formed from those of ``x`` and ``u0`` (docs/theory.md, section 4).

RK4 applied to a quadrature state ``z' = g(t, x)`` is the stage-weighted sum ``h/6 (1, 2, 2, 1)`` of
``g`` at the stage arguments (docs/theory.md, section 4). :func:`rk4_step` is the package's one RK4
step and returns that sum as well when asked; ``simulate(..., record_stages=True)`` keeps the stage
times, states and inputs (:class:`StageRecord`), so any other integrand ``g(t) x(t)`` can be
integrated after the run at the same accuracy, differentiably, without re-simulating.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Optional

import torch
from torch import _VF

from ._checks import (ShapeError, _batch_indices, as_matrix, as_tensor, check_count, check_finite, check_increasing,
                      check_plant, check_scalar)
from .linalg import sym_pairs
from .signals import check_iss
from .signals.grid import on_grid as _on_grid
from .errors import NonFiniteError, ParameterError
from ._checks import broadcast_shapes

__all__ = ["Trajectory", "StageRecord", "simulate", "odeint_rk4", "rk4_step", "stage_times"]

# RK4's stage weights: the step is h/6 (k1 + 2 k2 + 2 k3 + k4).
RK4_WEIGHTS = (1.0, 2.0, 2.0, 1.0)


def rk4_step(fun: Callable, t, y: torch.Tensor, h, *, quadrature: bool = False):
    """One classical RK4 step of ``y' = fun(t, y)`` from ``t`` to ``t + h``.

    Parameters
    ----------
    fun : callable ``(t, y : (*batch, d)) -> (*batch, d)``; with ``quadrature=True`` it returns a pair
        ``(dy, g)``: ``g : (*batch, q)`` is the integrand of quadrature states ``z' = g(t, y)``, evaluated
        at the stage but not fed back
    t : float or 0-dim tensor
    y : (*batch, d) tensor
    h : float or 0-dim tensor, the step
    quadrature : bool

    Returns
    -------
    ``y(t + h)``; with ``quadrature=True`` the pair ``(y(t + h), int_t^{t+h} g)``, the increment RK4 on
    the augmented system ``[y, z]`` gives (docs/theory.md, section 4).
    """
    def split(r):
        return r if quadrature else (r, None)

    k1, g1 = split(fun(t, y))
    k2, g2 = split(fun(t + h / 2, y + h / 2 * k1))
    k3, g3 = split(fun(t + h / 2, y + h / 2 * k2))
    k4, g4 = split(fun(t + h, y + h * k3))
    y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    if not quadrature:
        return y
    return y, h / 6 * (g1 + 2 * g2 + 2 * g3 + g4)


def stage_times(t0: float, dt: float, n_samples: int, substeps: int, *, dtype=torch.float64,
                device=None) -> torch.Tensor:
    """Every distinct RK4 stage time of :func:`simulate`: ``t0 + k h / 2``, ``k = 0 .. 2 S substeps``.

    ``h = dt / substeps``; the stages of step ``j`` sit at ``t_j``, ``t_j + h/2`` (twice) and ``t_j + h``.
    This is the grid on which :func:`simulate` checks the ISS bound and on which a camouflage is normalised.

    Returns
    -------
    (2 S substeps + 1,) tensor
    """
    t0, dt = check_scalar(t0, "t0"), check_scalar(dt, "dt", positive=True)
    n_samples, substeps = check_count(n_samples, "n_samples"), check_count(substeps, "substeps")
    h = dt / substeps
    return t0 + h / 2 * torch.arange(2 * n_samples * substeps + 1, dtype=dtype, device=device)


@dataclass
class StageRecord:
    """The RK4 stages of an exploration: where :func:`simulate` evaluated the plant.

    Attributes
    ----------
    t : (S, substeps, 4) tensor, stage times (stage ``k`` of step ``j`` of sample ``s``)
    x : (*batch, S, substeps, 4, n) tensor, stage arguments ``x`` of the plant
    h : float, RK4 step ``dt / substeps``
    u : (*batch, S, substeps, 4, m) tensor or None, recorded control ``u0(t) - K_expl x`` at the stages
    psi : (*batch, S, substeps, 4, m) tensor or None, camouflage ``F(t) x`` at the stages

    ``x``, ``u`` and ``psi`` share one batch shape (the broadcast of all three).
    """

    t: torch.Tensor
    x: torch.Tensor
    h: float
    u: Optional[torch.Tensor] = None
    psi: Optional[torch.Tensor] = None

    def weights(self) -> torch.Tensor:
        """(4,) RK4 quadrature weights ``h/6 (1, 2, 2, 1)``."""
        return torch.tensor(RK4_WEIGHTS, dtype=self.x.dtype, device=self.x.device) * (self.h / 6)

    def integrate(self, g: torch.Tensor, signal: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Per-sample integrals ``int g_j(t) s(t) dt`` with RK4's quadrature, ``s`` the stage states.

        Parameters
        ----------
        g : (J, S, substeps, 4) tensor, basis values at :attr:`t` (may carry grad)
        signal : (*batch, S, substeps, 4, d) tensor, default :attr:`x` (or :attr:`u`, :attr:`psi`)

        Returns
        -------
        (*batch, S, J, d) tensor; with ``g = 1`` and the default signal this is the simulator's ``Ix``.
        """
        s = self.x if signal is None else signal
        return torch.einsum("jsek,...sekn->...sjn", g * self.weights(), s)

    def detach(self) -> "StageRecord":
        """The same record cut from the autograd graph."""
        return StageRecord(self.t.detach(), self.x.detach(), self.h,
                           None if self.u is None else self.u.detach(), None if self.psi is None else self.psi.detach())


@dataclass
class Trajectory:
    """A sampled exploration.

    Attributes
    ----------
    t : (S+1,) tensor, sample times
    x : (*batch, S+1, n) tensor, states at the samples
    u : (*batch, S+1, m) tensor, recorded control ``u0(t) - K_expl x`` at the samples (what an
        eavesdropper on the input channel sees)
    psi : (*batch, S+1, m) tensor or None, camouflage at the samples
    Ixx : (*batch, S, n(n+1)/2) tensor, per-sample integrals of ``x_a x_b`` (``a <= b``)
    Ixu : (*batch, S, n, m) tensor, per-sample integrals of ``x u'``
    Ixpsi : (*batch, S, n, m) tensor or None, per-sample integrals of ``x psi'``
    Ix : (*batch, S, n) tensor, per-sample integrals of ``x``
    Iu : (*batch, S, m) tensor, per-sample integrals of ``u``
    Ipsi : (*batch, S, m) tensor or None, per-sample integrals of ``psi``
    stages : StageRecord or None, the RK4 stages (``simulate(..., record_stages=True)``)
    rel_error : float or None, a-priori estimate of the relative RK4 error of the interval integrals
        (``(omega h)^4 / 2880``, ``omega`` the fastest probe frequency or plant eigenvalue, plus rounding)
    """

    t: torch.Tensor
    x: torch.Tensor
    u: torch.Tensor
    psi: Optional[torch.Tensor]
    Ixx: Optional[torch.Tensor] = None
    Ixu: Optional[torch.Tensor] = None
    Ixpsi: Optional[torch.Tensor] = None
    Ix: Optional[torch.Tensor] = None
    Iu: Optional[torch.Tensor] = None
    Ipsi: Optional[torch.Tensor] = None
    stages: Optional[StageRecord] = None
    rel_error: Optional[float] = None

    @property
    def n(self) -> int:
        return self.x.shape[-1]

    @property
    def m(self) -> int:
        return self.u.shape[-1]

    @property
    def dt(self) -> float:
        return float(self.t[1] - self.t[0])


def odeint_rk4(fun: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], y0: torch.Tensor,
               t_grid: torch.Tensor, *, substeps: int = 1) -> torch.Tensor:
    """Classical RK4 (:func:`rk4_step`) for ``y' = fun(t, y)`` on an output grid.

    Parameters
    ----------
    fun : callable ``(t : 0-dim tensor, y : (*batch, d)) -> (*batch, d)``
    y0 : (*batch, d) tensor
    t_grid : (T,) tensor, strictly increasing output times; each interval is split in ``substeps`` steps.

    Returns
    -------
    y : (*batch, T, d) tensor, ``y[..., 0, :] = y0``.

    Raises
    ------
    ParameterError
        ``t_grid`` is not strictly increasing (integrating backwards is refused) or ``substeps`` is not an
        integer >= 1.
    NonFiniteError
        ``y0`` or ``t_grid`` has a NaN or infinite entry.
    """
    substeps = check_count(substeps, "substeps")
    y0 = as_tensor(y0, "y0")
    t_grid = as_tensor(t_grid, "t_grid", dtype=y0.dtype, device=y0.device)
    check_finite(y0, "y0", core=1)
    check_increasing(t_grid, "t_grid")
    ys, y = [y0], y0
    for i in range(len(t_grid) - 1):
        t, h = t_grid[i], (t_grid[i + 1] - t_grid[i]) / substeps
        for j in range(substeps):
            y = rk4_step(fun, t + j * h, y, h)
        ys.append(y)
    return torch.stack(torch.broadcast_tensors(*ys), -2)


def _check_signal(val, name: str, core: tuple, what: str, dtype, device) -> None:
    """A probe / camouflage output at the first time: a tensor of the plant's dtype and device, finite, right shape.

    The output is not cast: a float32 probe for a float64 plant is refused with this message (casting
    silently would hide a mismatch the caller controls).
    """
    if not isinstance(val, torch.Tensor):
        raise ParameterError(f"{name}: expected a callable returning a tensor {what}, got {type(val).__name__}")
    if val.dim() < len(core) or tuple(val.shape[-len(core):]) != core:
        raise ShapeError(f"{name}: expected {what} = (*batch, {', '.join(map(str, core))}), got {tuple(val.shape)}")
    if val.dtype != dtype or (device is not None and val.device != torch.device(device)):
        raise ParameterError(f"{name}: output has dtype {val.dtype} on {val.device}, the plant is {dtype} on "
                             f"{device if device is not None else val.device}; return tensors of the plant's dtype "
                             f"and device (e.g. torch.tensor(..., dtype=system.dtype, device=system.device))")
    check_finite(val, f"{name}(t0)", core=len(core))


# Default sub-steps: the smallest count (at least DEFAULT_SUBSTEPS) with omega h <= OMEGA_H_MAX, where omega is
# the fastest frequency of the probe, the camouflage and the plant (closed loop with K): RK4's quadrature
# error (omega h)^4 / 2880 is then below 6e-11 relative. At most MAX_AUTO_SUBSTEPS.
DEFAULT_SUBSTEPS = 10
OMEGA_H_MAX = 0.02
MAX_AUTO_SUBSTEPS = 400


def _fastest_frequency(system, probe, camouflage, K) -> float:
    """Fastest angular frequency (rad/s) the simulation resolves: probe and camouflage ``freq`` attributes
    and the spectral radius of ``A - B K`` (0 for what is unknown)."""
    omega = 0.0
    for sig in (probe, camouflage):
        f = getattr(sig, "freq", None)
        if isinstance(f, torch.Tensor) and f.numel():
            omega = max(omega, float(f.detach().abs().max()))
    A, B = getattr(system, "A", None), getattr(system, "B", None)
    if isinstance(A, torch.Tensor) and isinstance(B, torch.Tensor):
        Kt = None if K is None else torch.as_tensor(K, device=A.device).detach().to(A.dtype)
        fits = Kt is not None and Kt.dim() >= 2 and Kt.shape[-2:] == (B.shape[-1], A.shape[-1])
        Acl = A.detach() - B.detach() @ Kt if fits else A.detach()       # a misshapen K is reported below
        if bool(torch.isfinite(Acl).all()):                                # NaN/inf is reported below, never sent to LAPACK
            omega = max(omega, float(torch.linalg.eigvals(Acl).abs().max()))
    return omega


def simulate(system, x0, *, dt: float = 0.01, n_samples: int = 200, substeps: Optional[int] = None,
             probe: Optional[Callable] = None, camouflage: Optional[Callable] = None, K=None,
             t0: float = 0.0, gamma: Optional[float] = None, integrals: bool = True,
             process_noise: Optional[torch.Tensor] = None, record_stages: bool = False) -> Trajectory:
    """Simulate an exploration and collect the per-sample interval integrals.

    Parameters
    ----------
    system : LinearSystem or any object with ``n``, ``m``, ``f(t, x, v)`` (:func:`~arrl_torch._checks.check_plant`)
    x0 : (*batch, n) tensor, initial state
    dt : float, sample period
    n_samples : int, number of sample intervals ``S`` (the trajectory has ``S + 1`` samples)
    substeps : int, optional, RK4 steps per sample. Default: the smallest count >= 10 (at most 400) with
        ``omega dt / substeps <= 0.02``, ``omega`` the fastest probe or camouflage frequency (their ``freq``
        attribute) or plant eigenvalue modulus; the estimated integral error is recorded in
        ``Trajectory.rel_error``
    probe : callable ``u0(t) -> (*batch, m)``, optional exploration signal
    camouflage : callable ``F(t) -> (*batch, m, n)``, optional coupling ``psi = F(t) x``
    K : (*batch, m, n) tensor, optional feedback applied during exploration (``u = u0 - K x``)
    t0 : float, initial time
    gamma : float, optional ISS bound; checked on every RK stage time (:func:`stage_times`; raises
        ``ISSBoundError``)
    integrals : bool, whether to integrate the Kronecker integrands
    process_noise : (*batch, n_samples * substeps, n) tensor, optional
        An additive term of ``dx/dt`` held constant over each RK4 step (already multiplied by the noise
        input matrix). For white noise of intensity ``W`` (``E w(t)w(s)' = W delta(t-s)``) draw each step's
        value with covariance ``W / h``, ``h = dt / substeps`` (see :mod:`arrl_torch.noise`).
    record_stages : bool, keep the RK4 stage times, states and inputs in ``Trajectory.stages``

    Returns
    -------
    Trajectory

    Raises
    ------
    ParameterError
        ``dt``/``gamma`` not > 0, ``n_samples``/``substeps`` not integers >= 1 (``2.7`` is refused, numpy
        integers are accepted), or a probe/camouflage output whose dtype or device differs from the plant's
        (outputs are not cast; return tensors of ``system.dtype`` on ``system.device``).
    NonFiniteError
        NaN/inf in ``x0``, ``K``, ``dt``, ``t0``, ``process_noise``, or a state that becomes NaN/inf
        (a probe or camouflage returning NaN, a diverging plant); names the sample and batch indices.
    """
    n, m, dtype, device = check_plant(system)
    x0 = as_tensor(x0, "x0", dtype=dtype, device=device)
    if x0.dim() < 1 or x0.shape[-1] != n:
        raise ShapeError(f"x0: expected shape (*batch, {n}), got {tuple(x0.shape)}")
    check_finite(x0, "x0", core=1)
    dt = check_scalar(dt, "dt", positive=True)
    t0 = check_scalar(t0, "t0")
    omega = _fastest_frequency(system, probe, camouflage, K)
    if substeps is None:
        substeps = min(MAX_AUTO_SUBSTEPS, max(DEFAULT_SUBSTEPS, math.ceil(omega * dt / OMEGA_H_MAX)))
    n_samples, substeps = check_count(n_samples, "n_samples"), check_count(substeps, "substeps")
    if gamma is not None:
        gamma = check_scalar(gamma, "gamma", positive=True)
    if K is not None:
        K = as_matrix(K, "K", m, n, dtype=dtype, device=device)
    t_grid = t0 + dt * torch.arange(n_samples + 1, dtype=dtype, device=device)
    if probe is not None:
        _check_signal(probe(t_grid[0]), "probe", (m,), "output (*batch, m)", dtype, device)
    if camouflage is not None:
        _check_signal(camouflage(t_grid[0]), "camouflage", (m, n), "F(t) of shape (*batch, m, n)", dtype, device)
        if gamma is not None:
            check_iss(camouflage, stage_times(t0, dt, n_samples, substeps, dtype=dtype, device=device), gamma)

    zero_u = torch.zeros(m, dtype=dtype, device=device)

    def inputs(t, x):
        u = probe(t) if probe is not None else zero_u
        if K is not None:
            u = u - (K @ x.unsqueeze(-1)).squeeze(-1)
        psi = (camouflage(t) @ x.unsqueeze(-1)).squeeze(-1) if camouflage is not None else None
        return u, psi

    if process_noise is not None:
        process_noise = as_tensor(process_noise, "process_noise", dtype=dtype, device=device)
        if process_noise.dim() < 2 or process_noise.shape[-2:] != (n_samples * substeps, n):
            raise ShapeError(f"process_noise: expected shape (*batch, {n_samples * substeps}, {n}), "
                             f"got {tuple(process_noise.shape)}")
        check_finite(process_noise, "process_noise", core=2)
    if _shared_maps(system, K, camouflage):
        return _tiled_traj(system, x0, K, probe, camouflage, process_noise, t_grid, t0, dt, n_samples, substeps,
                           integrals, record_stages, omega)
    if _is_linear(system):
        return _simulate_linear_traj(system, x0, K, probe, camouflage, process_noise, t_grid, t0, dt, n_samples,
                                     substeps, integrals, record_stages, omega, inputs)
    return _simulate_linear_traj(system, x0, K, probe, camouflage, process_noise, t_grid, t0, dt, n_samples,
                                 substeps, integrals, record_stages, omega, inputs, runner=_simulate_stages)


class _StageSink:
    """Where the stage values of a block of samples go: the stage record (``record_stages``) and the
    per-sample interval integrals (``integrals``), for both integration paths."""

    def __init__(self, n_samples: int, n: int, m: int, record: bool, integrals: bool):
        self.n, self.m, self.record, self.integrals = n, m, record, integrals
        self.rec = ([], [], [])                               # x, u, psi at the stages, per block
        self.blocks = _SampleBlocks(n_samples, _INTEGRAL_DIMS)

    def keep(self, y, u, psi, W) -> None:
        if self.record:
            for lst, v in zip(self.rec, (y, u, psi)):
                lst.append(v)
        if self.integrals:
            self.blocks.add(_stage_integrals(y, u, psi, W, self.n, self.m))


class _SampleBlocks:
    """Per-sample outputs arriving in blocks of samples, joined along the sample dim.

    ``sample_dims`` : the (negative) sample dim of each column (``-2`` for ``(*b, L, p)``, ``-3`` for
    ``(*b, L, n, m)``); a column may be None. Without autograd the blocks are written into outputs allocated
    once from the first block's shapes (small outputs interleaved with the blocks' large temporaries fragment
    the heap: measured 1.5 GB peak against 0.7 GB for 1024 consensus explorations); with autograd they are
    kept and concatenated at the end."""

    def __init__(self, n_samples: int, sample_dims: tuple):
        self.S, self.dims, self.s, self.parts, self.out = n_samples, sample_dims, 0, [], None

    def add(self, vals: tuple) -> None:
        grad = any(v is not None and v.requires_grad for v in vals)
        if not grad and not self.parts and self.out is None:
            self.out = [None if v is None else v.new_empty(*v.shape[:d], self.S, *v.shape[v.dim() + d + 1:])
                        for v, d in zip(vals, self.dims)]
        if self.out is not None and not grad:
            for o, v, d in zip(self.out, vals, self.dims):
                if o is not None:
                    L = v.shape[d]
                    o.narrow(d, self.s, L).copy_(v.expand(*o.shape[:d], *v.shape[d:]))
            self.s += next(v.shape[d] for v, d in zip(vals, self.dims) if v is not None)
            return
        if self.out is not None:                              # grad from the second block on: join parts
            self.parts = [tuple(None if o is None else o.narrow(d, 0, self.s) for o, d in zip(self.out, self.dims))]
            self.out = None
        self.parts.append(vals)

    def columns(self) -> list:
        if self.out is not None:
            return self.out
        cols = []
        for col, d in zip(zip(*self.parts), self.dims):
            if col[0] is None:
                cols.append(None)
                continue
            b = broadcast_shapes(*[c.shape[:d] for c in col])
            cols.append(torch.cat([c.expand(*b, *c.shape[d:]) for c in col], d))
        return cols


# the sample dims of the integral columns (Ixx, Ixu, Ixpsi, Ix, Iu, Ipsi)
_INTEGRAL_DIMS = (-2, -3, -3, -2, -2, -2)


def _stage_integrals(y, u, psi, W, n: int, m: int):
    """Per-sample interval integrals from the stage values ``y : (*b, L, sub, 4, n)``, ``u``, ``psi`` (or None),
    RK4's quadrature weights ``W : (sub*4,)``: ``(Ixx, Ixu, Ixpsi, Ix, Iu, Ipsi)``, two contractions in all."""
    batch, L, sub = y.shape[:-4], y.shape[-4], y.shape[-3]
    Z = torch.cat([y, u] + ([psi] if psi is not None else []), -1).reshape(*batch, L, sub * 4, -1)
    WZ = Z * W[:, None]
    lin = WZ.sum(-2)                                                                   # (*b, L, d)
    quad = WZ[..., :n].transpose(-1, -2) @ Z                                          # (*b, L, n, d)
    a_idx, b_idx = sym_pairs(n, y.device)
    return (quad[..., a_idx, b_idx], quad[..., n:n + m], quad[..., n + m:] if psi is not None else None,
            lin[..., :n], lin[..., n:n + m], lin[..., n + m:] if psi is not None else None)


def _simulate_stages(system, x0, K, probe, camouflage, process_noise, t0: float, dt: float, n_samples: int,
                     substeps: int, integrals: bool, record_stages: bool):
    """Any plant, stage by stage: RK4 steps of ``f``; the inputs of each sample on its stage-time grid in one
    call, the integrals from the stage values of each sample in two contractions (:func:`_stage_integrals`).
    Returns what :func:`_simulate_linear` returns (blocks of one sample)."""
    n, m = system.n, system.m
    dtype, device = x0.dtype, x0.device
    h = dt / substeps
    W = (torch.tensor(RK4_WEIGHTS, dtype=dtype, device=device) * (h / 6)).repeat(substeps)
    zero_u = torch.zeros(m, dtype=dtype, device=device)
    keep = integrals or record_stages
    sines = None
    from .signals.probes import SumOfSines
    w_steps = None if process_noise is None else process_noise.unbind(-2)
    X_parts, sink = [x0], _StageSink(n_samples, n, m, record_stages, integrals)
    x = x0
    for s in range(n_samples):
        ts = t0 + s * dt
        tg = ts + (h / 2) * torch.arange(2 * substeps + 1, dtype=dtype, device=device)
        if probe is None:
            u0 = None
        elif type(probe) is SumOfSines:
            if sines is None:
                sines = _SinesOnGrid(probe, h / 2, 2 * substeps + 1)
            u0 = sines(ts, 2 * substeps + 1).unbind(-2)
        else:
            u0 = _on_grid(probe, tg, 1).unbind(-2)
        F = None if camouflage is None else _on_grid(camouflage, tg, 2).unbind(-3)
        times = tg.unbind(0)
        ys, us, psis = [], [], []

        def stage(k, xk, w):
            u = zero_u if u0 is None else u0[k]
            if K is not None:
                u = u - _mv(K, xk)
            psi = None if F is None else _mv(F[k], xk)
            dx = system.f(times[k], xk, u if psi is None else u + psi)
            if keep:
                ys.append(xk)
                us.append(u)
                psis.append(psi)
            return dx if w is None else dx + w

        for j in range(substeps):
            w = None if w_steps is None else w_steps[s * substeps + j]
            k1 = stage(2 * j, x, w)
            k2 = stage(2 * j + 1, x + (h / 2) * k1, w)
            k3 = stage(2 * j + 1, x + (h / 2) * k2, w)
            k4 = stage(2 * j + 2, x + h * k3, w)
            x = x + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
        X_parts.append(x)
        if not keep:
            continue
        batch = broadcast_shapes(*[v.shape[:-1] for v in ys + us + (psis if F is not None else [])])
        st = lambda vals, d: torch.stack([v.expand(*batch, d) for v in vals], -2).reshape(  # noqa: E731
            *batch, 1, substeps, 4, d)
        y, u = st(ys, n), st(us, m)
        psi = None if F is None else st(psis, m)
        sink.keep(y, u, psi, W)
    batch = broadcast_shapes(*[v.shape[:-1] for v in X_parts])
    X = torch.stack([v.expand(*batch, n) for v in X_parts], -2)
    return X, sink.rec, sink.blocks


def _check_states(X: torch.Tensor, t_grid: torch.Tensor, n_samples: int) -> None:
    """Raise NonFiniteError naming the first sample (and batch elements) where the states ``X`` are NaN/inf."""
    if not bool(torch.isfinite(X.detach()).all()):
        bad_xs = (~torch.isfinite(X.detach())).any(-1)  # (*batch, S+1)
        first = int(bad_xs.reshape(-1, n_samples + 1).any(0).nonzero()[0])
        where = f" at {_batch_indices(bad_xs.any(-1))}" if X.dim() > 2 else ""
        raise NonFiniteError(f"simulate: the state became NaN or infinite at sample {first} (t = "
                             f"{float(t_grid[first]):g}){where}; the probe, camouflage or plant returned NaN/inf, "
                             f"or the plant diverged (reduce dt or the horizon)")


# --------------------------------------------------------------------------------------------------------------
# Linear plants: RK4 as time-parallel affine step maps (docs/theory.md, section 4)
# --------------------------------------------------------------------------------------------------------------
# For x' = M(t) x + b(t) (M = A - B K + B F(t), b = B u0(t) + w) one RK4 step is affine, x_{k+1} = Phi_k x_k + c_k,
# and every stage argument is affine in x_k too (y_i = P_i x_k + q_i). The maps of all steps are built with a few
# batched ops from M and b on the stage-time grid; only the recurrence x_{k+1} = Phi_k x_k + c_k is sequential,
# and it is split in three: compose the substeps of every sample (substeps ops, batched over samples), step
# from sample to sample (one op per sample), then recover the substep states (substeps ops). The arithmetic is
# RK4's own (same stages and weights), so the result equals the stage-by-stage loop up to rounding.

# Working-memory budget of one block of samples (bytes): the blocks bound the peak memory of large batches.
_BLOCK_BYTES = 48 * 2 ** 20


def _is_linear(system) -> bool:
    from .systems.linear import LinearSystem
    return isinstance(system, LinearSystem) and type(system).f is LinearSystem.f


class _SinesOnGrid:
    """A :class:`~arrl_torch.signals.SumOfSines` on uniform grids ``t_a + delta j``, ``j < J``, by angle addition:
    ``sin(w t_a + phi + w delta j) = sin(a) cos(w delta j) + cos(a) sin(w delta j)``. The ``cos/sin(w delta j)``
    table is computed once and shared by every block of the same length, so a block costs a contraction over
    the sines instead of a sine per (time, sine)."""

    def __init__(self, probe, delta: float, J: int):
        j = delta * torch.arange(J, dtype=probe.freq.dtype, device=probe.freq.device)
        b = probe.freq.unsqueeze(-1) * j                              # (*b, m, k, J)
        self.table = torch.cat([torch.cos(b), torch.sin(b)], -2)        # (*b, m, 2k, J)
        self.probe = probe

    def __call__(self, t_a, J: int) -> torch.Tensor:
        """``(*b, J, m)`` at ``t_a + delta j``, ``j < J``."""
        p = self.probe
        a = p.freq * t_a + p.phase
        c = torch.cat([p.amplitude * torch.sin(a), p.amplitude * torch.cos(a)], -1)   # (*b, m, 2k)
        return torch.einsum("...k,...kj->...j", c, self.table[..., :J]).transpose(-1, -2)


def _mv(M: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``M v`` over broadcast batch dims, ``(..., a, b) x (..., b) -> (..., a)``. An unbatched ``M`` is one
    matmul ``v M'`` (no copy of ``M`` per batch element); a batched one is one contraction. Both run in the
    per-stage loop of :func:`_simulate_stages`, where ``torch.einsum``'s Python wrapper costs as much as the
    product, so the contraction calls the kernel directly."""
    if M.dim() == 2:
        return v @ M.mT
    return _VF.einsum("...ij,...j->...i", (M, v))


def _affine_rk4_maps(M0, Mh, M1, b0, bh, b1, h: float):
    """Stage and step maps of RK4 for ``x' = M(t) x + b(t)`` over steps ``k`` (dim -3 of ``M``, -2 of ``b``).

    ``M0, Mh, M1 : (*bM, N, d, d)`` at ``t_k``, ``t_k + h/2``, ``t_k + h``; ``b0, bh, b1 : (*bb, N, d)`` or None.
    Returns ``P : (*bM, N, 4, d, d)``, ``q : (*bb, N, 4, d)`` or None (stage arguments ``y_i = P_i x_k + q_i``),
    ``Phi : (*bM, N, d, d)``, ``c : (*bb, N, d)`` or None (``x_{k+1} = Phi x_k + c``)."""
    d = M0.shape[-1]
    eye = torch.eye(d, dtype=M0.dtype, device=M0.device)
    P2 = eye + (h / 2) * M0
    K2 = Mh @ P2
    P3 = eye + (h / 2) * K2
    K3 = Mh @ P3
    P4 = eye + h * K3
    K4 = M1 @ P4
    shape = broadcast_shapes(M0.shape, Mh.shape, M1.shape)
    Phi = eye + (h / 6) * (M0 + 2 * K2 + 2 * K3 + K4)
    P = torch.stack(torch.broadcast_tensors(eye.expand(shape), P2, P3, P4), -3)
    if b0 is None:
        return P, None, Phi, None
    mv = _mv
    q2 = (h / 2) * b0
    k2 = mv(Mh, q2) + bh
    q3 = (h / 2) * k2
    k3 = mv(Mh, q3) + bh
    q4 = h * k3
    k4 = mv(M1, q4) + b1
    c = (h / 6) * (b0 + 2 * k2 + 2 * k3 + k4)
    q = torch.stack(torch.broadcast_tensors(torch.zeros_like(q2), q2, q3, q4), -2)
    return P, q, Phi, c


def _affine_recurrence(Phi, c, x0, n_samples: int, substeps: int):
    """States of ``x_{k+1} = Phi_k x_k + c_k`` at every step start and at the samples.

    ``Phi : (*bM, S*sub or 1, d, d)``, ``c : (*bb, S*sub, d)`` or None, ``x0 : (*bx, d)``. Returns ``(xs, x_end)``,
    ``xs : (*b, S, sub, d)`` (state at the start of each step), ``x_end : (*b, d)``."""
    d = x0.shape[-1]
    PhiS = Phi.reshape(*Phi.shape[:-3], -1, substeps if Phi.shape[-3] > 1 else 1, d, d)
    cS = None if c is None else c.reshape(*c.shape[:-2], n_samples, substeps, d)
    mv = _mv
    # unbind (one backward node) instead of indexing per step (one full-size gradient per index)
    Phis = PhiS.unbind(-3)                                         # substeps (or 1) x (*bM, S or 1, d, d)
    cs = None if cS is None else cS.unbind(-2)                     # substeps x (*bb, S, d)
    at = lambda j: Phis[min(j, len(Phis) - 1)]                     # noqa: E731
    # compose the substeps of each sample: x_{s+1} = Pc_s x_s + rc_s
    Pc, rc = at(0), None if cs is None else cs[0]
    for j in range(1, substeps):
        Pc = at(j) @ Pc
        if rc is not None:
            rc = mv(at(j), rc) + cs[j]
    Pcs = Pc.unbind(-3)
    rcs = None if rc is None else rc.unbind(-2)
    xs_samples, x = [], x0
    for s in range(n_samples):
        xs_samples.append(x)
        x = mv(Pcs[min(s, len(Pcs) - 1)], x)
        if rcs is not None:
            x = x + rcs[s]
    Xs = torch.stack(torch.broadcast_tensors(*xs_samples), -2)       # (*b, S, d)
    steps, y = [Xs], Xs
    for j in range(substeps - 1):
        y = mv(at(j), y) if cs is None else mv(at(j), y) + cs[j]
        steps.append(y)
    steps = torch.broadcast_tensors(*steps)
    return torch.stack(steps, -2), x


def _simulate_linear(system, x0, K, probe, camouflage, process_noise, t0: float, dt: float, n_samples: int,
                     substeps: int, integrals: bool, record_stages: bool):
    """The exploration of a :class:`~arrl_torch.systems.LinearSystem` by time-parallel RK4 step maps.

    Returns ``(X, stage_x, stage_u, stage_psi, G)``: ``X : (*b, S+1, n)``; stage lists (per block, or None);
    ``G`` the list of per-block integral tuples ``(Ixx, Ixu, Ixpsi, Ix, Iu, Ipsi)`` (or None)."""
    A, B = system.A, system.B
    n, m = system.n, system.m
    dtype, device = A.dtype, A.device
    h = dt / substeps
    Acl = A if K is None else A - B @ K
    w = torch.tensor(RK4_WEIGHTS, dtype=dtype, device=device) * (h / 6)
    W = w.repeat(substeps)                                            # (sub*4,)
    # block size from the working memory of one sample (maps, stage arguments, probe sines)
    nb = lambda *shapes: max(1, math.prod(broadcast_shapes(*shapes)))  # noqa: E731
    cam0 = None if camouflage is None else camouflage(torch.as_tensor(t0, dtype=dtype, device=device))
    bM = nb(A.shape[:-2], B.shape[:-2], () if K is None else K.shape[:-2], () if cam0 is None else cam0.shape[:-2])
    bb = nb(x0.shape[:-1], B.shape[:-2], getattr(probe, "batch_shape", ()),
            () if process_noise is None else process_noise.shape[:-2])
    k_sines = getattr(probe, "k", 1) if probe is not None else 0
    per_sample = 8 * substeps * (bM * (16 * n * n + 4 * m * n) + bb * (20 * n + 12 * m + 4 * m * k_sines))
    block = max(1, min(n_samples, _BLOCK_BYTES // max(per_sample, 1)))
    X_parts, sink = [], _StageSink(n_samples, n, m, record_stages, integrals)
    x = x0
    sines = None
    from .signals.probes import SumOfSines
    for s0 in range(0, n_samples, block):
        L = min(block, n_samples - s0)
        N = L * substeps
        tg = t0 + s0 * dt + (h / 2) * torch.arange(2 * N + 1, dtype=dtype, device=device)   # stage-time grid
        F = None if camouflage is None else _on_grid(camouflage, tg, 2)                       # (*bF, 2N+1, m, n)
        if probe is None:
            u0 = None
        elif type(probe) is SumOfSines:
            if sines is None:
                sines = _SinesOnGrid(probe, h / 2, 2 * block * substeps + 1)
            u0 = sines(t0 + s0 * dt, 2 * N + 1)                                                # (*bp, 2N+1, m)
        else:
            u0 = _on_grid(probe, tg, 1)
        if F is None:
            M0 = Mh = M1 = Acl.unsqueeze(-3)
        else:
            Mg = Acl.unsqueeze(-3) + torch.einsum("...ij,...tjk->...tik", B, F)   # one GEMM, not T tiny ones
            M0, Mh, M1 = Mg[..., 0:-1:2, :, :], Mg[..., 1::2, :, :], Mg[..., 2::2, :, :]
        bg = None if u0 is None else torch.einsum("...ij,...tj->...ti", B, u0)                # (*, 2N+1, n)
        if bg is None and process_noise is None:
            b0 = bh = b1 = None
        else:
            if bg is None:
                bg = torch.zeros(2 * N + 1, n, dtype=dtype, device=device)
            b0, bh, b1 = bg[..., 0:-1:2, :], bg[..., 1::2, :], bg[..., 2::2, :]
            if process_noise is not None:
                wn = process_noise[..., s0 * substeps:s0 * substeps + N, :]
                b0, bh, b1 = b0 + wn, bh + wn, b1 + wn
        P, q, Phi, c = _affine_rk4_maps(M0, Mh, M1, b0, bh, b1, h)
        xs, x_next = _affine_recurrence(Phi, c, x, L, substeps)                               # (*b, L, sub, n)
        X_parts.append(xs[..., :, 0, :])
        x = x_next
        if not (integrals or record_stages):
            continue
        # stage arguments y (*b, L, sub, 4, n); stage i of step k sits at grid index 2k + (0, 1, 1, 2)[i]
        PS = P.reshape(*P.shape[:-4], -1, substeps, 4, n, n) if P.shape[-4] > 1 else P.unsqueeze(-5)
        y = torch.einsum("...iab,...b->...ia", PS, xs)
        if q is not None:
            y = y + q.reshape(*q.shape[:-3], L, substeps, 4, n)
        gi = (2 * torch.arange(N, device=device)[:, None]
              + torch.tensor([0, 1, 1, 2], device=device)).reshape(L, substeps, 4)
        u = None if K is None else -torch.einsum("...ab,...lsib->...lsia", K, y)
        if u0 is not None:
            u0s = u0[..., gi, :]
            u = u0s if u is None else u + u0s
        if u is None:
            u = torch.zeros(m, dtype=dtype, device=device)
        psi = None if F is None else _mv(F[..., gi, :, :], y)
        batch = broadcast_shapes(y.shape[:-4], u.shape[:-4] if u.dim() > 4 else (),
                                       psi.shape[:-4] if psi is not None else ())
        y = y.expand(*batch, L, substeps, 4, n)
        u = u.expand(*batch, L, substeps, 4, m)
        if psi is not None:
            psi = psi.expand(*batch, L, substeps, 4, m)
        sink.keep(y, u, psi, W)
    X_parts.append(x.unsqueeze(-2))
    batch = broadcast_shapes(*[v.shape[:-2] for v in X_parts])
    X = torch.cat([v.expand(*batch, *v.shape[-2:]) for v in X_parts], -2)
    return X, sink.rec, sink.blocks


def _simulate_linear_traj(system, x0, K, probe, camouflage, process_noise, t_grid, t0, dt, n_samples, substeps,
                          integrals, record_stages, omega, inputs, runner=None) -> Trajectory:
    """:func:`simulate` by ``runner`` (default the linear plant's :func:`_simulate_linear`), assembled into a
    Trajectory."""
    n, m = system.n, system.m
    dtype, device = x0.dtype, x0.device
    h = dt / substeps
    X, (rx, ru, rpsi), G = (runner or _simulate_linear)(system, x0, K, probe, camouflage, process_noise, t0, dt, n_samples,
                                            substeps, integrals, record_stages)
    _check_states(X, t_grid, n_samples)
    batch = X.shape[:-2]
    u0 = None if probe is None else _on_grid(probe, t_grid, 1)
    U = torch.zeros(m, dtype=dtype, device=device) if u0 is None else u0
    if K is not None:
        U = U - (K.unsqueeze(-3) @ X.unsqueeze(-1)).squeeze(-1)
    Psi = None
    if camouflage is not None:
        Psi = (_on_grid(camouflage, t_grid, 2) @ X.unsqueeze(-1)).squeeze(-1)
        batch = broadcast_shapes(batch, Psi.shape[:-2])
    batch = broadcast_shapes(batch, U.shape[:-2] if U.dim() > 1 else ())
    traj = Trajectory(t=t_grid, x=X.expand(*batch, n_samples + 1, n), u=U.expand(*batch, n_samples + 1, m),
                      psi=None if Psi is None else Psi.expand(*batch, n_samples + 1, m),
                      rel_error=(omega * h) ** 4 / 2880 + 1e-15 * math.sqrt(n_samples * substeps))
    if record_stages:
        # the stage times as the stage loop forms them: (t0 + s dt) + (h/2) k, k = 2 j + (0, 1, 1, 2)
        k = (2 * torch.arange(substeps, device=device)[:, None]
             + torch.tensor([0, 1, 1, 2], device=device)).to(dtype)
        ts = (t0 + dt * torch.arange(n_samples, dtype=dtype, device=device))[:, None, None] + (h / 2) * k
        expand = lambda v: v.expand(*batch, *v.shape[-4:])             # noqa: E731
        traj.stages = StageRecord(t=ts,
                                  x=torch.cat([expand(v) for v in rx], -4), h=h,
                                  u=torch.cat([expand(v) for v in ru], -4),
                                  psi=None if camouflage is None else torch.cat([expand(v) for v in rpsi], -4))
    if integrals:
        Ixx, Ixu, Ixpsi, Ix, Iu, Ipsi = G.columns()
        ex = lambda v, k: v.expand(*batch, *v.shape[-k:])              # noqa: E731
        traj.Ixx, traj.Ixu, traj.Ix, traj.Iu = ex(Ixx, 2), ex(Ixu, 3), ex(Ix, 2), ex(Iu, 2)
        if camouflage is not None:
            traj.Ixpsi, traj.Ipsi = ex(Ixpsi, 3), ex(Ipsi, 2)
    return traj


# --------------------------------------------------------------------------------------------------------------
# Linear plants with maps shared by the batch: tiles of (samples x systems) (docs/theory.md, section 4)
# --------------------------------------------------------------------------------------------------------------
# When A, B, K and F(t) carry no batch dims (only x0, the probe or the noise do), the step maps of a block of
# samples are built once and applied to every system; the batch is processed in tiles of about _TILE_SYSTEM_SAMPLES
# (system, sample) pairs, so the stage values of a tile (4 substeps x (n + m) doubles per pair) stay in the
# last-level cache while they are formed and contracted. Inside a tile the stage-wise operations run step-major
# (one GEMM per step over the systems of the tile) and are written system-major, (Bc, L, substeps, 4, n) for the
# stage arguments and (..., m) for the probe at the stages, so that each (system, sample) pair is one
# (4 substeps) x n matrix: its integrals are then a few batched products with RK4's weights folded into one
# factor. For no, constant or scalar camouflage neither u nor psi is formed at the stages (_tile_integrals);
# a time-varying F(t) forms both (_tile_stage_values). Sum-of-sines probes are formed on the stage grid by angle
# addition as one batched product per tile (_SineTiles). Measured for 1024 consensus explorations:
# docs/theory.md, section 4, and benchmarks/simulation.py.

_TILE_SYSTEM_SAMPLES = 1280          # (system, sample) pairs per tile
_TILE_SYSTEMS = 64                   # systems per tile, at most
_SINE_TABLE = 64                     # stage-grid points per angle-addition anchor of a sum-of-sines probe
_SINE_GROUP = 8                      # systems whose probe is formed at once (tiles without autograd)


def _shared_maps(system, K, camouflage) -> bool:
    """Whether the tiled path applies: a LinearSystem whose A, B, K and F(t) carry no batch dims."""
    if not _is_linear(system) or system.A.dim() != 2 or system.B.dim() != 2 or (K is not None and K.dim() != 2):
        return False
    if camouflage is None:
        return True
    F0 = camouflage(torch.as_tensor(0.0, dtype=system.A.dtype, device=system.A.device))
    return isinstance(F0, torch.Tensor) and F0.dim() == 2


class _SineTiles:
    """A :class:`~arrl_torch.signals.SumOfSines` with parameters ``(Bt, m, k)`` on stage grids ``t_b + delta g``,
    ``g < G <= G_max``, by angle addition: ``g = a J + r`` with anchors ``sin/cos(w t_b + phi + w J delta a)`` and a
    table of ``cos/sin(w delta r)``, ``r < J``; a grid is one batched ``(A x 2k) (2k x J)`` product per (system,
    channel). :meth:`chunk` builds the tables of a set of systems, :meth:`values` evaluates them on one grid."""

    def __init__(self, amp, freq, phase, delta: float, G_max: int, J: int):
        self.amp, self.freq, self.phase, self.delta, self.J = amp, freq, phase, delta, J
        self.A_max = -(-G_max // J)

    def chunk(self, b0: int, b1: int) -> None:
        freq, J, delta = self.freq[b0:b1], self.J, self.delta
        self.b = (b0, b1)
        r = delta * torch.arange(J, dtype=freq.dtype, device=freq.device)
        b = freq.unsqueeze(-1) * r                                             # (Bc, m, k, J)
        self.table = torch.cat([torch.cos(b), torch.sin(b)], -2)                # (Bc, m, 2k, J)
        a = (J * delta) * torch.arange(self.A_max, dtype=freq.dtype, device=freq.device)
        c = freq.unsqueeze(-2) * a[:, None]                                    # (Bc, m, A, k)
        self.cos_a, self.sin_a = torch.cos(c), torch.sin(c)

    def values(self, t_b: float, G: int) -> torch.Tensor:
        """``(Bc, m, G)``: the probe of the chunk's systems at ``t_b + delta g``, ``g < G``."""
        b0, b1 = self.b
        A = -(-G // self.J)
        amp, freq, phase = self.amp[b0:b1], self.freq[b0:b1], self.phase[b0:b1]
        th = freq * t_b + phase                                                # (Bc, m, k)
        s, c = (amp * torch.sin(th)).unsqueeze(-2), (amp * torch.cos(th)).unsqueeze(-2)
        ca, sa = self.cos_a[..., :A, :], self.sin_a[..., :A, :]
        anchors = torch.cat([s * ca + c * sa, c * ca - s * sa], -1)             # (Bc, m, A, 2k)
        Bc, m = anchors.shape[:2]
        vals = torch.bmm(anchors.reshape(Bc * m, A, -1), self.table.reshape(Bc * m, -1, self.J))
        return vals.reshape(Bc, m, A * self.J)[..., :G]


class _BlockMaps:
    """The RK4 maps of one block of ``L`` samples, shared by every system (step-major ``(L, sub, ...)``).

    ``kind`` says how the camouflage enters: ``"none"``, ``"const"`` (``F0 : (m, n)``), ``"scalar"``
    (``F(t) = f(t) F0``, ``f_stage : (L, sub, 4)``) or ``"general"`` (``F_stage : (L, sub, 4, m, n)``)."""

    def __init__(self, Acl, B, camouflage, tg, h: float, L: int, sub: int):
        from .signals.camouflage import ScalarCamouflage, paper_f
        n, m = B.shape
        self.F0 = self.f_stage = self.F_stage = None
        if camouflage is None:
            self.kind, Mg = "none", Acl.unsqueeze(0)
        elif type(camouflage) is ScalarCamouflage and camouflage.f is paper_f:
            fg = paper_f(tg)
            self.kind, self.F0 = "scalar", camouflage.M
            Mg = Acl + fg[:, None, None] * (B @ camouflage.M)
            self.f_stage = _grid_stages(fg, L, sub)                                # (L, sub, 4)
        else:
            Fg = _on_grid(camouflage, tg, 2)                                      # (G, m, n)
            if Fg.stride(-3) == 0:
                self.kind, self.F0 = "const", Fg[0]
                Mg = (Acl + B @ Fg[0]).unsqueeze(0)
            else:
                self.kind = "general"
                Mg = Acl + torch.einsum("ij,tjk->tik", B, Fg)
                self.F_stage = _grid_stages(Fg, L, sub)                             # (L, sub, 4, m, n)
        if Mg.shape[0] == 1:
            M0 = Mh = M1 = Mg.expand(L * sub, n, n)
        else:
            M0, Mh, M1 = Mg[0:-1:2], Mg[1::2], Mg[2::2]
        P, _, Phi, _ = _affine_rk4_maps(M0, Mh, M1, None, None, None, h)           # (N, 4, n, n), (N, n, n)
        self.PT = P[:, 1:].permute(0, 3, 1, 2).reshape(L, sub, n, 3 * n)           # y_{2,3,4} = x @ PT
        self.MhT, self.M1T = Mh.transpose(-1, -2), M1.transpose(-1, -2)           # (N, n, n)
        self.PhiT = Phi.transpose(-1, -2).reshape(L, sub, n, n)
        Pc = Phi.reshape(L, sub, n, n)[:, 0]
        for j in range(1, sub):
            Pc = Phi.reshape(L, sub, n, n)[:, j] @ Pc
        self.PcT = Pc.transpose(-1, -2)                                            # (L, n, n)


def _grid_stages(v: torch.Tensor, L: int, sub: int) -> torch.Tensor:
    """Values on the stage grid ``(2 L sub + 1, *d)`` at the RK4 stages ``(L, sub, 4, *d)``: stage ``i`` of step
    ``k`` sits at grid index ``2k + (0, 1, 1, 2)[i]``."""
    st = torch.stack([v[0:-1:2], v[1::2], v[1::2], v[2::2]], 1)                    # (N, 4, *d)
    return st.reshape(L, sub, 4, *v.shape[1:])


def _simulate_tiled(system, x0, K, probe, camouflage, process_noise, t0: float, dt: float, n_samples: int,
                    substeps: int, integrals: bool, record_stages: bool, batch: tuple):
    """:func:`simulate` of a LinearSystem whose maps carry no batch dims, in tiles of (samples x systems).

    Returns a dict of ``(Bt, ...)`` tensors (``Bt`` the flattened ``batch``): ``X : (Bt, S+1, n)``, ``U0`` the
    probe at the samples (or None), the integrals ``Ixx .. Ipsi`` and the stage record ``rx, ru, rpsi`` (or None)."""
    from .signals.probes import SumOfSines
    A, B = system.A, system.B
    n, m = B.shape
    dtype, device = A.dtype, A.device
    S, sub, h = n_samples, substeps, dt / substeps
    Bt = math.prod(batch)
    Acl = A if K is None else A - B @ K
    grad = torch.is_grad_enabled() and any(
        isinstance(v, torch.Tensor) and v.requires_grad
        for v in (A, B, K, x0, process_noise, getattr(probe, "amplitude", None), getattr(probe, "freq", None),
                  getattr(probe, "phase", None), getattr(camouflage, "M", None)))
    Bc = min(Bt, _TILE_SYSTEMS)
    L = max(1, min(S, _TILE_SYSTEM_SAMPLES // Bc))
    Gt = 2 * S * sub + 1
    x = x0.expand(*batch, n).reshape(Bt, n)
    noise = None if process_noise is None else process_noise.expand(*batch, S * sub, n).reshape(Bt, S * sub, n)
    sines = u0_all = None
    if type(probe) is SumOfSines:
        shape = broadcast_shapes(probe.amplitude.shape, probe.freq.shape, probe.phase.shape)[-2:]
        amp, freq, phase = (v.expand(*batch, *shape).reshape(Bt, *shape)
                            for v in (probe.amplitude, probe.freq, probe.phase))
        sines = _SineTiles(amp, freq, phase, h / 2, 2 * L * sub + 1, _SINE_TABLE)
    elif probe is not None:
        tg_all = t0 + (h / 2) * torch.arange(Gt, dtype=dtype, device=device)
        u0_all = _on_grid(probe, tg_all, 1).expand(*batch, Gt, m).reshape(Bt, Gt, m).transpose(1, 2)  # (Bt, m, Gt)
    blocks = []
    for s0 in range(0, S, L):
        Lb = min(L, S - s0)
        tg = t0 + s0 * dt + (h / 2) * torch.arange(2 * Lb * sub + 1, dtype=dtype, device=device)
        blocks.append((s0, Lb, _BlockMaps(Acl, B, camouflage, tg, h, Lb, sub)))
    # autograd needs the functional forms (no out=, no writes into buffers) when anything carries a gradient
    grad = grad or (torch.is_grad_enabled() and any(
        isinstance(v, torch.Tensor) and v.requires_grad
        for _, _, mp in blocks for v in (mp.PT, mp.F0, mp.f_stage, mp.F_stage))) or (
        u0_all is not None and u0_all.requires_grad)
    W4 = torch.tensor(RK4_WEIGHTS, dtype=dtype, device=device) * (h / 6)
    a_idx, b_idx = sym_pairs(n, device)
    # the in-place tiles pay for their input maps (a 3m x 4n matrix per step, built once per run) from a quarter
    # of a tile of systems on; a single exploration keeps the tiles below (measured: docs/theory.md, section 4)
    if not grad and not record_stages and blocks[0][2].kind != "general" and 4 * Bt >= _TILE_SYSTEMS:
        return _run_tiles_fast(B, K, x, noise, None if sines is None else (sines.amp, sines.freq, sines.phase),
                               u0_all, blocks, t0, dt, S, sub, h, Bt, Bc, integrals, W4, a_idx, b_idx)
    out = _TileOutputs(grad, Bt)
    work: dict = {}                                        # tile buffers reused from tile to tile (no autograd)
    for b0 in range(0, Bt, Bc):
        b1 = min(Bt, b0 + Bc)
        nb = b1 - b0
        if sines is not None:
            sines.chunk(b0, b1)
        xb = x[b0:b1]
        for s0, Lb, maps in blocks:
            N, G, g0 = Lb * sub, 2 * Lb * sub + 1, 2 * s0 * sub
            if sines is not None:
                u0w = sines.values(t0 + s0 * dt, G)                                       # (nb, m, G)
            else:
                u0w = None if u0_all is None else u0_all[b0:b1, :, g0:g0 + G]
            u0g = None if u0w is None else u0w.permute(2, 0, 1).contiguous()                 # (G, nb, m)
            bg = None if u0g is None else (u0g.reshape(G * nb, m) @ B.transpose(0, 1)).reshape(G, nb, n)
            if u0w is not None:
                out.put("U0", b0, s0, u0w[:, :, 0:-1:2 * sub].transpose(1, 2), S + 1)
            wn = None if noise is None else noise[b0:b1, s0 * sub:s0 * sub + N].transpose(0, 1)   # (N, nb, n)
            xs, x_next, q = _tile_states(maps, xb, bg, wn, h, Lb, sub, grad)
            out.put("X", b0, s0, xs[:, 0].transpose(0, 1), S + 1)                             # (nb, L, n)
            xb = x_next
            if not (integrals or record_stages):
                continue
            Y, U = _tile_stage_buffer(maps, xs, q, u0g, Lb, sub, grad, work)           # (nb, L, sub, 4, n+1 | m)
            y = Y.permute(1, 2, 3, 0, 4)[..., :n]                                          # (L, sub, 4, nb, n)
            if record_stages or maps.kind == "general":
                Zg = _tile_stage_values(maps, y, u0g, K, Lb, sub, n, m)                    # (nb, L, sub, 4, d)
                if record_stages:
                    out.put("rx", b0, s0, Zg[..., :n], S)
                    out.put("ru", b0, s0, Zg[..., n:n + m], S)
                    if camouflage is not None:
                        out.put("rpsi", b0, s0, Zg[..., n + m:], S)
            if not integrals:
                continue
            if maps.kind == "general":
                ints = _tile_integrals_general(Zg, W4, n, m)
            else:
                ints = _tile_integrals(maps, Y, U, K, W4, n, m)
            for key, v in zip(("Ixx", "Ixu", "Ixpsi", "Ix", "Iu", "Ipsi"), ints):
                if key == "Ixx":
                    out.put_upper(key, b0, s0, v, S, a_idx, b_idx)
                elif v is not None:
                    out.put(key, b0, s0, v, S)
        out.put("X", b0, S, xb.unsqueeze(1), S + 1)
        if sines is not None:
            out.put("U0", b0, S, sines.values(t0 + S * dt, 1).transpose(1, 2), S + 1)
        elif u0_all is not None:
            out.put("U0", b0, S, u0_all[b0:b1, :, -1:].transpose(1, 2), S + 1)
    return {k: out.join(k) for k in ("X", "U0", "Ixx", "Ixu", "Ixpsi", "Ix", "Iu", "Ipsi", "rx", "ru", "rpsi")}


# --------------------------------------------------------------------------------------------------------------
# The tiles without autograd: every stage value written once into buffers kept for the whole run
# --------------------------------------------------------------------------------------------------------------
# The same RK4 as the tiles above (same stages, weights and maps; equal to rounding), organised so that a tile of
# (systems x samples) costs a dozen large operations and allocates nothing: the probe of a chunk of systems is
# formed on the whole stage grid at once (one product per system and channel, anchors x table), the stage offsets
# of every step are one product with the step's input map (the probe values at the step's three grid times -> the
# offsets q_2, q_3, q_4 of stages 2-4 and the step's offset c, B folded in), the stage arguments are written in place
# into a system-major stage buffer, and each pair's integrals are two batched products with RK4's weights (and
# w f(t)) folded into one left factor. docs/theory.md, section 4.


def _kept_buffers(work: dict, like: torch.Tensor) -> Callable:
    """``buf(name, *shape, init=None)``: an uninitialised tensor of ``like``'s dtype and device, kept in ``work``
    under ``(name, shape)`` and returned again by later calls (the tiles' storage, allocated once per run);
    ``init(v)`` runs once, when it is allocated (the parts of it that stay constant from call to call)."""
    def buf(name, *shape, init=None):
        v = work.get((name, shape))
        if v is None:
            v = work[(name, shape)] = like.new_empty(shape)
            if init is not None:
                init(v)
        return v
    return buf


def _trig_steps(w: torch.Tensor, count: int, buf: Optional[Callable] = None):
    """``cos(w i), sin(w i)`` for ``i < count``, ``w : (...)`` -> two ``(count, ...)`` (the steps lead, so every
    product below broadcasts over leading dims), from ``2 sqrt(count)`` cosines and sines: ``i = i0 + R i1`` and one
    angle addition (a few ulps from the direct values). ``buf(name, *shape)`` supplies the two outputs' storage
    (buffers kept from call to call: no allocation of the large temporaries)."""
    R = max(1, math.isqrt(max(count - 1, 0)) + 1)
    R1 = -(-count // R)
    ar = lambda k, s: (s * torch.arange(k, dtype=w.dtype, device=w.device)).view(k, *([1] * w.dim()))  # noqa: E731
    a0, a1 = ar(R, 1) * w, ar(R1, R) * w                                       # (R, ...), (R1, ...)
    c0, s0, c1, s1 = torch.cos(a0), torch.sin(a0), torch.cos(a1).unsqueeze(1), torch.sin(a1).unsqueeze(1)
    shape = (R1, R, *w.shape)
    c = torch.empty(shape, dtype=w.dtype, device=w.device) if buf is None else buf("trig_c", *shape)
    s = torch.empty(shape, dtype=w.dtype, device=w.device) if buf is None else buf("trig_s", *shape)
    torch.mul(c1, c0, out=c).addcmul_(s1, s0, value=-1.0)                      # cos(a1 + a0)
    torch.mul(s1, c0, out=s).addcmul_(c1, s0)                                  # sin(a1 + a0)
    return c.flatten(0, 1)[:count], s.flatten(0, 1)[:count]


def _sines_on_grid(amp, freq, phase, t0: float, delta: float, G: int, J: int, work: dict):
    """A sum of sines ``(nb, m, k)`` on the whole grid ``t0 + delta g``, ``g < G``: ``(nb, m, A J)`` (the first ``G``
    columns are the grid), by angle addition from anchors ``g = a J`` (``A = ceil(G / J)``) and a table of
    ``r delta``, ``r < J``: ``sin(theta_a + w r delta) = sin(theta_a) cos(w r delta) + cos(theta_a) sin(w r delta)``,
    one ``(A x 2k)(2k x J)`` product per system and channel. The table, the anchors and the values are written into
    buffers kept in ``work``."""
    nb, m, k = freq.shape
    A = -(-G // J)

    buf = _kept_buffers(work, freq)

    ct, st = _trig_steps(freq * delta, J, buf)                                  # (J, nb, m, k)
    table = buf("table", nb, m, J, 2 * k)
    table[..., :k].copy_(ct.permute(1, 2, 0, 3))
    table[..., k:].copy_(st.permute(1, 2, 0, 3))
    ca, sa = _trig_steps(freq * (delta * J), A, buf)                            # (A, nb, m, k)
    th = freq * t0 + phase
    s, c = amp * torch.sin(th), amp * torch.cos(th)
    anchors = buf("anchors", nb, m, A, 2 * k)
    tmp = buf("anchor_tmp", *ca.shape)
    torch.mul(ca, s, out=tmp).addcmul_(sa, c)                                  # amp sin(theta_a)
    anchors[..., :k].copy_(tmp.permute(1, 2, 0, 3))
    torch.mul(ca, c, out=tmp).addcmul_(sa, s, value=-1.0)                      # amp cos(theta_a)
    anchors[..., k:].copy_(tmp.permute(1, 2, 0, 3))
    vals = torch.bmm(anchors.view(nb * m, A, 2 * k), table.view(nb * m, J, 2 * k).transpose(1, 2),
                     out=buf("sines", nb * m, A, J))
    return vals.view(nb, m, A * J)


def _input_maps(MhT: torch.Tensor, M1T: torch.Tensor, E: torch.Tensor, h: float) -> torch.Tensor:
    """``(..., 3 q, 4 n)``: the map from the inputs ``[v(t_k), v(t_k + h/2), v(t_k + h)]`` of a step (row vectors;
    ``E v`` enters ``dx/dt``, ``E : (n, q)``) to the stage offsets and the step offset ``[q_2, q_3, q_4, c]`` of RK4
    for ``x' = M x + E v``, ``MhT, M1T : (..., n, n)`` the transposed ``M`` at ``t_k + h/2`` and ``t_k + h``. RK4's
    recursion ``q_2 = h/2 b_0``, ``k_2 = M_h q_2 + b_h``, ``q_3 = h/2 k_2``, ``k_3 = M_h q_3 + b_h``, ``q_4 = h k_3``,
    ``k_4 = M_1 q_4 + b_1``, ``c = h/6 (b_0 + 2 k_2 + 2 k_3 + k_4)`` applied to each input alone (its zero blocks
    are not formed)."""
    ET = E.transpose(0, 1)                                                      # (q, n)
    q, n = ET.shape
    # v(t_k) alone
    q2 = (h / 2) * ET
    k2 = torch.matmul(q2, MhT)
    q3 = (h / 2) * k2
    k3 = torch.matmul(q3, MhT)
    q4 = h * k3
    c0 = (h / 6) * (ET + 2 * k2 + 2 * k3 + torch.matmul(q4, M1T))
    # v(t_k + h/2) alone: k_2 = E v
    q3h = (h / 2) * ET
    k3h = torch.matmul(q3h, MhT) + ET
    q4h = h * k3h
    ch = (h / 6) * (2 * ET + 2 * k3h + torch.matmul(q4h, M1T))
    W = MhT.new_zeros(*MhT.shape[:-2], 3 * q, 4 * n)
    W[..., :q, :n] = q2
    W[..., :q, n:2 * n] = q3
    W[..., q:2 * q, n:2 * n] = q3h
    W[..., :q, 2 * n:3 * n] = q4
    W[..., q:2 * q, 2 * n:3 * n] = q4h
    W[..., :q, 3 * n:] = c0
    W[..., q:2 * q, 3 * n:] = ch
    W[..., 2 * q:, 3 * n:] = (h / 6) * ET                                     # v(t_k + h) alone: k_4 = E v
    return W


def _run_tiles_fast(B, K, x, noise, probe_params, u0_all, blocks, t0: float, dt: float, S: int, sub: int, h: float,
                    Bt: int, Bc: int, integrals: bool, W4, a_idx, b_idx) -> dict:
    """The tile loop of :func:`_simulate_tiled` without autograd and without a stage record, for no, constant or
    scalar camouflage (``blocks``' kinds). Same outputs."""
    n, m = B.shape
    dtype, device = B.dtype, B.device
    G_all = 2 * S * sub + 1
    kind = blocks[0][2].kind
    C = 2 * (n + 1) if kind == "scalar" else n + 1                # left factor: [w y, w] (and [w f y, w f])
    has_u0 = probe_params is not None or u0_all is not None
    eye_n = torch.eye(n, dtype=dtype, device=device)
    for _, L, mp in blocks:                      # the maps of every block in substep-major order (j, l), built once
        jl = lambda v: v.reshape(L, sub, *v.shape[1:]).transpose(0, 1).contiguous()   # noqa: E731
        MhT, M1T = jl(mp.MhT), jl(mp.M1T)
        mp.Wu = _input_maps(MhT, M1T, B, h) if has_u0 else None                       # (sub, L, 3m, 4n)
        mp.Ww = _input_maps(MhT, M1T, eye_n, h).view(sub, L, 3, n, 4 * n).sum(2) if noise is not None else None
        mp.PhiTj = mp.PhiT.transpose(0, 1).contiguous()                                # (sub, L, n, n)
        mp.PTj = mp.PT.transpose(0, 1).reshape(L * sub, n, 3 * n)                       # (sub L, n, 3n)
    F0T = None if kind == "none" else blocks[0][2].F0.transpose(0, 1)
    F0_eye = F0T is not None and F0T.shape[0] == F0T.shape[1] and bool(torch.equal(F0T, eye_n))
    KT = None if K is None else K.transpose(0, 1)
    out = _TileOutputs(False, Bt)
    work: dict = {}

    buf = _kept_buffers(work, B)

    J = _SINE_TABLE
    for b0 in range(0, Bt, Bc):
        b1 = min(Bt, b0 + Bc)
        nb = b1 - b0
        U0 = None                                                   # (nb, G_all, m): the probe on the stage grid
        if probe_params is not None:                               # in groups: small temporaries (no page faults)
            U0 = buf("U0", nb, G_all, m)
            for g0 in range(0, nb, _SINE_GROUP):
                g1 = min(nb, g0 + _SINE_GROUP)
                amp, freq, phase = (v[b0 + g0:b0 + g1] for v in probe_params)
                vals = _sines_on_grid(amp, freq, phase, t0, h / 2, G_all, J, work)
                U0[g0:g1].copy_(vals[..., :G_all].transpose(1, 2))
        elif u0_all is not None:
            U0 = buf("U0", nb, G_all, m)
            U0.copy_(u0_all[b0:b1].transpose(1, 2))
        if U0 is not None:
            out.put("U0", b0, 0, U0[:, ::2 * sub], S + 1)
        xb = x[b0:b1]
        for s0, L, maps in blocks:
            N, P = L * sub, nb * L
            g0 = 2 * s0 * sub
            # the tile runs substep-major (j, l): every product writes a contiguous buffer (a strided out= would
            # fall back to one small product per batch element)
            qc = None
            if U0 is not None:                                                     # [q2 q3 q4 c] of every step
                qc = buf("qc", sub, L, nb, 4 * n)
                for j in range(sub):
                    win = U0.as_strided((L, nb, 3 * m), (2 * sub * m, G_all * m, 1),
                                        U0.storage_offset() + (g0 + 2 * j) * m)
                    torch.bmm(win, maps.Wu[j], out=qc[j])
            if noise is not None:
                wn = noise[b0:b1, s0 * sub:s0 * sub + N].view(nb, L, sub, n).permute(2, 1, 0, 3)  # (sub, L, nb, n)
                if qc is None:
                    qc = buf("qc", sub, L, nb, 4 * n)
                    for j in range(sub):
                        torch.bmm(wn[j], maps.Ww[j], out=qc[j])
                else:
                    for j in range(sub):
                        qc[j].baddbmm_(wn[j], maps.Ww[j])
            c = None if qc is None else qc[..., 3 * n:]                            # (sub, L, nb, n)
            # sample to sample: x_{l+1} = x_l Pc_l' + rc_l (rc: the substeps' offsets composed)
            rc = None
            if c is not None:
                rc = c[0]
                for j in range(1, sub):
                    rc = torch.baddbmm(c[j], rc, maps.PhiTj[j])
            xs = buf("xs", sub, L, nb, n)                                          # step starts, (j, l, b)
            xs[0, 0].copy_(xb)
            xnext = buf("xnext", nb, n)
            for l in range(L):
                xn = xs[0, l + 1] if l + 1 < L else xnext
                if rc is None:
                    torch.mm(xs[0, l], maps.PcT[l], out=xn)
                else:
                    torch.addmm(rc[l], xs[0, l], maps.PcT[l], out=xn)
            xb = xnext.clone()
            out.put("X", b0, s0, xs[0].transpose(0, 1), S + 1)
            # the substeps: x_{j+1} = x_j Phi_j' + c_j
            for j in range(1, sub):
                if c is None:
                    torch.bmm(xs[j - 1], maps.PhiTj[j - 1], out=xs[j])
                else:
                    torch.baddbmm(c[j - 1], xs[j - 1], maps.PhiTj[j - 1], out=xs[j])
            if not integrals:
                continue
            # stages 2-4: y = x P' + q, then the stage buffer, system-major: stage i of step j of sample l of system b
            x2 = xs.view(N, nb, n)
            y234 = buf("y234", N, nb, 3 * n)
            if qc is None:
                torch.bmm(x2, maps.PTj, out=y234)
            else:
                torch.baddbmm(qc.view(N, nb, 4 * n)[..., :3 * n], x2, maps.PTj, out=y234)
            Y = buf("Y", nb, L, sub, 4, n)
            Yp = Y.permute(2, 1, 0, 3, 4)                                          # (sub, L, nb, 4, n)
            Yp[..., 0, :].copy_(xs)
            Yp[..., 1:, :].copy_(y234.view(sub, L, nb, 3, n))
            # left factor [w y, w (, w f y, w f)] per stage
            Lf = buf("Lf", nb, L, sub, 4, C, init=lambda v: v[..., n].copy_(W4))
            torch.mul(Y, W4[:, None], out=Lf[..., :n])
            if kind == "scalar":
                torch.mul(Lf[..., :n + 1], maps.f_stage[..., None], out=Lf[..., n + 1:])
            Lt = Lf.view(P, 4 * sub, C).transpose(1, 2)
            Gm = torch.bmm(Lt, Y.view(P, 4 * sub, n), out=buf("G", P, C, n)).view(nb, L, C, n)
            YY, Ix = Gm[..., :n, :], Gm[..., n, :]
            out.put_upper("Ixx", b0, s0, YY, S, a_idx, b_idx)
            out.put("Ix", b0, s0, Ix, S)
            if kind == "scalar":
                Yf, Ifx = Gm[..., n + 1:2 * n + 1, :], Gm[..., 2 * n + 1, :]
            elif kind == "const":
                Yf, Ifx = YY, Ix
            if kind != "none":
                out.put("Ixpsi", b0, s0, Yf if F0_eye else _mm(Yf, F0T), S)
                out.put("Ipsi", b0, s0, Ifx if F0_eye else _mm(Ifx, F0T), S)
            if U0 is not None:                                                     # the probe at the stages
                Ub = buf("Ub", nb, L, sub, 4, m)
                base = U0.storage_offset() + g0 * m
                st = (G_all * m, 2 * sub * m, 2 * m, m, 1)
                Ub[..., :2, :].copy_(U0.as_strided((nb, L, sub, 2, m), st, base))    # grid 2j, 2j + 1
                Ub[..., 2:, :].copy_(U0.as_strided((nb, L, sub, 2, m), st, base + m))  # grid 2j + 1, 2j + 2
                GU = torch.bmm(Lt[:, :n + 1], Ub.view(P, 4 * sub, m), out=buf("GU", P, n + 1, m)).view(nb, L, n + 1, m)
                Ixu, Iu = GU[..., :n, :], GU[..., n, :]
                if KT is not None:
                    Ixu, Iu = Ixu - _mm(YY, KT), Iu - _mm(Ix, KT)
            elif KT is not None:
                Ixu, Iu = -_mm(YY, KT), -_mm(Ix, KT)
            else:
                Ixu, Iu = YY.new_zeros(nb, L, n, m), YY.new_zeros(nb, L, m)
            out.put("Ixu", b0, s0, Ixu, S)
            out.put("Iu", b0, s0, Iu, S)
        out.put("X", b0, S, xb.unsqueeze(1), S + 1)
    return {k: out.join(k) for k in ("X", "U0", "Ixx", "Ixu", "Ixpsi", "Ix", "Iu", "Ipsi", "rx", "ru", "rpsi")}


class _TileOutputs:
    """Tiles ``(nb, L, ...)`` of per-sample outputs at (system ``b0``, sample ``s0``), joined into ``(Bt, S, ...)``.
    Without autograd each tile is written into an output allocated at its first tile; with autograd the tiles
    are kept and concatenated at the end (a copy into a slice of one output would copy the whole gradient in
    the backward pass, once per tile)."""

    def __init__(self, grad: bool, Bt: int):
        self.grad, self.Bt, self.parts, self.out = grad, Bt, {}, {}

    def put(self, key: str, b0: int, s0: int, v: torch.Tensor, total: int) -> None:
        if self.grad:
            self.parts.setdefault(key, {}).setdefault(b0, []).append(v)
            return
        o = self.out.get(key)
        if o is None:
            o = self.out[key] = v.new_empty(self.Bt, total, *v.shape[2:])
        o[b0:b0 + v.shape[0], s0:s0 + v.shape[1]].copy_(v)

    def put_upper(self, key: str, b0: int, s0: int, M: torch.Tensor, total: int, a_idx, b_idx) -> None:
        """:meth:`put` of the upper triangle ``M[..., a_idx, b_idx]`` of ``M : (nb, L, n, n)`` (row-major). Without
        autograd and for ``n <= 32`` its rows are copied into the output one by one: the same values, without the
        index gather (which copies element by element, about as long as the tile's products at n = 6)."""
        n = M.shape[-1]
        if self.grad or n > 32:
            self.put(key, b0, s0, M[..., a_idx, b_idx], total)
            return
        o = self.out.get(key)
        if o is None:
            o = self.out[key] = M.new_empty(self.Bt, total, n * (n + 1) // 2)
        dst = o[b0:b0 + M.shape[0], s0:s0 + M.shape[1]]
        i = 0
        for a in range(n):
            dst[..., i:i + n - a].copy_(M[..., a, a:])
            i += n - a

    def join(self, key: str):
        if not self.grad:
            return self.out.get(key)
        if key not in self.parts:
            return None
        chunks = self.parts[key]
        return torch.cat([torch.cat(chunks[b0], 1) for b0 in sorted(chunks)], 0)


def _tile_states(maps: _BlockMaps, x, bg, wn, h: float, L: int, sub: int, grad: bool = True):
    """States at the step starts ``(L, sub, nb, n)`` (step-major), the state after the block ``(nb, n)`` and the
    stage offsets ``q : (L sub, nb, 3 n)`` of stages 2-4 (or None) of RK4 for ``x' = M(t) x + b(t) + w``, ``b``
    on the stage grid ``bg : (2 L sub + 1, nb, n)`` (or None), ``w : (L sub, nb, n)`` held over each step (or
    None). Without ``grad`` the offsets are written into one buffer (no stacking)."""
    nb, n = x.shape
    N = L * sub
    if bg is None and wn is None:
        q = c = None
    else:
        if bg is None:
            b0 = bh = b1 = wn
        else:
            b0, bh, b1 = bg[0:-1:2], bg[1::2], bg[2::2]                                # (N, nb, n)
            if wn is not None:
                b0, bh, b1 = b0 + wn, bh + wn, b1 + wn
        if grad:
            q2 = (h / 2) * b0
            k2 = torch.baddbmm(bh, q2, maps.MhT)
            q3 = (h / 2) * k2
            k3 = torch.baddbmm(bh, q3, maps.MhT)
            q4 = h * k3
            k4 = torch.baddbmm(b1, q4, maps.M1T)
            c = ((h / 6) * (b0 + 2 * k2 + 2 * k3 + k4)).reshape(L, sub, nb, n)
            q = torch.stack([q2, q3, q4], 2).reshape(N, nb, 3 * n)
        else:
            qb = b0.new_empty(N, nb, 3, n)
            q2, q3, q4 = qb.unbind(2)
            torch.mul(b0, h / 2, out=q2)
            k2 = torch.baddbmm(bh, q2, maps.MhT)
            torch.mul(k2, h / 2, out=q3)
            k3 = torch.baddbmm(bh, q3, maps.MhT)
            torch.mul(k3, h, out=q4)
            k4 = torch.baddbmm(b1, q4, maps.M1T)
            c = torch.add(b0, k2, alpha=2).add_(k3, alpha=2).add_(k4).mul_(h / 6).reshape(L, sub, nb, n)
            q = qb.reshape(N, nb, 3 * n)
    PhiT = maps.PhiT
    rc = None                                  # offsets of the composed sample maps, x_{s+1} = x_s Pc_s' + rc_s
    if c is not None:
        rc = c[:, 0]
        for j in range(1, sub):
            rc = torch.baddbmm(c[:, j], rc, PhiT[:, j])
    Xs = []
    for s in range(L):
        Xs.append(x)
        x = x @ maps.PcT[s] if rc is None else torch.addmm(rc[s], x, maps.PcT[s])
    y = torch.stack(Xs, 0)                                                              # (L, nb, n)
    steps = [y]
    for j in range(sub - 1):
        y = torch.bmm(y, PhiT[:, j]) if c is None else torch.baddbmm(c[:, j], y, PhiT[:, j])
        steps.append(y)
    return torch.stack(steps, 1), x, q


def _tile_stage_values(maps: _BlockMaps, y, u0g, K, L: int, sub: int, n: int, m: int):
    """Stage values ``Z = [y, u, psi] : (nb, L, sub, 4, n + m (+ m))`` (system-major) of a tile from the stage
    arguments ``y : (L, sub, 4, nb, n)`` and the probe on the tile's stage grid ``u0g : (G, nb, m)`` (or None)."""
    nb = y.shape[3]
    u = None if u0g is None else _grid_stages(u0g, L, sub)                                # (L, sub, 4, nb, m)
    if K is not None:
        uK = torch.matmul(y, K.transpose(0, 1))
        u = -uK if u is None else u - uK
    if u is None:
        u = torch.zeros(L, sub, 4, nb, m, dtype=y.dtype, device=y.device)
    parts = [y, u]
    if maps.kind == "scalar":
        parts.append(torch.matmul(y, maps.F0.transpose(0, 1)) * maps.f_stage[..., None, None])
    elif maps.kind == "const":
        parts.append(torch.matmul(y, maps.F0.transpose(0, 1)))
    elif maps.kind == "general":
        parts.append(torch.matmul(y, maps.F_stage.transpose(-1, -2)))
    return torch.cat(parts, -1).permute(3, 0, 1, 2, 4).contiguous()


def _tile_integrals_general(Z, W4, n: int, m: int):
    """``(Ixx (full n x n), Ixu, Ixpsi, Ix, Iu, Ipsi)`` of the pairs ``(nb, L)`` from their stage values ``Z``:
    one batched product ``[w y, w]' Z``."""
    L, nb, sub, _, d = Z.shape
    Zc = Z.reshape(L * nb, 4 * sub, d)
    W = W4.repeat(sub)
    wy = torch.cat([(Zc[..., :n] * W[:, None]).transpose(-1, -2), W.expand(L * nb, 1, 4 * sub)], -2)
    quad = torch.bmm(wy, Zc).reshape(L, nb, n + 1, d)                                   # (L, nb, n+1, d)
    return (quad[..., :n, :n], quad[..., :n, n:n + m], quad[..., :n, n + m:], quad[..., n, :n],
            quad[..., n, n:n + m], quad[..., n, n + m:])


def _tile_stage_buffer(maps: _BlockMaps, xs, q, u0g, L: int, sub: int, grad: bool, work: Optional[dict] = None):
    """The stage arguments ``Y : (nb, L, sub, 4, n + 1)`` (a last column of ones: the products with it are the
    plain integrals) and the probe at the stages ``U : (nb, L, sub, 4, m)`` (or None) of a tile, system-major,
    from the step-start states ``xs : (L, sub, nb, n)``, the stage offsets ``q : (L sub, nb, 3 n)`` (or None)
    and the probe on the tile's stage grid ``u0g : (G, nb, m)`` (or None). Without autograd the values are
    written in place into buffers kept in ``work`` from tile to tile (the column of ones written once)."""
    _, _, nb, n = xs.shape
    N = L * sub
    x2, PT = xs.reshape(N, nb, n), maps.PT.reshape(N, n, 3 * n)
    y234 = torch.bmm(x2, PT) if q is None else torch.baddbmm(q, x2, PT)                   # y_{2,3,4} = x P' + q
    y234 = y234.reshape(L, sub, nb, 3, n).permute(0, 1, 3, 2, 4)                          # (L, sub, 3, nb, n)
    # stage i of step j sits at grid index 2 j + (0, 1, 1, 2)[i]: (nb, L, sub, m) views of u0g
    u0s = None if u0g is None else [u0g[off:off + 2 * N:2].reshape(L, sub, nb, -1).permute(2, 0, 1, 3)
                                    for off in (0, 1, 1, 2)]
    if grad:
        Y = torch.cat([xs.unsqueeze(2), y234], 2).permute(3, 0, 1, 2, 4)
        Y = torch.cat([Y, torch.ones_like(Y[..., :1])], -1)
        return Y, None if u0s is None else torch.stack(u0s, 3)
    buf = _kept_buffers({} if work is None else work, xs)
    Y = buf("Y_ones", nb, L, sub, 4, n + 1, init=lambda v: v[..., n].fill_(1.0))     # [y, 1]
    Ys = Y.permute(1, 2, 3, 0, 4)                                                        # (L, sub, 4, nb, n + 1)
    Ys[:, :, 0, :, :n].copy_(xs)
    Ys[:, :, 1:, :, :n].copy_(y234)
    U = None
    if u0s is not None:
        U = buf("U", nb, L, sub, 4, u0g.shape[-1])
        for i, v in enumerate(u0s):
            U[:, :, :, i].copy_(v)
    return Y, U


def _mm(a: torch.Tensor, M: torch.Tensor) -> torch.Tensor:
    """``a @ M`` for ``a : (..., p)`` and an unbatched ``M : (p, q)`` as one 2-D GEMM (a broadcast matmul would
    run one tiny product per leading index)."""
    return (a.reshape(-1, a.shape[-1]) @ M).reshape(*a.shape[:-1], M.shape[-1])


def _tile_integrals(maps: _BlockMaps, Y, U, K, W4, n: int, m: int):
    """``(Ixx (full n x n), Ixu, Ixpsi, Ix, Iu, Ipsi)`` of the pairs ``(nb, L)`` of a tile whose camouflage is none,
    constant or scalar, from the stage arguments with a column of ones ``Y = [y, 1]`` and the probe at the
    stages ``U`` (or None) (:func:`_tile_stage_buffer`), without forming ``u`` and ``psi``: with ``u = u0 - K y``
    and ``psi = f(t) F0 y``, ``int x u' = int x u0' - (int x x') K'`` and ``int x psi' = (int f x x') F0'``.
    RK4's weights ``w`` (and ``w f``) enter the left factor of each batched product, ``[w Y]' Y`` (the products
    and ``int x``), ``[w f Y]' Y`` and ``[w Y]' U``."""
    nb, L, sub = Y.shape[:3]
    T, n1 = 4 * sub, n + 1
    Wn = W4.repeat(sub).repeat_interleave(n1)                                             # (T (n+1),)
    Yw = (Y.reshape(L * nb, T * n1) * Wn).reshape(L * nb, T, n1)
    Yc = Y.reshape(L * nb, T, n1)
    G = torch.bmm(Yw.transpose(1, 2), Yc).reshape(nb, L, n1, n1)
    YY, Ix = G[..., :n, :n], G[..., n, :n]
    Ixpsi = Ipsi = None
    if maps.kind == "scalar":
        Wf = (maps.f_stage * W4).reshape(L, T).repeat_interleave(n1, -1)                  # (L, T (n+1))
        Yf = (Y.reshape(nb, L, T * n1) * Wf).reshape(L * nb, T, n1)
        Gf = torch.bmm(Yf.transpose(1, 2), Yc).reshape(nb, L, n1, n1)
        F0T = maps.F0.transpose(0, 1)
        Ixpsi, Ipsi = _mm(Gf[..., :n, :n], F0T), _mm(Gf[..., n, :n], F0T)
    elif maps.kind == "const":
        F0T = maps.F0.transpose(0, 1)
        Ixpsi, Ipsi = _mm(YY, F0T), _mm(Ix, F0T)
    if U is not None:
        GU = torch.bmm(Yw.transpose(1, 2), U.reshape(L * nb, T, m)).reshape(nb, L, n1, m)
        Ixu, Iu = GU[..., :n, :], GU[..., n, :]
        if K is not None:
            KT = K.transpose(0, 1)
            Ixu, Iu = Ixu - _mm(YY, KT), Iu - _mm(Ix, KT)
    elif K is not None:
        KT = K.transpose(0, 1)
        Ixu, Iu = -_mm(YY, KT), -_mm(Ix, KT)
    else:
        Ixu = YY.new_zeros(nb, L, n, m)
        Iu = YY.new_zeros(nb, L, m)
    return YY, Ixu, Ixpsi, Ix, Iu, Ipsi


def _tiled_traj(system, x0, K, probe, camouflage, process_noise, t_grid, t0, dt, n_samples, substeps, integrals,
                record_stages, omega) -> Trajectory:
    """:func:`simulate` by :func:`_simulate_tiled`, assembled into a Trajectory."""
    m = system.m
    dtype, device = x0.dtype, x0.device
    h = dt / substeps
    shapes = [x0.shape[:-1]]
    if probe is not None:
        shapes.append(probe(t_grid[0]).shape[:-1])
    if process_noise is not None:
        shapes.append(process_noise.shape[:-2])
    batch = broadcast_shapes(*shapes)
    flat = batch if batch else (1,)
    res = _simulate_tiled(system, x0, K, probe, camouflage, process_noise, t0, dt, n_samples, substeps, integrals,
                          record_stages, flat)
    unb = lambda v: None if v is None else v.reshape(*batch, *v.shape[1:])          # noqa: E731
    X = unb(res["X"])
    _check_states(X, t_grid, n_samples)
    U = unb(res["U0"])
    if U is None:
        U = torch.zeros(*batch, n_samples + 1, m, dtype=dtype, device=device)
    if K is not None:
        U = U - X @ K.transpose(-1, -2)
    Psi = None
    if camouflage is not None:
        Psi = torch.einsum("tmn,...tn->...tm", _on_grid(camouflage, t_grid, 2), X)   # F unbatched
    traj = Trajectory(t=t_grid, x=X, u=U, psi=Psi,
                      rel_error=(omega * h) ** 4 / 2880 + 1e-15 * math.sqrt(n_samples * substeps))
    if record_stages:
        k = (2 * torch.arange(substeps, device=device)[:, None]
             + torch.tensor([0, 1, 1, 2], device=device)).to(dtype)
        ts = (t0 + dt * torch.arange(n_samples, dtype=dtype, device=device))[:, None, None] + (h / 2) * k
        rx, ru, rpsi = (unb(res[k]) for k in ("rx", "ru", "rpsi"))
        traj.stages = StageRecord(t=ts, x=rx, h=h, u=ru, psi=rpsi)
    if integrals:
        traj.Ixx, traj.Ixu, traj.Ixpsi, traj.Ix, traj.Iu, traj.Ipsi = (
            unb(res[k]) for k in ("Ixx", "Ixu", "Ixpsi", "Ix", "Iu", "Ipsi"))
    return traj


def _lti_rk4_samples(M: torch.Tensor, y0: torch.Tensor, n_samples: int, substeps: int, h: float,
                     N: Optional[torch.Tensor] = None, z: Optional[torch.Tensor] = None) -> torch.Tensor:
    """RK4 of ``y' = M y + N z(t)`` (constant ``M : (*bM, d, d)``, ``N : (*bM, d, q)``) at the samples, by the
    step map ``y_{k+1} = Phi y_k + D0 z(t_k) + Dh z(t_k + h/2) + D1 z(t_k + h)``.

    ``z : (*bz, 2 S substeps + 1, q)`` on the stage-time grid ``t_0 + (h/2) j``. Returns ``(*b, S+1, d)``."""
    d = M.shape[-1]
    if n_samples == 0:
        return y0.unsqueeze(-2)
    eye = torch.eye(d, dtype=M.dtype, device=M.device)
    hM = h * M
    hM2 = hM @ hM
    hM3 = hM2 @ hM
    Phi = eye + hM + hM2 / 2 + hM3 / 6 + hM3 @ hM / 24
    c = None
    if N is not None:
        D0 = (h / 6) * (eye + hM + hM2 / 2 + hM3 / 4) @ N
        Dh = (h / 6) * (4 * eye + 2 * hM + hM2 / 2) @ N
        D1 = (h / 6) * N
        c = (torch.einsum("...ij,...kj->...ki", D0, z[..., 0:-1:2, :])
             + torch.einsum("...ij,...kj->...ki", Dh, z[..., 1::2, :])
             + torch.einsum("...ij,...kj->...ki", D1, z[..., 2::2, :]))          # (*b, S*sub, d)
    xs, x_end = _affine_recurrence(Phi.unsqueeze(-3), c, y0, n_samples, substeps)
    return torch.cat([xs[..., :, 0, :], x_end.unsqueeze(-2)], -2)
