"""Interval data from recorded samples: quadrature between the samples and an estimate of its error.

:func:`~arrl_torch.data.interval_data` needs a :class:`~arrl_torch.simulate.Trajectory` from the toolkit's
own simulator, whose interval integrals are exact (integrated as extra ODE states, docs/theory.md,
section 4). Data from anywhere else (a test rig, a hardware-in-the-loop run, another simulator, a CSV of
logged signals) are samples ``t_j, x(t_j), u(t_j)`` (and the learner's camouflage record ``psi(t_j)``),
and the integrals ``int x (x) x``, ``int x (x) u``, ``int x (x) psi``, ``int x``, ``int u``, ``int psi`` over
each interval must be formed by quadrature. That quadrature sets the accuracy of the learned gain: the
trapezoidal rule on 0.01 s samples of the consensus exploration (a probe up to 100 rad/s) gives a
useless ``K``.

Quadrature methods (``quadrature=``)
------------------------------------
``"trapezoid"``  the trapezoidal rule on the samples of each integrand (order 2).
``"simpson"``    Simpson's rule: the piecewise quadratic through sample triples ``(0, 1, 2), (2, 3, 4), ...``
                 of each integrand, integrated over every sample span (order 4 when every interval
                 boundary is an even sample index, so that intervals hold whole Simpson pairs; order 3
                 when intervals cut the pairs).
``"spline"``     a cubic not-a-knot spline through the samples of each *signal* (``x``, the feedback part
                 of ``u``, ``psi``); the products are integrated exactly on every sample span by
                 Gauss-Legendre nodes (4 nodes: exact for the degree-6 products). Order 4, with a much
                 smaller constant than Simpson's rule on the products.
``"quintic"``    the same with a degree-5 spline and 6 nodes (order 6).
``"robust"``     the ``"spline"`` integrals with the end-point term ``dxx`` replaced by the cumulative-integral
                 regression of :mod:`arrl_torch.robust` (for measurement noise; docs/theory.md, section 10).

The splines are built with :func:`scipy.interpolate.make_interp_spline` on the CPU in float64 and do not
propagate gradients; ``"trapezoid"`` and ``"simpson"`` are torch operations (differentiable, any device).
The end-point terms ``dxx``, ``dx`` are always the recorded samples at the interval boundaries.

What the input did between the samples (``input_hold=``)
-------------------------------------------------------
The recorded control is split as ``u = u0 + r``: ``u0`` the exploration input (``probe``), ``r`` the rest
(state feedback during exploration, as smooth as ``x``; interpolated like ``x``).

``"continuous"`` ``u0`` is smooth: ``probe(t)`` if the learner passes its probe as a callable (evaluated
                 exactly at the quadrature nodes), otherwise ``u`` is interpolated like a state.
``"linear"``     ``u0`` is linear between its samples (a first-order hold; python-control's
                 ``forced_response`` assumes this). The slope of the plant's input jumps at every sample, so
                 ``x`` is continuously differentiable but ``x''`` jumps at the sample instants, and only there.
                 Every integral is taken span by span (never across a sample) with the exact linear ``u0``;
                 interpolating ``u0`` as if smooth instead leaves an ``O(h^2)`` error in ``int x (x) u``
                 (measured 3e-2 in ``K`` on the consensus network at 1 kHz).
``"zoh"``        ``u0`` is held at its sample value on ``[t_j, t_{j+1})`` (sample-and-hold); ``x'`` jumps at
                 the samples.

With a held input a spline through the samples of ``x`` would smooth over the kinks (error ``O(h^4)``
for the linear hold, ``O(h^2)`` for the zoh, whatever the spline's degree). The spline quadratures
therefore interpolate ``y = x - B w1 - A_c B w2`` instead, with ``w1``, ``w2`` the exact first and second
primitives of the held input: ``y`` has the jumps two derivatives higher, and ``x = spline(y) + B w1 +
A_c B w2``. ``B`` and the closed loop ``A_c`` that the held input drives are least-squares fits to the
same record (``dx = A_c int x + B int u0`` over the sample spans); they only shape the ripple between the
samples, so their own errors enter at higher order (``hold_terms`` = 2 terms, 1, or 0 for none). Feedback
parts interpolated from samples (``r``, ``psi``) get the same correction through their least-squares
feedback matrix on ``x``. The product rules (trapezoid, Simpson) do not correct (orders 4 and 2 for the
two holds, at best).

``probe`` may be a callable ``u0(t) -> (*batch, m)`` (of a 0-dim tensor; exact between samples with
``"continuous"``, sampled and held otherwise) or an array of ``u0`` samples ``(*batch, S+1, m)``; ``None``
means ``u0 = u`` for ``"linear"``/``"zoh"``. ``psi_hold`` says the same of the camouflage record (default
``"continuous"``: ``psi = F(t) x`` applied continuously); ``camouflage=F`` (a callable
``F(t) -> (*batch, m, n)``) forms ``psi = F(t) x(t)`` exactly at the nodes.

Error estimate
--------------
The same interpolants built on every other sample (the same rule at half the rate; the exactly known
parts, held inputs and callables, are unchanged, and the end-point terms stay the recorded ones) give a
second version of the data whose integration error is about ``2^p`` times larger for a method of order
``p``. :func:`recorded_k_error` learns the gain from both; their difference divided by ``2^p - 1``
(Richardson's estimate of the error of the accurate version) times ``ESTIMATE_SAFETY`` is the quadrature
part, with ``p`` lowered to the order observed from a third, quarter-rate version when the samples are
too sparse for the method's asymptotic order. The kink error of a held input is the same at both rates, so for a corrected hold the change made
by the last correction term is added (the last term of a series bounds what it leaves), and for the
product rules with a held input the difference to the corrected cubic spline. :func:`k_error_estimate`
is the general building block: the gain difference between two versions of the same data.
:func:`learn_recorded` warns (:class:`~arrl_torch.errors.AccuracyWarning`) when the estimate exceeds the
requested ``accuracy`` and says what sampling rate would reach it: ``rate * (estimate / accuracy)^(1/p)``.
Measured performance and the estimate's reliability: ``docs/recorded_data.md``.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, replace
from typing import Callable, NamedTuple, Optional, Union

import numpy as np
import torch

from ._checks import as_tensor, check_finite
from .data import IntervalData, interval_data
from .errors import AccuracyWarning, NonFiniteError, ParameterError, ShapeError
from .learn import ALGORITHMS, LearnResult, learn
from .linalg import sym_quad, sym_to_full
from .simulate import Trajectory
from ._checks import broadcast_shapes

__all__ = ["QUADRATURES", "INPUT_HOLDS", "check_times", "interval_boundaries", "quadrature_order",
           "recorded_trajectory", "recorded_data", "RecordedData", "recorded_data_versions", "KErrorEstimate",
           "k_error_estimate", "recorded_k_error", "integral_error", "required_rate", "RecordedResult", "learn_recorded"]

QUADRATURES = ("trapezoid", "simpson", "spline", "quintic", "robust")
INPUT_HOLDS = ("continuous", "linear", "zoh")
# Order of the integration error in the sample spacing h (relative error of an interval integral ~ h^p).
ORDERS = {"trapezoid": 2, "simpson": 4, "spline": 4, "quintic": 6, "robust": 4}
# The input's hold caps the order, by the number of hold-correction terms (0, 1, 2): a linear hold makes x''
# jump at the samples, a zoh x'; each correction term moves the jump one derivative up (measured orders,
# docs/recorded_data.md).
HOLD_ORDERS = {"linear": (4, 5, 6), "zoh": (2, 3, 4)}
_PRODUCT_RULES = ("trapezoid", "simpson")
# Interpolant degree per method (Lagrange pieces for the product rules, spline degree otherwise).
_DEGREE = {"trapezoid": 1, "simpson": 2, "spline": 3, "quintic": 5, "robust": 3}
# Gauss-Legendre nodes per sample span: exact for the products of the interpolants (degree 2 * degree).
_NODES = {"trapezoid": 2, "simpson": 2, "spline": 4, "quintic": 6, "robust": 4}
# With a callable (probe or camouflage) the integrand is not polynomial: 6 nodes make the Gauss error
# ((w h / 2)^12 / 12!) negligible next to the interpolation error up to w h ~ 1.
CALLABLE_NODES = 6
# Spans evaluated at once (bounds the memory of the node arrays).
CHUNK_SPANS = 4096
# Nodes per call of a vectorised probe / camouflage.
CALLABLE_CHUNK = 8192
# Interval boundaries given as times must match a sample to this fraction of the local spacing.
TIME_RTOL = 1e-6
# The K error estimate: Richardson's (K_h - K_2h) / (2^p - 1) times this factor (measured: Richardson alone
# is within a factor 1.3 of the true error once asymptotic, docs/recorded_data.md).
ESTIMATE_SAFETY = 2.0
# The observed order (three rates) is used when lower than the method's, but not below this (an observed
# order near zero means no convergence at all: the estimate is then the plain difference times safety).
MIN_ORDER = 1.0
# Above this relative estimate the error model is not in its asymptotic regime; the warning says so.
UNRELIABLE_ESTIMATE = 0.1

Probe = Union[Callable[[torch.Tensor], torch.Tensor], torch.Tensor, np.ndarray, None]


# --------------------------------------------------------------------------------------------- validation
def check_times(t, name: str = "t", *, dtype=None, device=None) -> torch.Tensor:
    """Validate sample times: a 1-D, finite, strictly increasing ``(S+1,)`` tensor with ``S >= 1``.

    Non-uniform sampling is allowed. Raises :class:`ShapeError`, :class:`NonFiniteError` or
    :class:`ParameterError` (unsorted or duplicate times, naming the first offending samples).
    """
    t = as_tensor(_contiguous(t), name, dtype=dtype, device=device)
    if t.dim() != 1 or t.shape[0] < 2:
        raise ShapeError(f"{name}: expected a 1-D array of at least 2 sample times, got shape {tuple(t.shape)}")
    check_finite(t, name)
    d = t[1:] - t[:-1]
    bad = torch.nonzero(d <= 0).flatten()
    if bad.numel():
        i = int(bad[0])
        kind = "duplicate" if float(d[i]) == 0 else "unsorted"
        raise ParameterError(f"{name}: sample times must be strictly increasing; {kind} times at samples {i} and "
                             f"{i + 1} ({name}[{i}] = {float(t[i])!r}, {name}[{i + 1}] = {float(t[i + 1])!r}); "
                             f"{bad.numel()} such pair(s) in all. Sort the record and drop repeated samples")
    return t


def _contiguous(a):
    # numpy views with negative strides (a[::-1]) cannot become tensors directly
    return np.ascontiguousarray(a) if isinstance(a, np.ndarray) else a


def _signals(t, x, u, psi):
    x = as_tensor(_contiguous(x), "x")
    dtype, device = x.dtype, x.device
    t = check_times(t, dtype=dtype, device=device)
    S1 = t.shape[0]
    u = as_tensor(_contiguous(u), "u", dtype=dtype, device=device)
    for z, nm, what in ((x, "x", "n"), (u, "u", "m")):
        if z.dim() < 2 or z.shape[-2] != S1:
            raise ShapeError(f"{nm}: expected shape (*batch, {S1}, {what}) (one row per sample time), got "
                             f"{tuple(z.shape)}")
    m = u.shape[-1]
    if psi is not None:
        psi = as_tensor(_contiguous(psi), "psi", dtype=dtype, device=device)
        if psi.dim() < 2 or psi.shape[-2:] != (S1, m):
            raise ShapeError(f"psi: expected shape (*batch, {S1}, {m}) like u, got {tuple(psi.shape)}")
    for z, nm in ((x, "x"), (u, "u"), (psi, "psi")):
        if z is not None:
            check_finite(z, nm)
    shapes = [x.shape[:-2], u.shape[:-2]] + ([psi.shape[:-2]] if psi is not None else [])
    try:
        batch = broadcast_shapes(*shapes)
    except ShapeError as exc:
        raise ShapeError(f"x, u, psi: batch dimensions {[tuple(s) for s in shapes]} do not broadcast") from exc
    x = x.expand(*batch, *x.shape[-2:])
    u = u.expand(*batch, *u.shape[-2:])
    psi = psi.expand(*batch, *psi.shape[-2:]) if psi is not None else None
    return t, x, u, psi


def _check_option(value, name, options):
    if value not in options:
        raise ParameterError(f"{name}: expected one of {options}, got {value!r}")


def interval_boundaries(t, *, samples_per_interval: Optional[int] = None, boundaries=None,
                        skip: int = 0) -> torch.Tensor:
    """Sample indices ``(L+1,)`` (long, on ``t``'s device) of the interval boundaries.

    Parameters
    ----------
    t : (S+1,) tensor of sample times
    samples_per_interval : int, sample spans per interval (default 1); intervals start at sample ``skip``
    boundaries : (L+1,) array, optional, instead of ``samples_per_interval``: increasing sample indices
        (integers) or sample times (floats, each must be a sample time)
    skip : int, samples dropped at the start (with ``samples_per_interval``)
    """
    t = check_times(t)
    S = t.shape[0] - 1
    if boundaries is not None:
        if samples_per_interval is not None or skip:
            raise ParameterError("boundaries: give either boundaries or samples_per_interval/skip, not both")
        b = torch.as_tensor(np.asarray(boundaries), device=t.device)
        if b.dim() != 1 or b.shape[0] < 2:
            raise ShapeError(f"boundaries: expected a 1-D array of at least 2 entries, got shape {tuple(b.shape)}")
        if b.is_floating_point():
            tb = b.to(t.dtype).to(t.device)
            idx = torch.searchsorted(t, tb).clamp(0, S)
            lo = (idx - 1).clamp(min=0)
            near = torch.where((t[lo] - tb).abs() < (t[idx] - tb).abs(), lo, idx)
            gap = torch.cat([t[1:] - t[:-1], t[-1:] - t[-2:-1]])[near.clamp(max=S - 1)]
            miss = torch.nonzero((t[near] - tb).abs() > TIME_RTOL * gap).flatten()
            if miss.numel():
                j = int(miss[0])
                raise ParameterError(f"boundaries: time {float(tb[j])!r} is not a sample time (nearest sample "
                                     f"t[{int(near[j])}] = {float(t[near[j]])!r}); interval boundaries must be "
                                     f"sample instants")
            b = near
        b = b.to(dtype=torch.long, device=t.device)
        if bool((b < 0).any()) or bool((b > S).any()):
            raise ParameterError(f"boundaries: sample indices must lie in [0, {S}], got {b.min().item()} .. "
                                 f"{b.max().item()}")
        if bool((b[1:] <= b[:-1]).any()):
            raise ParameterError("boundaries: expected strictly increasing interval boundaries")
        return b
    k = 1 if samples_per_interval is None else int(samples_per_interval)
    if k < 1 or skip < 0 or skip + k > S:
        raise ParameterError(f"samples_per_interval={samples_per_interval}, skip={skip}: need k >= 1 and "
                             f"skip + k <= {S} sample spans")
    L = (S - skip) // k
    return skip + k * torch.arange(L + 1, device=t.device)


def quadrature_order(quadrature: str, input_hold: str = "continuous", psi_hold: str = "continuous", *,
                     boundaries: Optional[torch.Tensor] = None, hold_terms: int = 2) -> int:
    """Order ``p`` of the integration error (relative interval-integral error ~ ``h^p``) of a method with the
    given holds. Simpson's rule is order 3 when some boundary is an odd sample index; a held input caps the
    order (:data:`HOLD_ORDERS`, by the number of hold-correction terms; the product rules do not correct)."""
    _check_option(quadrature, "quadrature", QUADRATURES)
    _check_option(input_hold, "input_hold", INPUT_HOLDS)
    _check_option(psi_hold, "psi_hold", INPUT_HOLDS)
    p = ORDERS[quadrature]
    if quadrature == "simpson" and boundaries is not None and bool((torch.as_tensor(boundaries) % 2 != 0).any()):
        p = 3
    terms = 0 if quadrature in _PRODUCT_RULES else min(max(int(hold_terms), 0), 2)
    for hold in (input_hold, psi_hold):
        if hold != "continuous":
            p = min(p, HOLD_ORDERS[hold][terms])
    return int(p)


# ------------------------------------------------------------------------------------------ interpolation
def _gauss(t: torch.Tensor, G: int):
    """Node times ``(S, G)`` and weights ``(S, G)`` (span integral = sum of weight * value) of every span."""
    xg, wg = np.polynomial.legendre.leggauss(G)
    xg = torch.as_tensor(xg, dtype=t.dtype, device=t.device)
    wg = torch.as_tensor(wg, dtype=t.dtype, device=t.device)
    h = t[1:] - t[:-1]
    tau = t[:-1, None] + 0.5 * (xg + 1) * h[:, None]
    return tau, 0.5 * wg * h[:, None], (tau - t[:-1, None]) / h[:, None]


class _Lagrange:
    """Piecewise polynomial of degree 1 (knot spans) or 2 (knot triples ``(0,1,2), (2,3,4), ...``) through the
    samples ``knots``, evaluated at the nodes of every sample span."""

    def __init__(self, t, tau, knots, degree):
        K = knots.numel()
        if K < degree + 1:
            raise ParameterError(f"quadrature: {K} samples are too few for a degree-{degree} rule "
                                 f"(need {degree + 1})")
        knots = knots.to(t.device)
        tk = t[knots]
        j = (torch.searchsorted(tk, t[:-1], right=True) - 1).clamp(0, K - 2)
        start = j if degree == 1 else (2 * torch.div(j, 2, rounding_mode="floor")).clamp(max=K - 3)
        pos = start[:, None] + torch.arange(degree + 1, device=t.device)          # (S, d+1) knot positions
        tn = tk[pos]
        Lw = torch.ones(*tau.shape, degree + 1, dtype=t.dtype, device=t.device)
        for a in range(degree + 1):
            for c in range(degree + 1):
                if c != a:
                    Lw[..., a] = Lw[..., a] * (tau - tn[:, c, None]) / (tn[:, a] - tn[:, c])[:, None]
        self.idx = knots[pos]                                                     # (S, d+1) sample indices
        self.L = Lw                                                               # (S, G, d+1)

    def at(self, f: torch.Tensor, sl: slice = slice(None)) -> torch.Tensor:
        """``f : (*b, S+1, c)`` -> values ``(*b, s, G, c)`` on the spans ``sl``."""
        g = f[..., self.idx[sl], :]                                               # (*b, s, d+1, c)
        return torch.einsum("sga,...sac->...sgc", self.L[sl], g)

    def span_integral(self, f: torch.Tensor, w: torch.Tensor, sl: slice = slice(None)) -> torch.Tensor:
        """Integral ``(*b, s, c)`` of the interpolant of ``f`` over each span of ``sl``."""
        W = torch.einsum("sga,sg->sa", self.L[sl], w[sl])
        return torch.einsum("sa,...sac->...sc", W, f[..., self.idx[sl], :])


class _Spline:
    """Spline of degree ``degree`` (not-a-knot) through the samples ``knots``, at the nodes of every span."""

    def __init__(self, t, tau, knots, degree):
        from scipy.interpolate import make_interp_spline
        K = knots.numel()
        if K < degree + 1:
            raise ParameterError(f"quadrature: {K} samples are too few for a degree-{degree} spline "
                                 f"(need {degree + 1})")
        self._make = make_interp_spline
        self.tk = t.detach().cpu().double().numpy()[knots.cpu().numpy()]
        self.knots = knots.cpu().numpy()
        self.tau = tau.detach().cpu().double().numpy()
        self.degree = degree

    def at(self, f: torch.Tensor, sl: slice = slice(None), times: Optional[np.ndarray] = None) -> torch.Tensor:
        """``f : (*b, S+1, c)`` -> values ``(*b, s, G, c)`` at the nodes of the spans ``sl`` (or at ``times``,
        ``(S, k)``)."""
        y = f.detach().cpu().double().numpy()
        batch, c = y.shape[:-2], y.shape[-1]
        yk = np.moveaxis(y[..., self.knots, :], -2, 0).reshape(len(self.knots), -1)
        spl = self._make(self.tk, yk, k=self.degree, axis=0)
        tau = self.tau[sl] if times is None else times
        v = spl(tau.reshape(-1)).reshape(*tau.shape, *batch, c)                # (s, G, *b, c)
        nb = len(batch)
        v = v.transpose(*range(2, 2 + nb), 0, 1, 2 + nb)                        # (*b, s, G, c)
        return torch.as_tensor(np.ascontiguousarray(v), dtype=f.dtype, device=f.device)


def _hold_primitives(f: torch.Tensor, t: torch.Tensor, s: torch.Tensor, hold: str):
    """Exact first and second primitives ``w1 = int_{t_0}^t f``, ``w2 = int_{t_0}^t w1`` of held samples
    ``f : (*b, S+1, c)``: at the samples ``(*b, S+1, c)`` and at the nodes (fractions ``s : (S, G)``)
    ``(*b, S, G, c)``."""
    h = (t[1:] - t[:-1])[:, None]                                          # (S, 1)
    a = f[..., :-1, :]
    d = (f[..., 1:, :] - a) if hold == "linear" else torch.zeros_like(a)
    # On span i, f = a + d s: int_0^s = h (a s + d s^2 / 2), and int_0^s of that = h^2 (a s^2 / 2 + d s^3 / 6).
    inc1 = h * (a + d / 2)
    w1 = torch.cat([torch.zeros_like(f[..., :1, :]), inc1.cumsum(-2)], -2)
    inc2 = h * w1[..., :-1, :] + h * h * (a / 2 + d / 6)
    w2 = torch.cat([torch.zeros_like(f[..., :1, :]), inc2.cumsum(-2)], -2)
    hs, s1 = h[..., None], s[..., None]
    an, dn = a[..., None, :], d[..., None, :]
    w1n = w1[..., :-1, None, :] + hs * (an * s1 + dn * s1 ** 2 / 2)
    w2n = w2[..., :-1, None, :] + hs * w1[..., :-1, None, :] * s1 + hs * hs * (an * s1 ** 2 / 2 + dn * s1 ** 3 / 6)
    return w1, w2, w1n, w2n


def _eval_callable(fn, tau: torch.Tensor, name: str, core: int) -> torch.Tensor:
    """``fn`` at the times ``tau : (S, G)`` -> ``(*b, S, G, *core)``: vectorised with ``torch.func.vmap`` over
    the times, one call per time when ``fn`` does not support it."""
    flat = tau.reshape(-1)
    parts = []
    for i in range(0, flat.numel(), CALLABLE_CHUNK):
        chunk = flat[i:i + CALLABLE_CHUNK]
        try:
            parts.append(torch.func.vmap(fn)(chunk))
        except (RuntimeError, TypeError, ValueError):
            # fn does data-dependent Python control flow on t (not vmappable): call it time by time.
            parts.append(torch.stack(torch.broadcast_tensors(*[fn(ti) for ti in chunk])))
    v = torch.cat(parts, 0)
    if not torch.is_floating_point(v) or v.dim() < 1 + core:
        raise ShapeError(f"{name}: expected a floating tensor with {core} core dimension(s), got {v.dtype} of "
                         f"shape {tuple(v.shape[1:])}")
    check_finite(v, name)
    v = v.reshape(*tau.shape, *v.shape[1:])
    nd = v.dim()
    return v.permute(*range(2, nd - core), 0, 1, *range(nd - core, nd))


def _hold_at(f: torch.Tensor, s: torch.Tensor, hold: str) -> torch.Tensor:
    """Exact values ``(*b, S, G, c)`` at the nodes (fractions ``s : (S, G)`` of each span) of samples held
    linearly or constant."""
    a = f[..., :-1, None, :]
    if hold == "zoh":
        return a.expand(*a.shape[:-2], s.shape[-1], a.shape[-1])
    return a + s[..., None] * (f[..., 1:, None, :] - a)


# ----------------------------------------------------------------------------------------- the integrals
def _wsum(v: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    return torch.einsum("...sgc,sg->...sc", v, w)


def _outer(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a.unsqueeze(-1) * b.unsqueeze(-2)).flatten(-2)


def _span_integrals(t, x, u, psi, *, quadrature, input_hold, psi_hold, probe, camouflage, knots, nodes,
                    hold_terms=2):
    """Per-span integrals ``(*b, S, .)`` of every integrand (the layout of :class:`Trajectory`)."""
    n, m = x.shape[-1], u.shape[-1]
    batch = x.shape[:-2]
    S = t.shape[0] - 1
    callable_probe = callable(probe)
    G = nodes or max(_NODES[quadrature], CALLABLE_NODES if (callable_probe or callable(camouflage)) else 0)
    tau, w, s = _gauss(t, G)
    degree = _DEGREE[quadrature]
    product_rule = quadrature in _PRODUCT_RULES
    interp = (_Lagrange if product_rule else _Spline)(t, tau, knots, degree)

    # u = u0 + r: u0 known between the samples (held or a callable), r interpolated like x.
    U0n, r = None, u
    if callable_probe and input_hold == "continuous":
        U0n = _eval_callable(probe, tau, "probe", 1)
        r = u - _eval_callable(probe, t[:, None], "probe", 1)[..., 0, :]
    elif input_hold != "continuous" or probe is not None:
        if probe is None:
            u0s = u
        elif callable_probe:
            u0s = _eval_callable(probe, t[:, None], "probe", 1)[..., 0, :]
        else:
            u0s = as_tensor(probe, "probe", dtype=x.dtype, device=x.device)
            if u0s.dim() < 2 or u0s.shape[-2:] != u.shape[-2:]:
                raise ShapeError(f"probe: expected samples of shape (*batch, {S + 1}, {m}) like u, got "
                                 f"{tuple(u0s.shape)}")
            check_finite(u0s, "probe")
        u0s = u0s.expand(*batch, S + 1, m)
        if input_hold == "continuous":
            r = u          # a sampled smooth probe is interpolated with the rest
        else:
            U0n, r = _hold_at(u0s, s, input_hold), u - u0s
    if U0n is not None:
        U0n = U0n.expand(*batch, S, G, m)
    if r is not None and U0n is not None and bool((r == 0).all()):
        r = None

    Psin_known, Fn = None, None
    if psi is not None or camouflage is not None:
        if camouflage is not None and psi_hold == "continuous":
            Fn = _eval_callable(camouflage, tau, "camouflage", 2)                 # (*b, S, G, m, n)
            if Fn.shape[-2:] != (m, n):
                raise ShapeError(f"camouflage: expected F(t) of shape (*batch, {m}, {n}), got {tuple(Fn.shape[-2:])}")
        elif psi is None:
            raise ParameterError("psi: the camouflage record is needed with psi_hold != 'continuous'")
        elif psi_hold != "continuous":
            Psin_known = _hold_at(psi, s, psi_hold)

    Xn = interp.at(x)                                                             # (*b, S, G, n)
    Rn = interp.at(r) if (r is not None and not product_rule) else None
    Psin = None
    if psi is not None and Fn is None and Psin_known is None and not product_rule:
        Psin = interp.at(psi)
    held = [(u0s, input_hold)] if (U0n is not None and input_hold != "continuous") else []
    if Psin_known is not None:
        held.append((psi, psi_hold))
    if held and hold_terms > 0 and not product_rule:
        Xc = _hold_corrected(t, x, s, w, interp, Xn, held, hold_terms)
        # Feedback parts (r = -K x, psi = F x) interpolated from their samples carry the same kinks as x:
        # correct them by the least-squares feedback matrix z ~ G x of their samples times the state's correction.
        if Rn is not None:
            Rn = Rn + _feedback_correction(r, x, Xc - Xn)
        if Psin is not None:
            Psin = Psin + _feedback_correction(psi, x, Xc - Xn)
        Xn = Xc
    out = {k: [] for k in ("Ixx", "Ixu", "Ixpsi", "Ix", "Iu", "Ipsi")}
    has_psi = psi is not None or Fn is not None
    for i0 in range(0, S, CHUNK_SPANS):
        sl = slice(i0, min(S, i0 + CHUNK_SPANS))
        ws, xs = w[sl], Xn[..., sl, :, :]
        ux = 0
        if product_rule:
            Ixx = interp.span_integral(sym_quad(x), w, sl)
            Ixu = interp.span_integral(_outer(x, r), w, sl) if r is not None else 0
            Iu = interp.span_integral(r, w, sl) if r is not None else 0
        else:
            Ixx = _wsum(sym_quad(xs), ws)
            Ixu, Iu = 0, 0
            if Rn is not None:
                ux = Rn[..., sl, :, :]
        if U0n is not None:
            ux = ux + U0n[..., sl, :, :]
        if not isinstance(ux, int):
            Ixu = Ixu + _wsum(_outer(xs, ux), ws)
            Iu = Iu + _wsum(ux, ws)
        out["Ixx"].append(Ixx)
        out["Ixu"].append(Ixu.reshape(*batch, sl.stop - sl.start, n, m))
        out["Ix"].append(_wsum(xs, ws))
        out["Iu"].append(Iu)
        if has_psi:
            if Fn is not None:
                Fs = Fn[..., sl, :, :, :]
                if product_rule:
                    # x psi' = (x x') F': the product rule on x x', F exact at the nodes.
                    xx = sym_to_full(interp.at(sym_quad(x), sl), n)               # (*b, s, G, n, n)
                    Ixpsi = torch.einsum("...sgab,...sgcb,sg->...sac", xx, Fs, ws)
                else:
                    Ixpsi = torch.einsum("...sga,...sgcb,...sgb,sg->...sac", xs, Fs, xs, ws)
                psis = (Fs @ xs.unsqueeze(-1)).squeeze(-1)
                Ipsi = _wsum(psis, ws)
            elif Psin_known is not None:
                ps = Psin_known[..., sl, :, :]
                Ixpsi, Ipsi = _wsum(_outer(xs, ps), ws), _wsum(ps, ws)
            elif product_rule:
                Ixpsi = interp.span_integral(_outer(x, psi), w, sl)
                Ipsi = interp.span_integral(psi, w, sl)
            else:
                ps = Psin[..., sl, :, :]
                Ixpsi, Ipsi = _wsum(_outer(xs, ps), ws), _wsum(ps, ws)
            out["Ixpsi"].append(Ixpsi.reshape(*batch, sl.stop - sl.start, n, m))
            out["Ipsi"].append(Ipsi)
    res = {k: (torch.cat(v, -3 if k in ("Ixu", "Ixpsi") else -2) if v else None) for k, v in out.items()}
    if not has_psi:
        res["Ixpsi"] = res["Ipsi"] = None
    return res


def _hold_corrected(t, x, s, w, interp, Xn, held, terms):
    """The state at the nodes with the kinks of a held input taken out of the interpolation.

    With ``x' = A_c x + B v_h + (smooth)``, ``v_h`` the held input (its slope, or its value, jumps at the
    samples), ``y = x - B w1 - A_c B w2`` (``w1, w2`` the exact first and second primitives of ``v_h``) has the
    jumps only in a derivative two orders higher, so ``x = spline(y) + B w1 + A_c B w2`` is interpolated with
    the kinks where they are. ``A_c`` (the closed loop the held input drives) and ``B`` are fitted by least
    squares to the record (``dx = A_c int x + B int v_h`` over the sample spans, twice, the second time with
    the corrected ``int x``); they only shape the inter-sample ripple, so their own error enters at higher
    order. Implemented as ``spline(x) + B (w1 - spline(w1)) + A_c B (w2 - spline(w2))`` (the spline is linear).
    """
    n = x.shape[-1]
    batch = x.shape[:-2]
    parts = [_hold_primitives(f, t, s, hold) for f, hold in held]
    vh = sum(_hold_at(f, s, hold) for f, hold in held)
    w1 = sum(p[0] for p in parts)
    w2 = sum(p[1] for p in parts)
    r1 = sum(p[2] for p in parts) - interp.at(w1)
    r2 = sum(p[3] for p in parts) - interp.at(w2)
    Xs = Xn
    Iv = _wsum(vh, w).expand(*batch, *vh.shape[-3:-2], vh.shape[-1])
    dx = x[..., 1:, :] - x[..., :-1, :]
    for _ in range(2):
        Z = torch.cat([_wsum(Xn, w), Iv], -1)                                   # (*b, S, n + m)
        Theta = torch.linalg.lstsq(Z, dx, driver="gels").solution               # reproducible (not gelsy)
        Ac, Bh = Theta[..., :n, :].transpose(-1, -2), Theta[..., n:, :].transpose(-1, -2)
        ABh = Ac @ Bh
        Xn = Xs + torch.einsum("...sgm,...nm->...sgn", r1, Bh)
        if terms > 1:
            Xn = Xn + torch.einsum("...sgm,...nm->...sgn", r2, ABh)
    return Xn


def _feedback_correction(z: torch.Tensor, x: torch.Tensor, dX: torch.Tensor) -> torch.Tensor:
    """``G dX`` with ``G : (*b, c, n)`` the least-squares fit ``z_j ~ G x_j`` over the samples."""
    G = torch.linalg.lstsq(x, z, driver="gels").solution.transpose(-1, -2)     # reproducible (not gelsy)
    return torch.einsum("...sgn,...cn->...sgc", dX, G)


def _decimated(S: int, step: int, device=None) -> torch.Tensor:
    """Every ``step``-th sample index of ``0 .. S``, and ``S``."""
    k = torch.arange(0, S + 1, step, device=device)
    return torch.cat([k, torch.tensor([S], device=device)]) if S % step else k


def recorded_trajectory(t, x, u, psi=None, *, quadrature: str = "spline", input_hold: str = "continuous",
                        psi_hold: str = "continuous", probe: Probe = None, camouflage: Optional[Callable] = None,
                        knot_step: int = 1, nodes: Optional[int] = None,
                        hold_terms: int = 2) -> Trajectory:
    """A :class:`~arrl_torch.simulate.Trajectory` of recorded samples with per-span integrals by quadrature.

    Parameters
    ----------
    t : (S+1,) array, sample times (strictly increasing, not necessarily uniform)
    x : (*batch, S+1, n) array, states at the samples
    u : (*batch, S+1, m) array, recorded control at the samples
    psi : (*batch, S+1, m) array, optional, the learner's camouflage record at the samples
    quadrature, input_hold, psi_hold, probe, camouflage : see the module docstring
    knot_step : int, build the interpolants on every ``knot_step``-th sample (and the last): 2 is the same
        rule at half the rate (the error-estimate version); the exactly known parts are not decimated
    nodes : int, optional, Gauss-Legendre nodes per span (default: exact for the method's products)

    Returns
    -------
    Trajectory whose ``Ixx ... Ipsi`` are the ``S`` per-span integrals (feed it to
    :func:`~arrl_torch.data.interval_data`, :func:`~arrl_torch.robust.denoise`, ...). The tensors follow
    ``x``'s dtype and device.
    """
    _check_option(quadrature, "quadrature", QUADRATURES)
    _check_option(input_hold, "input_hold", INPUT_HOLDS)
    _check_option(psi_hold, "psi_hold", INPUT_HOLDS)
    t, x, u, psi = _signals(t, x, u, psi)
    S = t.shape[0] - 1
    if int(knot_step) < 1:
        raise ParameterError(f"knot_step: expected an integer >= 1, got {knot_step!r}")
    knots = _decimated(S, int(knot_step), t.device)
    I = _span_integrals(t, x, u, psi, quadrature=quadrature, input_hold=input_hold, psi_hold=psi_hold,
                        probe=probe, camouflage=camouflage, knots=knots, nodes=nodes,
                        hold_terms=hold_terms)
    if psi is None and camouflage is not None:
        psi = (_eval_callable(camouflage, t[:, None], "camouflage", 2)[..., 0, :, :] @ x.unsqueeze(-1)).squeeze(-1)
    return Trajectory(t=t, x=x, u=u, psi=psi, **I)


def _group(traj: Trajectory, b: torch.Tensor, *, robust_from: Optional[Trajectory] = None) -> IntervalData:
    """Interval data of the per-span trajectory grouped at the boundaries ``b`` (sample indices)."""
    S = traj.t.shape[0] - 1
    dev = traj.x.device
    b = b.to(dev)
    seg = torch.full((S,), -1, dtype=torch.long, device=dev)
    for_l = torch.repeat_interleave(torch.arange(b.numel() - 1, device=dev), b[1:] - b[:-1])
    seg[b[0]:b[-1]] = for_l
    L = b.numel() - 1
    keep = seg >= 0

    def grp(z, core):
        if z is None:
            return None
        dim = z.dim() - 1 - core
        zk = z[(Ellipsis, keep) + (slice(None),) * core]
        shape = list(zk.shape)
        shape[dim] = L
        return zk.new_zeros(shape).index_add(dim, seg[keep], zk)

    coarse = Trajectory(t=traj.t[b], x=traj.x[..., b, :], u=traj.u[..., b, :],
                        psi=traj.psi[..., b, :] if traj.psi is not None else None,
                        Ixx=grp(traj.Ixx, 1), Ixu=grp(traj.Ixu, 2), Ixpsi=grp(traj.Ixpsi, 2), Ix=grp(traj.Ix, 1),
                        Iu=grp(traj.Iu, 1), Ipsi=grp(traj.Ipsi, 1))
    if robust_from is not None:
        from .robust import denoise, integral_regression
        data = denoise(coarse, Gamma=integral_regression(robust_from))
    else:
        data = interval_data(coarse)
    T = float((traj.t[b[-1]] - traj.t[b[0]]) / L)
    return replace(data, T=T)


def recorded_data(t, x, u, psi=None, *, samples_per_interval: Optional[int] = None, boundaries=None,
                  skip: int = 0, quadrature: str = "spline", input_hold: str = "continuous",
                  psi_hold: str = "continuous", probe: Probe = None, camouflage: Optional[Callable] = None,
                  knot_step: int = 1, nodes: Optional[int] = None,
                  hold_terms: int = 2) -> IntervalData:
    """Interval data from recorded samples (the recorded-data counterpart of
    :func:`~arrl_torch.data.interval_data`).

    Parameters
    ----------
    t : (S+1,) array, sample times (strictly increasing; non-uniform allowed)
    x : (*batch, S+1, n) array
    u : (*batch, S+1, m) array, the recorded control
    psi : (*batch, S+1, m) array, optional, the learner's camouflage record
    samples_per_interval : int, sample spans per interval (default 1), from sample ``skip``
    boundaries : (L+1,) array, optional, interval boundaries as sample indices or sample times
    skip : int
    quadrature : ``"trapezoid"``, ``"simpson"``, ``"spline"`` (default), ``"quintic"`` or ``"robust"``
    input_hold : ``"continuous"``, ``"linear"`` or ``"zoh"``: what the exploration input did between samples
    psi_hold : the same for the camouflage record
    probe : callable ``u0(t)`` or ``(*batch, S+1, m)`` samples of the exploration input, optional
    camouflage : callable ``F(t) -> (*batch, m, n)``, optional (``psi = F(t) x`` exactly between samples)
    knot_step : int, the interpolants on every ``knot_step``-th sample (2: half the rate, for the error estimate)
    nodes : int, optional, Gauss-Legendre nodes per sample span
    hold_terms : int, 0, 1 or 2: terms of the hold correction of the spline quadratures (see the module
        docstring); 0 interpolates the state through the kinks a held input causes

    Returns
    -------
    IntervalData with ``L`` rows; ``T`` is the mean interval length. ``Ixpsi`` is None without ``psi``.
    """
    traj = recorded_trajectory(t, x, u, psi, quadrature=quadrature, input_hold=input_hold, psi_hold=psi_hold,
                               probe=probe, camouflage=camouflage, knot_step=knot_step, nodes=nodes,
                               hold_terms=hold_terms)
    b = interval_boundaries(traj.t, samples_per_interval=samples_per_interval, boundaries=boundaries, skip=skip)
    return _group(traj, b, robust_from=traj if quadrature == "robust" else None)


class RecordedData(NamedTuple):
    """Interval data from recorded samples with the versions for the error estimate.

    data : IntervalData (the requested quadrature)
    half_rate : IntervalData (the same interpolants on every other sample)
    quarter_rate : IntervalData (on every fourth sample; gives the observed order) or None (too few samples)
    hold_partner : IntervalData or None (one hold-correction term fewer; None without a corrected hold)
    quadrature, input_hold, psi_hold : str
    order : int, the order ``p`` of the integration error (with the holds' caps), for the rate extrapolation
    richardson_order : int, the order relating ``data`` and ``half_rate`` (the interpolants' own order)
    rate_hz : float, the sampling rate ``1 / max(spacing)``
    boundaries : (L+1,) long tensor, the interval boundaries (sample indices)
    """

    data: IntervalData
    half_rate: IntervalData
    quarter_rate: Optional[IntervalData]
    hold_partner: Optional[IntervalData]
    quadrature: str
    input_hold: str
    psi_hold: str
    order: int
    richardson_order: int
    rate_hz: float
    boundaries: torch.Tensor


def recorded_data_versions(t, x, u, psi=None, *, samples_per_interval: Optional[int] = None, boundaries=None,
                           skip: int = 0, quadrature: str = "spline", input_hold: str = "continuous",
                           psi_hold: str = "continuous", probe: Probe = None, camouflage: Optional[Callable] = None,
                           nodes: Optional[int] = None, hold_terms: int = 2) -> RecordedData:
    """:func:`recorded_data` (arguments as there) with the versions :func:`recorded_k_error` compares: the
    same interpolants on every other sample, and (for a held input with ``hold_terms > 0`` and a spline
    quadrature) the data with one hold-correction term fewer."""
    kw = dict(quadrature=quadrature, input_hold=input_hold, psi_hold=psi_hold, probe=probe, camouflage=camouflage,
              nodes=nodes)
    full = recorded_trajectory(t, x, u, psi, hold_terms=hold_terms, **kw)
    psi_rec = full.psi if psi is not None else None
    half = recorded_trajectory(full.t, full.x, full.u, psi_rec, knot_step=2, hold_terms=hold_terms, **kw)
    S = full.t.shape[0] - 1
    quarter = None
    if S // 4 >= 2 * (_DEGREE[quadrature] + 1):
        quarter = recorded_trajectory(full.t, full.x, full.u, psi_rec, knot_step=4, hold_terms=hold_terms, **kw)
    b = interval_boundaries(full.t, samples_per_interval=samples_per_interval, boundaries=boundaries, skip=skip)
    robust = quadrature == "robust"
    data = _group(full, b, robust_from=full if robust else None)
    data_h = _group(half, b, robust_from=half if robust else None)
    data_q = _group(quarter, b, robust_from=quarter if robust else None) if quarter is not None else None
    corrected = _corrects_hold(quadrature, input_hold, psi_hold, psi is not None or camouflage is not None,
                               hold_terms)
    partner = None
    if corrected:
        less = recorded_trajectory(full.t, full.x, full.u, psi_rec, hold_terms=hold_terms - 1, **kw)
        partner = _group(less, b, robust_from=less if robust else None)
    elif _corrects_hold("spline", input_hold, psi_hold, psi is not None or camouflage is not None, 2) \
            and quadrature in _PRODUCT_RULES:
        # The product rules do not correct the kinks of a held input, and the half-rate version has the same
        # kink error: compare with the corrected cubic spline, which is far more accurate.
        ref = recorded_trajectory(full.t, full.x, full.u, psi_rec, **{**kw, "quadrature": "spline"})
        partner = _group(ref, b)
    rate = float(1.0 / (full.t[1:] - full.t[:-1]).max())
    order = quadrature_order(quadrature, input_hold, psi_hold, boundaries=b, hold_terms=hold_terms)
    rich = quadrature_order(quadrature, boundaries=b)
    return RecordedData(data, data_h, data_q, partner, quadrature, input_hold, psi_hold, order, rich, rate, b)


def _corrects_hold(quadrature, input_hold, psi_hold, has_psi, hold_terms) -> bool:
    held = input_hold != "continuous" or (has_psi and psi_hold != "continuous")
    return bool(held and hold_terms > 0 and quadrature not in _PRODUCT_RULES)


# ----------------------------------------------------------------------------------------- error estimate
class KErrorEstimate(NamedTuple):
    """Estimated error of a learned gain.

    absolute : (*batch,) tensor, the estimate of ``||K - K_true||_F``
    relative : (*batch,) tensor, ``absolute / ||K||_F``
    K : (*batch, m, n) tensor, the gain learned from the accurate data
    K_reference : (*batch, m, n) tensor, the gain learned from the less accurate data
    scale : float, the factor on ``||K - K_reference||_F``
    components : dict, for :func:`recorded_k_error` the relative parts (``"quadrature"``, ``"hold"``),
        largest over the batch
    """

    absolute: torch.Tensor
    relative: torch.Tensor
    K: torch.Tensor
    K_reference: torch.Tensor
    scale: float
    components: dict = {}


def k_error_estimate(data_a: IntervalData, data_b: IntervalData, Q, R, K0=None, algorithm: str = "reduced", *,
                     order: Optional[int] = None, safety: float = 1.0,
                     result_a: Optional[LearnResult] = None, **learn_kwargs) -> KErrorEstimate:
    """Error estimate of the gain learned from ``data_a``, from the gain learned from a less accurate
    version ``data_b`` of the same record (the same intervals).

    Rationale: the learned gain is a smooth function of the data (the fixed point of least-squares policy
    iterations), so an integration error ``e`` moves it by ``J e + O(e^2)``. When ``data_b`` is the same
    quadrature at half the rate, its error is ``2^p e`` for a method of order ``p``, so
    ``K_b - K_a = (2^p - 1) J e`` and Richardson's estimate of the error of ``K_a`` is
    ``||K_a - K_b|| / (2^p - 1)`` (returned times ``safety``). Without ``order`` the plain difference times
    ``safety`` is returned: for ``data_b`` with a larger error of another kind (a lower-order rule, one
    correction term fewer) it estimates the error of ``data_b``, an upper estimate for ``data_a``.
    Any other pair of data versions (a future estimate for the simulator's data, noisy re-draws) fits
    the same call.

    Parameters
    ----------
    data_a, data_b : IntervalData, the same intervals
    Q, R, K0, algorithm, learn_kwargs : as in :func:`~arrl_torch.learn.learn`
    order : int, optional, the order ``p`` relating the two versions' errors (``data_b`` at half the rate)
    safety : float, factor on the estimate
    result_a : LearnResult, optional, the result already learned from ``data_a``

    Returns
    -------
    KErrorEstimate (``components`` empty)
    """
    if data_a.dx.shape != data_b.dx.shape or data_a.Iu.shape != data_b.Iu.shape:
        raise ShapeError(f"data_a, data_b: expected the same intervals, got dx {tuple(data_a.dx.shape)} and "
                         f"{tuple(data_b.dx.shape)}")
    if not safety > 0:
        raise ParameterError(f"safety: expected a positive factor, got {safety!r}")
    if order is not None and not order > 0:
        raise ParameterError(f"order: expected a positive order, got {order!r}")
    ra = result_a if result_a is not None else learn(data_a, Q, R, K0, algorithm=algorithm, **learn_kwargs)
    rb = learn(data_b, Q, R, K0, algorithm=algorithm, check_stability=False,
               **{k: v for k, v in learn_kwargs.items() if k != "check_stability"})
    scale = safety / (2.0 ** order - 1.0) if order is not None else safety
    Ka, Kb = ra.K.detach(), rb.K.detach()
    absolute = scale * torch.linalg.matrix_norm(Ka - Kb)
    relative = absolute / torch.linalg.matrix_norm(Ka).clamp_min(1e-300)
    return KErrorEstimate(absolute, relative, Ka, Kb, scale, {})


def recorded_k_error(rec: RecordedData, Q, R, K0=None, algorithm: str = "reduced", *,
                     result: Optional[LearnResult] = None, safety: float = ESTIMATE_SAFETY,
                     **learn_kwargs) -> KErrorEstimate:
    """The ``K`` error estimate of recorded data: ``safety`` times Richardson's estimate from the half-rate
    version (the interpolation error between samples) plus, for a corrected hold, the change made by the last
    hold-correction term (the size of the last term of the correction series bounds what it leaves; the
    half-rate version cannot see that error, which is the same at both rates). The order in Richardson's
    divisor ``2^p - 1`` is the method's, or the order observed from the quarter-rate version when that is
    lower (not yet asymptotic: a smaller divisor, a larger estimate).

    Parameters
    ----------
    rec : RecordedData from :func:`recorded_data_versions`
    Q, R, K0, algorithm, learn_kwargs : as in :func:`~arrl_torch.learn.learn`
    result : LearnResult, optional, already learned from ``rec.data``
    safety : float, factor on the Richardson part

    Returns
    -------
    KErrorEstimate with ``components``: ``"quadrature"`` and ``"hold"`` (relative parts, largest over the
    batch), ``"observed_order"`` and ``"order_used"``
    """
    res = result if result is not None else learn(rec.data, Q, R, K0, algorithm=algorithm, **learn_kwargs)
    p = rec.richardson_order
    diff = k_error_estimate(rec.data, rec.half_rate, Q, R, K0, algorithm, result_a=res, **learn_kwargs)
    comps = {}
    if rec.quarter_rate is not None:
        # Observed order from three rates: ||K_2h - K_4h|| / ||K_h - K_2h|| ~ 2^p in the asymptotic regime.
        # Before it the observed order is lower; Richardson with the lower order stays an upper estimate.
        rb = learn(rec.quarter_rate, Q, R, K0, algorithm=algorithm, check_stability=False,
                   **{k: v for k, v in learn_kwargs.items() if k != "check_stability"})
        far = torch.linalg.matrix_norm(diff.K_reference - rb.K.detach())
        near = torch.linalg.matrix_norm(diff.K - diff.K_reference)
        ratio = float((far / near.clamp_min(1e-300)).min())
        observed = math.log2(ratio) if ratio > 1 else 0.0
        comps["observed_order"] = observed
        p = min(p, max(observed, MIN_ORDER))
    scale = safety / (2.0 ** p - 1.0)
    absolute = scale * diff.absolute
    comps["quadrature"] = float((absolute / torch.linalg.matrix_norm(diff.K).clamp_min(1e-300)).max())
    comps["order_used"] = p
    if rec.hold_partner is not None:
        hp = k_error_estimate(rec.data, rec.hold_partner, Q, R, K0, algorithm, result_a=res, **learn_kwargs)
        absolute = absolute + hp.absolute
        comps["hold"] = float(hp.relative.max())
    q = diff._replace(scale=scale)
    relative = absolute / torch.linalg.matrix_norm(q.K).clamp_min(1e-300)
    return KErrorEstimate(absolute, relative, q.K, q.K_reference, q.scale, comps)


def integral_error(data_a: IntervalData, data_b: IntervalData, *, order: Optional[int] = None) -> dict:
    """Relative difference ``||a - b||_F / ||a||_F`` of each integral block (largest over the batch), divided
    by ``2^p - 1`` when ``order`` is given (Richardson, ``data_b`` at half the rate)."""
    scale = 1.0 / (2.0 ** order - 1.0) if order is not None else 1.0
    out = {}
    for name in ("Ixx", "Ixu", "Ixpsi", "Ix", "Iu", "Ipsi", "dxx"):
        a, b = getattr(data_a, name), getattr(data_b, name)
        if a is None or b is None:
            continue
        num = torch.linalg.vector_norm((a - b).flatten(-2), dim=-1)
        den = torch.linalg.vector_norm(a.flatten(-2), dim=-1).clamp_min(1e-300)
        out[name] = float((num / den).max()) * scale
    return out


def required_rate(rate_hz: float, estimate: float, accuracy: float, order: int) -> float:
    """Sampling rate at which a method of order ``p`` whose error is ``estimate`` at ``rate_hz`` reaches
    ``accuracy``: ``rate_hz * (estimate / accuracy)^(1/p)``."""
    if not (accuracy > 0 and rate_hz > 0 and order > 0):
        raise ParameterError(f"rate_hz, accuracy and order must be positive, got {rate_hz}, {accuracy}, {order}")
    return rate_hz * (max(estimate, 0.0) / accuracy) ** (1.0 / order)


# ---------------------------------------------------------------------------------------------- learning
@dataclass
class RecordedResult:
    """Result of :func:`learn_recorded`.

    Attributes
    ----------
    result : LearnResult (``K``, ``P``, rank, cond, iterations, converged, ...)
    data : IntervalData the gain was learned from
    K_error : KErrorEstimate or None
    quadrature, input_hold : str
    order : int
    rate_hz : float, ``1 / max(spacing)``
    accuracy : float or None, the requested relative accuracy of ``K``
    required_rate_hz : float or None, the rate the estimate says reaches ``accuracy`` (when an estimate
        and an accuracy are given)
    warnings : list of str, the messages of the accuracy warnings issued
    """

    result: LearnResult
    data: IntervalData
    K_error: Optional[KErrorEstimate]
    quadrature: str
    input_hold: str
    order: int
    rate_hz: float
    accuracy: Optional[float]
    required_rate_hz: Optional[float]
    warnings: list

    @property
    def K(self) -> torch.Tensor:
        return self.result.K


def learn_recorded(t, x, u, psi=None, *, Q, R, K0=None, algorithm: str = "reduced", accuracy: Optional[float] = None,
                   error_estimate: bool = True, samples_per_interval: Optional[int] = None, boundaries=None,
                   skip: int = 0, quadrature: str = "spline", input_hold: str = "continuous",
                   psi_hold: str = "continuous", probe: Probe = None, camouflage: Optional[Callable] = None,
                   hold_terms: int = 2, **learn_kwargs) -> RecordedResult:
    """Learn the LQR gain from recorded samples, with an error estimate of the gain.

    Parameters
    ----------
    t, x, u, psi, samples_per_interval, boundaries, skip, quadrature, input_hold, psi_hold, probe,
    camouflage, hold_terms : as in :func:`recorded_data`
    Q : (n, n), R : (m, m), K0 : (*batch, m, n), algorithm, learn_kwargs : as in :func:`~arrl_torch.learn.learn`
    accuracy : float, optional, the wanted relative accuracy ``||dK||_F / ||K||_F``; an
        :class:`~arrl_torch.errors.AccuracyWarning` says what sampling rate would reach it when the estimate
        exceeds it
    error_estimate : bool, compute the estimate (:func:`recorded_k_error`: one or two more policy iterations)

    Returns
    -------
    RecordedResult
    """
    _check_option(algorithm, "algorithm", ALGORITHMS)
    if accuracy is not None and not accuracy > 0:
        raise ParameterError(f"accuracy: expected a positive relative accuracy, got {accuracy!r}")
    if accuracy is not None and not error_estimate:
        raise ParameterError("accuracy: checking an accuracy needs error_estimate=True")
    kw = dict(samples_per_interval=samples_per_interval, boundaries=boundaries, skip=skip, quadrature=quadrature,
              input_hold=input_hold, psi_hold=psi_hold, probe=probe, camouflage=camouflage, hold_terms=hold_terms)
    if error_estimate:
        rec = recorded_data_versions(t, x, u, psi, **kw)
        data, order, rate = rec.data, rec.order, rec.rate_hz
    else:
        data = recorded_data(t, x, u, psi, **kw)
        tt = check_times(t)
        rate = float(1.0 / (tt[1:] - tt[:-1]).max())
        order = quadrature_order(quadrature, input_hold, psi_hold, hold_terms=hold_terms)
    est, need, msgs = None, None, []
    if error_estimate:
        # The recorded path's own estimate (two quadrature rates) replaces learn()'s generic one: learn's
        # AccuracyWarning would repeat it less precisely, so only this function's warning is issued.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", AccuracyWarning)
            res = learn(data, Q, R, K0, algorithm=algorithm, **learn_kwargs)
            est = recorded_k_error(rec, Q, R, K0, algorithm, result=res, **learn_kwargs)
    else:
        res = learn(data, Q, R, K0, algorithm=algorithm, **learn_kwargs)
    if error_estimate:
        worst = float(est.relative.max())
        if accuracy is not None:
            need = required_rate(rate, worst, accuracy, order)
            if worst > accuracy:
                msg = (f"recorded data: the relative K error estimate {worst:.2e} exceeds the requested accuracy "
                       f"{accuracy:.1e} (quadrature={quadrature!r}, input_hold={input_hold!r}, order {order} at "
                       f"{rate:.4g} Hz); sampling at about {need:.3g} Hz would reach it")
                if order < ORDERS[quadrature]:
                    msg += (" (the order is limited by the hold of the input between samples; a higher-order "
                            "quadrature does not help)")
                elif quadrature != "quintic":
                    msg += ", or use quadrature='quintic' (order 6)"
                if worst > UNRELIABLE_ESTIMATE:
                    msg += (f". An estimate above {UNRELIABLE_ESTIMATE:g} is itself unreliable (the samples are too "
                            f"sparse for the method's asymptotic order): the gain may be far worse")
                msgs.append(msg)
                warnings.warn(msg, AccuracyWarning, stacklevel=2)
    return RecordedResult(res, data, est, quadrature, input_hold, order, rate, accuracy, need, msgs)
