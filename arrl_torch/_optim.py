"""Adam, as the package's optimisers use it, without ``torch.optim``.

Constructing a ``torch.optim.Adam`` imports ``torch._dynamo`` (about 1.5 s of CPU in every fresh process: each
study, each sweep worker), although the design loops, the learning attacker and the attack trainer use nothing
of it. :class:`Adam` does the same arithmetic as ``torch.optim.Adam`` with ``weight_decay=0``,
``amsgrad=False``, ``maximize=False`` and the per-tensor update that torch uses for tensors on the CPU, in the same
order of operations, so its iterates are bit for bit those of ``torch.optim.Adam`` there
(tests/test_optim.py). On an accelerator torch's default is its multi-tensor update, whose rounding may differ
in the last bit; the mathematics is the same (Kingma and Ba, with bias corrections):

    m <- beta1 m + (1 - beta1) g,   v <- beta2 v + (1 - beta2) g^2,
    p <- p - (lr / (1 - beta1^k)) m / (sqrt(v) / sqrt(1 - beta2^k) + eps).
"""
from __future__ import annotations

from typing import Iterable, Tuple

import torch

from .errors import ParameterError

__all__ = ["Adam"]


class Adam:
    """Adam on ``params`` (tensors with ``requires_grad``), with ``zero_grad()`` and ``step()`` as in
    ``torch.optim``. A parameter whose ``.grad`` is ``None`` at a step is left as it is (and its step count
    does not advance), as torch does."""

    def __init__(self, params: Iterable[torch.Tensor], lr: float = 1e-3, betas: Tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8):
        self.params = list(params)
        if not self.params:
            raise ParameterError("Adam: params is empty; expected at least one tensor")
        lr, eps = float(lr), float(eps)
        b1, b2 = (float(b) for b in betas)
        if not lr >= 0.0:
            raise ParameterError(f"Adam: lr = {lr}; expected lr >= 0")
        if not (0.0 <= b1 < 1.0 and 0.0 <= b2 < 1.0):
            raise ParameterError(f"Adam: betas = {betas}; expected both in [0, 1)")
        if not eps >= 0.0:
            raise ParameterError(f"Adam: eps = {eps}; expected eps >= 0")
        self.lr, self.beta1, self.beta2, self.eps = lr, b1, b2, eps
        self._steps = [0] * len(self.params)
        self._m = [None] * len(self.params)
        self._v = [None] * len(self.params)

    def zero_grad(self) -> None:
        """Every parameter's gradient set to ``None``."""
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        """One Adam step on every parameter that has a gradient."""
        b1, b2 = self.beta1, self.beta2
        for i, p in enumerate(self.params):
            g = p.grad
            if g is None:
                continue
            if self._m[i] is None:
                self._m[i] = torch.zeros_like(p, memory_format=torch.preserve_format)
                self._v[i] = torch.zeros_like(p, memory_format=torch.preserve_format)
            self._steps[i] += 1
            k = float(self._steps[i])
            m, v = self._m[i], self._v[i]
            m.lerp_(g, 1 - b1)
            v.mul_(b2).addcmul_(g, g, value=1 - b2)
            step_size = self.lr / (1 - b1 ** k)
            denom = (v.sqrt() / (1 - b2 ** k) ** 0.5).add_(self.eps)
            p.addcdiv_(m, denom, value=-step_size)
