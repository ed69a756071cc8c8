"""Attack inputs ``zeta(t) -> (*batch, m)``: zero before ``start``, callables of a 0-dim tensor ``t``.

The covert attacker of docs/theory.md, section 6 adds ``zeta`` to the plant input from ``T_a = start``.
:class:`AttackSignal` is a fixed waveform (sines, step, ramp) of a given amplitude;
:class:`FourierAttack` is a member of the attack class of the covert-damage analysis, coefficients in the
orthonormal basis :func:`attack_basis` of the attack window. Both are differentiable in their amplitude
or coefficients.
"""
from __future__ import annotations

import math

import torch

from .._checks import ShapeError, as_tensor, check_finite
from ..errors import AttackConfigError
from .._checks import broadcast_shapes

__all__ = ["ATTACK_KINDS", "AttackSignal", "FourierAttack", "attack_basis"]

ATTACK_KINDS = ("sines", "step", "ramp")
# An attack is on from this long before its nominal start (a start on the sample grid counts as on).
START_ATOL = 1e-12


class AttackSignal:
    """The malicious input ``zeta(t)``, zero before ``start``.

    Parameters
    ----------
    kind : ``"sines"``, ``"step"`` or ``"ramp"``
    m : int, number of input channels
    amplitude : float or tensor broadcastable to ``(*batch, m)`` (may require grad)
        ``"sines"``: RMS of each channel times ``sqrt 2`` (each of the ``n_sines`` sines has amplitude
        ``amplitude / sqrt(n_sines)``); ``"step"``: the step height; ``"ramp"``: the slope (per second).
    start : float, attack start ``T_a`` in seconds
    seed : int, draws the frequencies and phases (``"sines"``) or the channel signs (``"step"``, ``"ramp"``)
    n_sines : int, sines per channel (``"sines"``)
    band : (low, high), rad/s, log-uniform frequency band (``"sines"``)

    ``zeta(t) : (*batch, m)`` for a 0-dim tensor ``t``. ``"sines"``:
    ``zeta_j = a_j / sqrt(k) sum_l sin(w_jl (t - start) + phi_jl)``; ``"step"``: ``a_j s_j``;
    ``"ramp"``: ``a_j s_j (t - start)``, with ``s_j = +-1`` drawn from ``seed``.
    """

    def __init__(self, kind: str, m: int, *, amplitude=1.0, start: float = 5.0, seed: int = 0,
                 n_sines: int = 5, band: tuple[float, float] = (0.5, 5.0), dtype=torch.float64, device=None):
        if kind not in ATTACK_KINDS:
            raise AttackConfigError(f"kind: expected one of {ATTACK_KINDS}, got {kind!r}")
        if not isinstance(m, int) or m < 1:
            raise AttackConfigError(f"m: expected a positive integer number of input channels, got {m!r}")
        if not math.isfinite(float(start)):
            raise AttackConfigError(f"start: expected a finite time in seconds, got {start!r}")
        if kind == "sines" and (n_sines < 1 or not (0 < band[0] < band[1])):
            raise AttackConfigError(f"sines: need n_sines >= 1 and 0 < band[0] < band[1], got n_sines={n_sines}, "
                                    f"band={band}")
        self.kind, self.m, self.start, self.seed = kind, m, float(start), seed
        self.amplitude = as_tensor(amplitude, "amplitude", dtype=dtype, device=device)
        check_finite(self.amplitude, "amplitude")
        try:
            broadcast_shapes(self.amplitude.shape, (m,))
        except ShapeError as exc:
            raise ShapeError(f"amplitude: expected a shape broadcastable to (*batch, {m}), got "
                             f"{tuple(self.amplitude.shape)}") from exc
        g = torch.Generator().manual_seed(seed)
        if kind == "sines":
            lo, hi = math.log(band[0]), math.log(band[1])
            # device: moved (seeded CPU draws, the same on every device, moved to ``device`` on the same line)
            self.freq = torch.exp(lo + (hi - lo) * torch.rand(m, n_sines, generator=g, dtype=dtype)).to(device)
            # device: moved
            self.phase = (2 * math.pi * torch.rand(m, n_sines, generator=g, dtype=dtype)).to(device)
            self.n_sines = n_sines
        else:
            # device: moved (seeded CPU draw)
            self.sign = torch.where(torch.rand(m, generator=g, dtype=dtype) < 0.5, -1.0, 1.0).to(dtype).to(device)

    def shape(self, t: torch.Tensor) -> torch.Tensor:
        """The unit-amplitude waveform at ``t`` (ignoring ``start``'s switch), ``(m,)``."""
        tau = t - self.start
        if self.kind == "sines":
            return torch.sin(self.freq * tau + self.phase).sum(-1) / math.sqrt(self.n_sines)
        if self.kind == "step":
            return self.sign
        return self.sign * tau

    def __call__(self, t: torch.Tensor) -> torch.Tensor:
        on = bool(t >= self.start - START_ATOL)
        z = self.amplitude * self.shape(t)
        return z if on else torch.zeros_like(z)

    def __repr__(self):
        return f"AttackSignal(kind={self.kind!r}, m={self.m}, start={self.start}, seed={self.seed})"


def attack_basis(tau: torch.Tensor, T_window: float, n_harmonics: int) -> torch.Tensor:
    """Orthonormal Fourier basis of ``L2[0, T_window]``: ``1/sqrt(T)``, ``sqrt(2/T) cos(2 pi k tau/T)``,
    ``sqrt(2/T) sin(2 pi k tau/T)``, ``k = 1..n_harmonics``. ``tau : (...)`` -> ``(..., 2 K + 1)``."""
    T = float(T_window)
    tau = tau.unsqueeze(-1)
    wt = tau * (2 * math.pi / T * torch.arange(1, n_harmonics + 1, dtype=tau.dtype, device=tau.device))
    trig = math.sqrt(2 / T) * torch.stack([torch.cos(wt), torch.sin(wt)], -1).flatten(-2)
    return torch.cat([torch.full_like(tau, 1 / math.sqrt(T)), trig], -1)


class FourierAttack:
    """``zeta(t) = C phi(t - start)``, a member of the covert attack class over ``[start, start + T_window]``.

    Parameters
    ----------
    coefficients : (*batch, N_c) tensor, ``N_c = m (2 K + 1)``, index ``i (2K+1) + l`` (input channel ``i``,
        basis function ``l`` of :func:`attack_basis`); ``int ||zeta||^2 = ||c||^2`` over the window
    m : int, number of input channels
    T_window : float, attack window length (s)
    n_harmonics : int, ``K``
    start : float, attack start ``T_a`` (s)
    """

    def __init__(self, coefficients, m: int, *, T_window: float, n_harmonics: int, start: float = 0.0):
        if not isinstance(m, int) or m < 1:
            raise AttackConfigError(f"m: expected a positive integer number of input channels, got {m!r}")
        if not (T_window > 0) or not isinstance(n_harmonics, int) or n_harmonics < 0:
            raise AttackConfigError(f"T_window > 0 and an integer n_harmonics >= 0 expected, got T_window={T_window}, "
                                    f"n_harmonics={n_harmonics!r}")
        if not math.isfinite(float(start)):
            raise AttackConfigError(f"start: expected a finite time in seconds, got {start!r}")
        c = as_tensor(coefficients, "coefficients")
        q = 2 * n_harmonics + 1
        if c.dim() < 1 or c.shape[-1] != m * q:
            raise ShapeError(f"coefficients: expected shape (*batch, {m * q}) = m (2 n_harmonics + 1), got "
                             f"{tuple(c.shape)}")
        check_finite(c, "coefficients")
        self.coefficients, self.m, self.start = c, m, float(start)
        self.T_window, self.n_harmonics = float(T_window), n_harmonics
        self._C = c.reshape(*c.shape[:-1], m, q)

    def __call__(self, t: torch.Tensor) -> torch.Tensor:
        z = (self._C @ attack_basis(t - self.start, self.T_window, self.n_harmonics).unsqueeze(-1)).squeeze(-1)
        return z if bool(t >= self.start - START_ATOL) else torch.zeros_like(z)

    def on_grid(self, t: torch.Tensor) -> torch.Tensor:
        """``zeta`` at the times ``t : (T,)`` in one call, ``(*batch, T, m)`` (as calling it time by time)."""
        z = (self._C.unsqueeze(-3) @ attack_basis(t - self.start, self.T_window, self.n_harmonics).unsqueeze(-1))
        return torch.where((t >= self.start - START_ATOL)[:, None], z.squeeze(-1), 0.0)

    def __repr__(self):
        return (f"FourierAttack(m={self.m}, T_window={self.T_window}, n_harmonics={self.n_harmonics}, "
                f"start={self.start})")
