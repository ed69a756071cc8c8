"""The studies' independent LQR references: python-control's ``lqr`` / ``dlqr``, or (``--quick``) the SciPy
Riccati solvers python-control calls, without importing python-control.

Without slycot (as installed here) ``control.lqr`` solves the CARE with ``scipy.linalg.solve_continuous_are``
and returns ``numpy.linalg.solve(R, B' X)``; ``control.dlqr`` solves the DARE with
``scipy.linalg.solve_discrete_are`` and returns ``scipy.linalg.solve(B' X B + R, B' X A)``.
:func:`lqr_gain` and :func:`dlqr_gain` compute the same with ``scipy=True`` (bit for bit: checked against
python-control in tests/test_kundur_experiment.py), sparing a ``--quick`` run the import of python-control
(1-2 s of CPU). Both are independent of arrl_torch, whose LQR solver (``arrl_torch.lqr``) the studies test
against them. The full runs of the paper's studies call python-control (``scipy=False``); the noise study and the
random-plant study use the SciPy route in every run.
"""
from __future__ import annotations

import numpy as np

__all__ = ["lqr_gain", "dlqr_gain", "reference_name"]


def _arrays(*Ms):
    """Each matrix (ndarray or CPU tensor) as a 2-D float64 ndarray, as python-control converts its inputs."""
    return [np.array(M.detach().cpu().numpy() if hasattr(M, "detach") else M, ndmin=2, dtype=float) for M in Ms]


def lqr_gain(A, B, Q, R, *, scipy: bool = False) -> np.ndarray:
    """The continuous-time LQR gain ``K (m, n)`` of ``A (n, n)``, ``B (n, m)``, ``Q (n, n)``, ``R (m, m)``:
    ``control.lqr(A, B, Q, R)[0]``, or its SciPy route with ``scipy=True``."""
    A, B, Q, R = _arrays(A, B, Q, R)
    if not scipy:
        import control
        return np.asarray(control.lqr(A, B, Q, R)[0])
    import scipy.linalg as sla                # (not "import scipy.linalg": that would rebind the flag's name)
    X = sla.solve_continuous_are(A, B, Q, R)
    return np.linalg.solve(R, B.T @ X)


def dlqr_gain(A, B, Q, R, *, scipy: bool = False) -> np.ndarray:
    """The discrete-time LQR gain ``K (m, n)``: ``control.dlqr(A, B, Q, R)[0]``, or its SciPy route with
    ``scipy=True``."""
    A, B, Q, R = _arrays(A, B, Q, R)
    if not scipy:
        import control
        return np.asarray(control.dlqr(A, B, Q, R)[0])
    import scipy.linalg as sla
    X = sla.solve_discrete_are(A, B, Q, R)
    return sla.solve(B.T @ X @ B + R, B.T @ X @ A)


def reference_name(scipy: bool) -> str:
    """How the report names the reference gain."""
    return "scipy.linalg.solve_continuous_are (control.lqr's route)" if scipy else "control.lqr"
