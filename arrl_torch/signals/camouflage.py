"""Camouflage couplings ``F(t)``, the paper's camouflage, the ISS bound, and the design families.

A *camouflage* is a callable ``F(t) -> (*batch, m, n)`` of a 0-dim tensor ``t`` giving the coupling
``psi = F(t) x`` that the learner adds to its exploration input (docs/theory.md, section 7). It is
differentiable in its parameters.

Families for design (docs/theory.md, section 9)
-----------------------------------------------
:class:`ConstantCamouflage`, :class:`FourierCamouflage` (truncated Fourier series per entry),
:class:`PiecewiseLinearCamouflage` (linear interpolation between knots in time), :class:`MLPCamouflage`
(a small tanh network of ``t``). A family evaluates a raw ``G(t)`` and returns
``F(t) = gamma G(t) / N(G)`` where ``N`` is a smooth upper bound of ``max_{t in grid} ||G(t)||_2``:

    N(G) = smax_p( S_q(G(t_1)), ..., S_q(G(t_T)) ),   S_q(G) = trace((G'G)^(q/2))^(1/q) >= ||G||_2,
    smax_p(s) = (sum_t s_t^p)^(1/p) >= max_t s_t,

with ``q = 128`` (six squarings of ``G'G``) and ``p = 512``. So ``sup_t ||F(t)||_2 <= gamma`` on the grid
*by construction* for every parameter value (the ISS bound of Assumption 4, no clipping), and ``F`` is
smooth in the parameters. The grid should hold every time at which the plant sees ``F``: every RK4
stage time of the exploration. The bound is conservative by at most
``rank^(1/q) * (number of near-maximal grid points)^(1/p)`` (a few per cent); ``exact=True`` uses the
exact ``max_t ||G(t)||_2`` instead (piecewise smooth), to report final designs with
``sup ||F|| = gamma`` exactly.
"""
from __future__ import annotations

import math
from typing import Callable, Optional

import torch

from .._checks import ShapeError, as_tensor, check_finite
from ..errors import ParameterError

__all__ = ["Camouflage", "ScalarCamouflage", "FunctionCamouflage", "paper_f", "paper_camouflage", "paper_gamma",
           "schatten_norm", "smooth_max", "NormalizedCamouflage",
           "ConstantCamouflage", "FourierCamouflage", "PiecewiseLinearCamouflage", "MLPCamouflage", "mlp_init",
           "SCHATTEN_LOG2", "SMOOTH_MAX_P"]


class Camouflage:
    """Base class of couplings ``F(t) : (*batch, m, n)``; subclasses implement ``__call__(t)``."""

    m: int
    n: int

    def __call__(self, t: torch.Tensor) -> torch.Tensor:  # pragma: no cover - interface
        raise NotImplementedError


class ScalarCamouflage(Camouflage):
    """``F(t) = f(t) M``: a scalar time function times a fixed ``M : (*batch, m, n)``.

    ``f`` maps a 0-dim tensor to a tensor broadcastable to ``(*batch,)``.
    """

    def __init__(self, f: Callable[[torch.Tensor], torch.Tensor], M):
        self.f = f
        self.M = as_tensor(M, "M")
        if self.M.dim() < 2:
            raise ShapeError(f"M: expected shape (*batch, m, n), got {tuple(self.M.shape)}")
        self.m, self.n = self.M.shape[-2:]

    def __call__(self, t):
        return self.f(t)[..., None, None] * self.M


class FunctionCamouflage(Camouflage):
    """Wrap any callable ``F(t) -> (*batch, m, n)``."""

    def __init__(self, fn: Callable[[torch.Tensor], torch.Tensor], m: int, n: int):
        self.fn, self.m, self.n = fn, m, n

    def __call__(self, t):
        return self.fn(t)


def paper_f(t: torch.Tensor) -> torch.Tensor:
    """The paper's scalar camouflage signal with its sign: ``psi = paper_f(t) x``, i.e. the applied input
    ``u - f(t) x`` with ``f(t) = 0.3 (sin t + cos t + 0.02)`` (Sec. VI-A). ``t : (...)`` -> ``(...)``."""
    return -0.3 * (torch.sin(t) + torch.cos(t) + 0.02)


_paper_f = paper_f  # former private name, kept for scripts that used it


def paper_camouflage(n: int, m: Optional[int] = None, *, dtype=torch.float64, device=None) -> ScalarCamouflage:
    """The paper's camouflage: applied input ``u - f(t) x`` with ``f(t) = 0.3 (sin t + cos t + 0.02)``,
    i.e. ``psi = F(t) x`` with ``F(t) = -f(t) [I_m 0]`` (for ``m == n``: ``-f(t) I_n``, Sec. VI-A)."""
    m = n if m is None else m
    return ScalarCamouflage(paper_f, torch.eye(m, n, dtype=dtype, device=device))


def paper_gamma() -> float:
    """``sup_t |0.3 (sin t + cos t + 0.02)| = 0.3 (sqrt 2 + 0.02)``: the paper's camouflage ISS constant."""
    return 0.3 * (math.sqrt(2.0) + 0.02)


# Schatten order q = 2^(SCHATTEN_LOG2 + 1) = 128: within 6^(1/128) - 1 = 1.4 % of ||G||_2 for n = 6.
SCHATTEN_LOG2 = 6
# Grid smooth-max order: a smooth peak covering ~50 grid points is over-estimated by 50^(1/512) - 1 = 0.8 %.
SMOOTH_MAX_P = 512.0


def schatten_norm(G: torch.Tensor, log2: int = SCHATTEN_LOG2) -> torch.Tensor:
    """Smooth upper bound ``(trace (G'G)^(2^log2))^(1/2^(log2+1)) >= ||G||_2``. ``(..., m, n)`` -> ``(...)``.

    Computed by repeated squaring of ``G'G`` scaled by its (detached) Frobenius norm; the function is
    homogeneous, so the scaling changes neither the value nor the gradient."""
    M = G.transpose(-1, -2) @ G if G.shape[-1] <= G.shape[-2] else G @ G.transpose(-1, -2)
    c = torch.linalg.matrix_norm(M.detach()).clamp_min(1e-300)[..., None, None]
    M = M / c
    for _ in range(log2):
        M = M @ M
    tr = torch.diagonal(M, dim1=-2, dim2=-1).sum(-1)
    return c[..., 0, 0].sqrt() * tr.clamp_min(1e-300) ** (1.0 / 2 ** (log2 + 1))


def smooth_max(s: torch.Tensor, p: float = SMOOTH_MAX_P, dim: int = -1) -> torch.Tensor:
    """``(sum s^p)^(1/p) >= max s`` for ``s >= 0`` along ``dim`` (scaled by the detached max)."""
    top = s.detach().amax(dim, keepdim=True).clamp_min(1e-300)
    return top.squeeze(dim) * ((s / top) ** p).sum(dim) ** (1.0 / p)


class NormalizedCamouflage(Camouflage):
    """Base of the families: ``F(t) = scale * G(t)``, ``scale = gamma / N(G)`` over ``t_grid``.

    Subclasses define ``raw(t)`` (0-dim ``t`` -> ``(*b, m, n)``) and ``raw_grid(t_grid)`` (-> ``(*b, T, m, n)``).
    """

    def _normalise(self, gamma: float, t_grid: Optional[torch.Tensor], exact: bool):
        if not gamma > 0:
            raise ParameterError(f"gamma: expected a positive ISS bound, got {gamma}")
        self.gamma, self.exact = float(gamma), exact
        G = self.raw_grid(t_grid)
        if G.shape[-2:] != (self.m, self.n):
            raise ShapeError(f"camouflage raw values: expected (*b, T, {self.m}, {self.n}), got {tuple(G.shape)}")
        if exact:
            N = torch.linalg.matrix_norm(G, ord=2).amax(-1)
        else:
            N = smooth_max(schatten_norm(G), dim=-1)
        self.scale = self.gamma / N.clamp_min(1e-300)

    def __call__(self, t):
        return self.scale[..., None, None] * self.raw(t)

    def grid_values(self, t_grid: torch.Tensor) -> torch.Tensor:
        """``F`` on a grid, ``(*b, T, m, n)``."""
        return self.scale[..., None, None, None] * self.raw_grid(t_grid)


class ConstantCamouflage(NormalizedCamouflage):
    """``F = gamma G / N(G)``, ``G : (*b, m, n)`` (time-invariant, so the grid is irrelevant)."""

    def __init__(self, G: torch.Tensor, gamma: float, *, t_grid=None, exact: bool = False):
        self.G = as_tensor(G, "G")
        if self.G.dim() < 2:
            raise ShapeError(f"G: expected shape (*batch, m, n), got {tuple(self.G.shape)}")
        self.m, self.n = self.G.shape[-2:]
        self._normalise(gamma, None, exact)

    def raw(self, t):
        return self.G

    def raw_grid(self, t_grid):
        return self.G.unsqueeze(-3)


class FourierCamouflage(NormalizedCamouflage):
    """Truncated Fourier series per entry, ``G_ij(t) = a0_ij + sum_k a_kij cos(w_k tau) + b_kij sin(w_k tau)``,
    ``tau = t - t0``, ``w_k = pi k / T_window`` (period ``2 T_window``: no forced periodicity in the window).

    Parameters
    ----------
    coef : (*b, m, n, 2K+1) tensor, ordered ``[a0, a1, b1, ..., aK, bK]``
    gamma : float; t_grid : (T,) exploration grid; t0, T_window : float
    """

    def __init__(self, coef: torch.Tensor, gamma: float, t_grid: torch.Tensor, *, t0: float, T_window: float,
                 exact: bool = False):
        self.coef = as_tensor(coef, "coef")
        if self.coef.dim() < 3 or self.coef.shape[-1] % 2 != 1:
            raise ShapeError(f"coef: expected shape (*batch, m, n, 2K+1), got {tuple(self.coef.shape)}")
        self.m, self.n = self.coef.shape[-3:-1]
        self.K = (self.coef.shape[-1] - 1) // 2
        self.t0, self.T = float(t0), float(T_window)
        self._w = math.pi / self.T * torch.arange(1, self.K + 1, dtype=self.coef.dtype, device=self.coef.device)
        self._normalise(gamma, t_grid, exact)

    def _basis(self, t: torch.Tensor) -> torch.Tensor:
        """``(...)`` -> ``(..., 2K+1)``, ``[1, cos w_1 tau, sin w_1 tau, ...]`` (one vectorised op)."""
        tau = (t - self.t0).unsqueeze(-1)
        wt = tau * self._w
        return torch.cat([torch.ones_like(tau), torch.stack([torch.cos(wt), torch.sin(wt)], -1).flatten(-2)], -1)

    def raw(self, t):
        return self.coef @ self._basis(t)

    def raw_grid(self, t_grid):
        return torch.einsum("...ijk,tk->...tij", self.coef, self._basis(t_grid))


class PiecewiseLinearCamouflage(NormalizedCamouflage):
    """Linear interpolation in time between ``J`` equally spaced knots on ``[t0, t0 + T_window]`` (held
    constant outside). ``values : (*b, J, m, n)``."""

    def __init__(self, values: torch.Tensor, gamma: float, t_grid: torch.Tensor, *, t0: float,
                 T_window: float, exact: bool = False):
        self.values = as_tensor(values, "values")
        if self.values.dim() < 3 or self.values.shape[-3] < 2:
            raise ShapeError(f"values: expected shape (*batch, J >= 2, m, n), got {tuple(self.values.shape)}")
        self.J = self.values.shape[-3]
        self.m, self.n = self.values.shape[-2:]
        self.t0, self.T = float(t0), float(T_window)
        self._normalise(gamma, t_grid, exact)

    def _weights(self, t: torch.Tensor):
        s = ((t - self.t0) / self.T * (self.J - 1)).clamp(0, self.J - 1)
        i = torch.clamp(torch.floor(s).long(), 0, self.J - 2)
        return i, (s - i.to(s.dtype))

    def raw(self, t):
        i, w = self._weights(t)
        i = int(i)
        return (1 - w) * self.values[..., i, :, :] + w * self.values[..., i + 1, :, :]

    def raw_grid(self, t_grid):
        i, w = self._weights(t_grid)
        w = w[:, None, None]
        return (1 - w) * self.values[..., i, :, :] + w * self.values[..., i + 1, :, :]


def mlp_init(m: int, n: int, *, hidden: int = 16, seed: int = 0, batch_shape: tuple = (),
             dtype=torch.float64, device=None) -> dict:
    """Random parameters of :class:`MLPCamouflage` (Xavier-like scales), drawn on the CPU (the same draws on
    every device) and moved to ``device``."""
    g = torch.Generator().manual_seed(seed)
    # device: moved (seeded CPU draws, the same on every device)
    r = lambda *s, sc: (torch.randn(*batch_shape, *s, generator=g, dtype=dtype) * sc).to(device)  # noqa: E731
    return {"W1": r(hidden, 1, sc=2.0), "b1": r(hidden, sc=1.0), "W2": r(hidden, hidden, sc=1 / math.sqrt(hidden)),
            "b2": r(hidden, sc=0.1), "W3": r(m * n, hidden, sc=1 / math.sqrt(hidden)), "b3": r(m * n, sc=0.1)}


class MLPCamouflage(NormalizedCamouflage):
    """``G(t) = W3 tanh(W2 tanh(W1 s + b1) + b2) + b3`` reshaped to ``(m, n)``, ``s = 2 (t - t0)/T - 1``.
    ``params``: dict of ``W1 (*b, H, 1), b1 (*b, H), W2 (*b, H, H), b2 (*b, H), W3 (*b, mn, H), b3 (*b, mn)``."""

    def __init__(self, params: dict, m: int, n: int, gamma: float, t_grid: torch.Tensor, *, t0: float,
                 T_window: float, exact: bool = False):
        self.p = params
        self.m, self.n = m, n
        if params["W3"].shape[-2] != m * n:
            raise ShapeError(f"params['W3']: expected shape (*b, {m * n}, H), got {tuple(params['W3'].shape)}")
        self.t0, self.T = float(t0), float(T_window)
        self._normalise(gamma, t_grid, exact)

    def _net(self, s: torch.Tensor) -> torch.Tensor:               # s (T,) -> (*b, T, m, n)
        p = self.p
        h = torch.tanh(s[:, None] * p["W1"][..., None, :, 0] + p["b1"][..., None, :])
        h = torch.tanh(h @ p["W2"].transpose(-1, -2) + p["b2"][..., None, :])
        y = h @ p["W3"].transpose(-1, -2) + p["b3"][..., None, :]
        return y.reshape(*y.shape[:-1], self.m, self.n)

    def raw(self, t):
        return self._net((2 * (t - self.t0) / self.T - 1).reshape(1))[..., 0, :, :]

    def raw_grid(self, t_grid):
        return self._net(2 * (t_grid - self.t0) / self.T - 1)
