"""Measurement and process noise for Monte Carlo studies of the data-driven learner (docs/theory.md, section 10).

Two noise sources, both seeded (``torch.Generator``) and batched over Monte Carlo draws (a leading
``draws`` dimension):

Process noise
-------------
``x' = A x + B v + G w`` with ``w`` white, ``E w(t) w(s)' = W delta(t - s)``. :func:`white_process_noise`
returns the per-RK4-step values of ``G w`` for the ``process_noise`` argument of
:func:`~arrl_torch.simulate.simulate`, which holds each value constant over one RK4 step of length
``h = dt / substeps``. The value of step ``j`` is ``G W^{1/2} xi_j / sqrt(h)``, ``xi_j ~ N(0, I)``
independent, i.e. covariance ``G W G' / h``: the step average of the white noise, whose integral over
the step, ``G (W(t_j + h) - W(t_j))`` for the Wiener process ``W``, has the exact covariance
``G W G' h``. This is the Euler-Maruyama increment; for additive noise the resulting discretisation of
the SDE is strongly convergent (order 1 with RK4 for the drift) and the state covariance converges to
the solution of ``Sigma' = A Sigma + Sigma A' + G W G'`` as ``h -> 0``.

Measurement noise
-----------------
The learner's sensor samples the state at the trajectory's sample instants ``t_j`` (period ``dt`` of
the trajectory: simulate at the *sensor* rate, e.g. ``dt = 1e-3``, ``substeps = 1``, and group samples
into intervals with :func:`~arrl_torch.data.interval_data`); each sample carries independent Gaussian
noise, ``y_j = x(t_j) + e_j``, ``e_j ~ N(0, diag(sigma^2))``. Optionally the recorded control ``u`` carries
noise too (``input_sigma``); the learner's record of the camouflage is ``F(t_j) y_j`` (the camouflage is
applied by a protected actuator to the true state, the learner computes its record from what it measures).

How the measured interval integrals are formed (the honest part)
----------------------------------------------------------------
The learner never sees ``x(t)`` between samples, so it cannot form ``int x x'`` exactly; it forms the
integrals from its measured samples. Two models are offered (``integrals=``):

``"exact_plus_noise"`` (default)
    ``I_meas = I_exact + trap(y y') - trap(x x')`` per sample interval, with ``trap`` the trapezoidal rule
    on the samples. That is: the integral of the measured samples by trapezoidal quadrature, *with the
    quadrature error on the noise-free part removed*. It models a sensor/integrator whose signal path is
    exact (the idealisation of the paper and of every ADP paper that integrates the Kronecker products
    as extra ODE states) and whose per-sample noise enters the integrals as the trapezoidal rule weights
    it: ``h/2 (x_j e_j' + e_j x_j' + e_j e_j')`` at each end of each sample interval. It is exact when
    ``sigma = 0`` (so the noise-free answers are unchanged) and it is what the study uses.
``"trapezoid"``
    ``I_meas = trap(y y')``: the plain trapezoidal quadrature of the measured samples, quadrature error
    included. Realistic, but with a second error source that does not vanish with the noise: a relative
    ``K`` error of about 1e-2 on the consensus case with 10 sub-samples per 0.01 s interval
    (docs/theory.md, section 4). Use it to see that error; it is not the noise study's model.

With either model the end-point terms ``dxx`` and ``dx`` come from the noisy samples ``y`` (the learner
has nothing else), so the noise is largest there; the integrals average it over the interval's samples
and carry a small bias ``+ T Sigma`` in ``int x x'`` (from ``e e'``), which is ``sigma_rel^2`` relative and
left in (it is part of what the learner measures).

Relative noise levels
---------------------
``sigma_rel`` is relative to the size of the signal: channel ``c``'s standard deviation is
``sigma_rel * rms_t(x_c)`` of the noise-free trajectory (per batch element), and likewise for the input.
"""
from __future__ import annotations

import numbers
from typing import Callable, Optional, Sequence

import torch

from ._checks import ShapeError, as_tensor, check_count, check_finite, check_scalar, check_square
from .linalg import sym_quad
from .signals.grid import on_grid
from .simulate import Trajectory
from .errors import ParameterError
from ._checks import broadcast_shapes

__all__ = ["white_process_noise", "measure", "noise_scale", "head", "INTEGRAL_MODELS"]

INTEGRAL_MODELS = ("exact_plus_noise", "trapezoid")
_CHUNK_ELEMENTS = 1 << 19    # measure(): elements of one draw-chunk's largest temporary (4 MB of float64)


def _generator(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(check_count(seed, "seed", minimum=0))


def _psd_sqrt(W: torch.Tensor, name: str) -> torch.Tensor:
    """Symmetric square root of a PSD matrix (clips round-off negatives)."""
    ev, V = torch.linalg.eigh(0.5 * (W + W.transpose(-1, -2)))
    if bool((ev < -1e-12 * ev.abs().max().clamp_min(1e-300)).any()):
        raise ParameterError(f"{name}: expected a positive semi-definite matrix, smallest eigenvalue {float(ev.min()):.3e}")
    return V @ torch.diag_embed(ev.clamp_min(0).sqrt()) @ V.transpose(-1, -2)


def white_process_noise(G, W, *, dt: float, n_samples: int, substeps: int = 10, draws: Optional[int] = None,
                        batch_shape: Sequence[int] = (), seed: int = 0) -> torch.Tensor:
    """Per-RK4-step values of ``G w`` for white noise ``w`` of intensity ``W``.

    Parameters
    ----------
    G : (n, q) tensor, noise input matrix (stated: ``x' = A x + B v + G w``)
    W : (q, q) tensor, symmetric PSD intensity, ``E w(t) w(s)' = W delta(t - s)``
    dt, n_samples, substeps : the simulation grid of :func:`~arrl_torch.simulate.simulate`
        (RK4 step ``h = dt / substeps``)
    draws : int, optional, number of Monte Carlo draws (a leading dimension)
    batch_shape : further batch dimensions after ``draws``
    seed : int

    Returns
    -------
    (draws, *batch_shape, n_samples * substeps, n) tensor (no ``draws`` dimension if ``draws`` is None),
    each step's value with covariance ``G W G' / h``, independent across steps and draws.
    """
    G = as_tensor(G, "G")
    W = as_tensor(W, "W", dtype=G.dtype, device=G.device)
    if G.dim() != 2:
        raise ShapeError(f"G: expected shape (n, q), got {tuple(G.shape)}")
    check_square(W, "W", G.shape[1])
    if W.dim() != 2:
        raise ShapeError(f"W: expected shape ({G.shape[1]}, {G.shape[1]}), got {tuple(W.shape)}")
    check_finite(G, "G")
    check_finite(W, "W")
    dt = check_scalar(dt, "dt", positive=True)
    n_samples, substeps = check_count(n_samples, "n_samples"), check_count(substeps, "substeps")
    if draws is not None:
        draws = check_count(draws, "draws")
    batch_shape = tuple(check_count(b, f"batch_shape[{i}]", minimum=0) for i, b in enumerate(batch_shape))
    h = dt / substeps
    L = G @ _psd_sqrt(W, "W") / h ** 0.5                                    # (n, q)
    lead = ((draws,) if draws is not None else ()) + tuple(batch_shape)
    # device: moved (seeded CPU draws, the same on every device)
    xi = torch.randn(*lead, n_samples * substeps, G.shape[1], generator=_generator(seed), dtype=G.dtype)
    return (xi.to(G.device) @ L.transpose(-1, -2))


def noise_scale(z: torch.Tensor, sigma_rel: float) -> torch.Tensor:
    """Per-channel standard deviation ``sigma_rel * rms_t(z_c)``. ``z : (*batch, T, c)`` -> ``(*batch, 1, c)``."""
    sigma_rel = check_scalar(sigma_rel, "sigma_rel", nonnegative=True)
    check_finite(z, "z")
    return sigma_rel * z.detach().pow(2).mean(-2, keepdim=True).sqrt()


def _trap(z: torch.Tensor, h: float) -> torch.Tensor:
    """Per-sample trapezoidal integrals of samples ``z : (*b, S+1, c)`` -> ``(*b, S, c)``."""
    return 0.5 * h * (z[..., 1:, :] + z[..., :-1, :])


def head(traj: Trajectory, n_samples: int) -> Trajectory:
    """The first ``n_samples`` sample intervals of a trajectory (``n_samples + 1`` samples)."""
    S = traj.t.shape[0] - 1
    n_samples = check_count(n_samples, "n_samples")
    if not (1 <= n_samples <= S):
        raise ParameterError(f"n_samples: expected 1..{S}, got {n_samples}")
    cut = {}
    for name in ("x", "u", "psi"):
        z = getattr(traj, name)
        cut[name] = None if z is None else z[..., :n_samples + 1, :]
    for name, core in (("Ixx", 1), ("Ixu", 2), ("Ixpsi", 2), ("Ix", 1), ("Iu", 1), ("Ipsi", 1)):
        z = getattr(traj, name)
        cut[name] = None if z is None else z[(Ellipsis, slice(0, n_samples)) + (slice(None),) * core]
    return Trajectory(t=traj.t[:n_samples + 1], **cut)


def measure(traj: Trajectory, *, sigma_rel: float = 0.0, sigma=None, input_sigma_rel: float = 0.0,
            draws: Optional[int] = None, seed: int = 0, integrals: str = "exact_plus_noise",
            camouflage: Optional[Callable] = None) -> Trajectory:
    """What the learner measures: noisy samples and the interval integrals formed from them.

    Parameters
    ----------
    traj : Trajectory with integrals, batch ``(*b,)``; its sample period is the sensor's
    sigma_rel : float, state noise standard deviation relative to each channel's RMS (see module doc)
    sigma : (n,) tensor or float, optional, absolute state noise standard deviation (overrides ``sigma_rel``)
    input_sigma_rel : float, noise on the recorded control ``u``, relative to each channel's RMS
    draws : int, optional, number of Monte Carlo draws, put in a new leading dimension
    seed : int, or a sequence of ints (one per draw)
        With one int all draws come from one generator. With a sequence, draw ``i``'s noise comes from
        ``seed[i]`` alone, so a draw does not depend on how many others are drawn beside it (what a
        resumable sweep needs); ``draws`` is then ``len(seed)`` (or must equal it).
    integrals : ``"exact_plus_noise"`` or ``"trapezoid"`` (see module doc)
    camouflage : callable ``F(t) -> (m, n)``, required when ``traj`` carries a camouflage record and the state
        noise is not zero (the learner's record of ``psi`` is ``F(t) y``)

    Returns
    -------
    Trajectory with batch ``(draws, *b)`` (or ``(*b,)``): ``x`` the measured samples, ``u`` and ``psi`` the
    learner's records, per-sample integrals of the measured signals. Feed it to
    :func:`~arrl_torch.data.interval_data`.
    """
    if integrals not in INTEGRAL_MODELS:
        raise ParameterError(f"integrals: expected one of {INTEGRAL_MODELS}, got {integrals!r}")
    if traj.Ixx is None:
        raise ParameterError("traj: has no interval integrals; simulate with integrals=True")
    input_sigma_rel = check_scalar(input_sigma_rel, "input_sigma_rel", nonnegative=True)
    sigma_rel = check_scalar(sigma_rel, "sigma_rel", nonnegative=True)
    if draws is not None:
        draws = check_count(draws, "draws")
    seeds = None
    if not isinstance(seed, numbers.Integral) and isinstance(seed, Sequence):
        seeds = [check_count(si, f"seed[{i}]", minimum=0) for i, si in enumerate(seed)]
        if not seeds:
            raise ParameterError("seed: expected an int or a non-empty sequence of ints (one per draw), got []")
        if draws is not None and draws != len(seeds):
            raise ParameterError(f"draws: expected len(seed) = {len(seeds)} when seed is a sequence, got {draws}")
        draws = len(seeds)
    x, u, psi = traj.x, traj.u, traj.psi
    n, m = traj.n, traj.m
    lead = (draws,) if draws is not None else ()
    g = _generator(seed) if seeds is None else None
    if sigma is not None:
        s_x = as_tensor(sigma, "sigma", dtype=x.dtype, device=x.device)
        if s_x.dim() > 1 or (s_x.dim() == 1 and s_x.shape[0] not in (1, n)):
            raise ShapeError(f"sigma: expected a float or shape ({n},), got {tuple(s_x.shape)}")
        check_finite(s_x, "sigma")
        if bool((s_x < 0).any()):
            raise ParameterError("sigma: expected non-negative standard deviations")
    else:
        s_x = noise_scale(x, sigma_rel)
    s_u = noise_scale(u, input_sigma_rel)
    # device: moved (seeded CPU draws, the same on every device)
    if seeds is None:
        e = torch.randn((*lead, *x.shape), generator=g, dtype=x.dtype).to(x.device)  # device: moved
        eu = torch.randn((*lead, *u.shape), generator=g, dtype=u.dtype).to(u.device)  # device: moved
    else:                                           # draw i: its own generator, state noise then input noise
        gens = [_generator(si) for si in seeds]
        pairs = [(torch.randn(x.shape, generator=gi, dtype=x.dtype),  # device: moved
                  torch.randn(u.shape, generator=gi, dtype=u.dtype)) for gi in gens]  # device: moved
        e = torch.stack([a for a, _ in pairs]).to(x.device)
        eu = torch.stack([b for _, b in pairs]).to(u.device)
    e = e * s_x
    eu = eu * s_u
    y = x + e
    uy = u + eu
    noisy_x = bool((s_x > 0).any())
    F = None
    if psi is not None and noisy_x:
        if camouflage is None:
            raise ParameterError("camouflage: the trajectory carries a camouflage record and the state is noisy; "
                             "pass the camouflage F(t) so the learner's record F(t) y can be formed")
        F = on_grid(camouflage, traj.t, 2)              # (S+1, m, n) or (*b, S+1, m, n): known families vectorised
    h = traj.dt
    S = traj.Ixx.shape[-2]
    xu = lambda a, b: (a.unsqueeze(-1) * b.unsqueeze(-2)).flatten(-2)
    exact = integrals != "trapezoid"
    # The noise-free terms (no draws dimension): their trapezoidal integrals once.
    true = dict(Ixx=_trap(sym_quad(x), h), Ixu=_trap(xu(x, u), h), Ix=_trap(x, h), Iu=_trap(u, h)) if exact else {}
    if psi is not None and exact:
        true.update(Ixpsi=_trap(xu(x, psi), h), Ipsi=_trap(psi, h))

    def integ(name, z_meas):
        meas = _trap(z_meas, h)
        if not exact:
            return meas
        flat = getattr(traj, name).flatten(-2) if name in ("Ixu", "Ixpsi") else getattr(traj, name)
        return flat + (meas - true[name])

    psiy = None
    if psi is not None and F is None:
        psiy = psi.expand(*lead, *psi.shape)

    def measured(rows) -> dict:
        """The measured integrals (and the camouflage record ``psi`` when it is noisy) of the draws ``rows``
        (a slice of the draws dimension; ``None``: the whole batch)."""
        pick = (lambda z: z) if rows is None else (lambda z: z[rows])
        yc, uc = pick(y), pick(uy)
        out = dict(Ixx=integ("Ixx", sym_quad(yc)), Ixu=integ("Ixu", xu(yc, uc)), Ix=integ("Ix", yc),
                   Iu=integ("Iu", uc))
        if psi is not None:
            pc = pick(psiy) if F is None else psi + (F @ pick(e).unsqueeze(-1)).squeeze(-1)
            if F is not None:
                out["psi"] = pc
            out["Ixpsi"], out["Ipsi"] = integ("Ixpsi", xu(yc, pc)), integ("Ipsi", pc)
        return out

    # Monte Carlo draws a few at a time (every operation is per draw and per sample: the same numbers as all at
    # once): the products and their trapezoids are temporaries of a few MB instead of the whole batch's size (a
    # full noise-study record, 50 draws of 10,000 samples, made about 1.6 GB of them per call, each a fresh
    # allocation whose pages the kernel faults in).
    if draws is None:
        res = measured(None)
    else:
        per_draw = (y[0].numel() // n) * max(n * (n + 1) // 2, n * m)     # elements of the largest temporary
        step = max(1, _CHUNK_ELEMENTS // max(1, per_draw))
        res = {}
        for lo in range(0, draws, step):
            for name, v in measured(slice(lo, lo + step)).items():
                if name not in res:
                    res[name] = v.new_empty(draws, *v.shape[1:])
                res[name][lo:lo + v.shape[0]] = v
    Ixx, Ix, Iu = res["Ixx"], res["Ix"], res["Iu"]
    Ixu = res["Ixu"].reshape(*res["Ixu"].shape[:-2], S, n, m)
    if F is not None:
        psiy = res["psi"]
    Ixpsi = None if psi is None else res["Ixpsi"].reshape(Ixu.shape)
    Ipsi = res.get("Ipsi")
    out = Trajectory(t=traj.t, x=y, u=uy, psi=psiy, Ixx=Ixx, Ixu=Ixu, Ixpsi=Ixpsi, Ix=Ix, Iu=Iu, Ipsi=Ipsi)
    # broadcast everything to a common batch (u, psi may lack the draws dim when noise-free)
    batch = broadcast_shapes(y.shape[:-2], Ixx.shape[:-2], uy.shape[:-2])
    for name in ("x", "u", "psi", "Ixx", "Ix", "Iu", "Ipsi"):
        z = getattr(out, name)
        if z is not None:
            setattr(out, name, z.expand(*batch, *z.shape[-2:]))
    for name in ("Ixu", "Ixpsi"):
        z = getattr(out, name)
        if z is not None:
            setattr(out, name, z.expand(*batch, *z.shape[-3:]))
    return out
