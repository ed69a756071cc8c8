"""Exploration probes ``u0(t) -> (*batch, m)``: callables of a 0-dim tensor ``t``, differentiable in
their parameters."""
from __future__ import annotations

import math

import torch

from .._checks import ShapeError, as_tensor, check_finite
from ..errors import ParameterError
from .._checks import broadcast_shapes

__all__ = ["SumOfSines"]


class SumOfSines:
    """Sum-of-sinusoids probe ``u0_j(t) = sum_k a_jk sin(w_jk t + phi_jk)``.

    Parameters
    ----------
    amplitude : (*batch, m, k) tensor
    freq : (*batch, m, k) tensor, rad/s
    phase : (*batch, m, k) tensor, rad

    The three broadcast together; any of them may require grad.
    """

    def __init__(self, amplitude, freq, phase):
        self.amplitude = as_tensor(amplitude, "amplitude")
        self.freq = as_tensor(freq, "freq", dtype=self.amplitude.dtype, device=self.amplitude.device)
        self.phase = as_tensor(phase, "phase", dtype=self.amplitude.dtype, device=self.amplitude.device)
        for x, nm in ((self.amplitude, "amplitude"), (self.freq, "freq"), (self.phase, "phase")):
            if x.dim() < 2:
                raise ShapeError(f"{nm}: expected shape (*batch, m, k), got {tuple(x.shape)}")
            check_finite(x, nm)
        try:
            shape = broadcast_shapes(self.amplitude.shape, self.freq.shape, self.phase.shape)
        except ShapeError as exc:
            raise ShapeError(f"amplitude {tuple(self.amplitude.shape)}, freq {tuple(self.freq.shape)} and phase "
                             f"{tuple(self.phase.shape)} do not broadcast") from exc
        self.batch_shape, self.m, self.k = shape[:-2], shape[-2], shape[-1]

    @classmethod
    def random(cls, m: int, *, n_sines: int = 20, band: tuple[float, float] = (1.0, 100.0),
               amplitude: float = 1.0, seed: int = 0, batch_shape: tuple = (), dtype=torch.float64,
               device=None) -> "SumOfSines":
        """Seeded probe: ``n_sines`` frequencies per channel drawn log-uniformly in ``band`` (rad/s),
        uniform phases; each channel's sine amplitudes are ``amplitude / sqrt(n_sines)`` so the channel's
        RMS is ``amplitude / sqrt(2)`` whatever the number of sines."""
        if not (0 < band[0] < band[1]):
            raise ParameterError(f"band: expected 0 < low < high (rad/s), got {band}")
        if n_sines < 1 or m < 1:
            raise ParameterError(f"m and n_sines must be >= 1, got m={m}, n_sines={n_sines}")
        g = torch.Generator().manual_seed(seed)
        shape = (*batch_shape, m, n_sines)
        lo, hi = math.log(band[0]), math.log(band[1])
        # device: moved (seeded CPU draws, the same on every device, moved to ``device`` in the return)
        freq = torch.exp(lo + (hi - lo) * torch.rand(shape, generator=g, dtype=dtype))  # device: moved below
        phase = 2 * math.pi * torch.rand(shape, generator=g, dtype=dtype)  # device: moved below
        amp = torch.full(shape, amplitude / math.sqrt(n_sines), dtype=dtype, device=device)
        return cls(amp, freq.to(device), phase.to(device))

    def __call__(self, t: torch.Tensor) -> torch.Tensor:
        """``t`` : 0-dim tensor -> ``(*batch, m)``."""
        return (self.amplitude * torch.sin(self.freq * t + self.phase)).sum(-1)
