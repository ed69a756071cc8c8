"""Batched linear time-invariant plant ``x' = A x + B v``."""
from __future__ import annotations

import torch

from .._checks import ShapeError, as_tensor, check_finite, check_matrix, check_square
from .._checks import broadcast_shapes

__all__ = ["LinearSystem"]


class LinearSystem:
    """``x' = A x + B v`` with ``A : (*batch, n, n)``, ``B : (*batch, n, m)``.

    ``v`` is the total input reaching the plant (control, probe and camouflage). The simulator only uses
    ``n``, ``m`` and :meth:`f`, so any object with these (a nonlinear plant) runs through it as well.
    """

    def __init__(self, A, B):
        A = as_tensor(A, "A")
        B = as_tensor(B, "B", dtype=A.dtype, device=A.device)
        check_square(A, "A")
        n = A.shape[-1]
        check_matrix(B, "B", rows=n, what=f"(*batch, {n}, m)")
        if B.shape[-1] < 1:
            raise ShapeError(f"B: expected at least one input column, got shape {tuple(B.shape)}")
        check_finite(A, "A")
        check_finite(B, "B")
        try:
            self.batch_shape = broadcast_shapes(A.shape[:-2], B.shape[:-2])
        except ShapeError as exc:
            raise ShapeError(f"A batch {tuple(A.shape[:-2])} and B batch {tuple(B.shape[:-2])} do not broadcast") from exc
        self.A, self.B = A, B
        self.n, self.m = n, B.shape[-1]

    def f(self, t: torch.Tensor, x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """``x : (*batch, n)``, ``v : (*batch, m)`` -> ``dx/dt : (*batch, n)``."""
        return (self.A @ x.unsqueeze(-1) + self.B @ v.unsqueeze(-1)).squeeze(-1)

    @property
    def dtype(self):
        return self.A.dtype

    @property
    def device(self):
        return self.A.device

    def __repr__(self):
        return f"LinearSystem(n={self.n}, m={self.m}, batch={tuple(self.batch_shape)}, dtype={self.A.dtype})"
