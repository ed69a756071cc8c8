"""A noise-robust estimator for data-driven policy iteration: cumulative (integral-form) regression.

Derivation: docs/theory.md, section 10.

Why plain least squares fails under measurement noise
----------------------------------------------------
Policy iteration solves, every iteration, the least-squares problem of the interval identity
(:mod:`arrl_torch.learn`), whose regressor holds the end-point differences
``dxx_i = q(y(t_i + T)) - q(y(t_i))`` (``q(x)`` the products ``x_a x_b``, ``a <= b``) of the *measured*
samples ``y = x + e``. For short intervals ``dxx_i`` is a small difference of large numbers, the noise sits
in the regressor (an errors-in-variables problem: attenuation bias), and consecutive rows share an end
point, so the row noise is a first difference of white noise (an MA(1) process with a unit root).

The estimator
-------------
Instead, the noisy end-point term is regressed out once, with the noise where ordinary least squares
handles it (in the dependent variable), and policy iteration then runs on the fitted values:

1. Product rule (no model): ``d/dt q(x) = Gamma' [x (x) x ; x (x) v]`` for a constant matrix ``Gamma``
   (``ẋ`` is linear in ``x`` and the total input ``v``). Integrated from the *start* of the exploration,
   ``q(y_j) = c + b t_j + Gamma' C_j + eta_j`` with the cumulative measured integrals
   ``C_j = int_0^{t_j} [x (x) x ; x (x) v]``, ``eta_j = q(y_j) - q(x_j)`` and intercept ``c = q(x_0)``.
2. This is generalised least squares for the differenced model: summing the MA(1) row noise of the
   consecutive intervals whitens it (Aitken, "On least squares and linear combination of observations",
   Proc. R. Soc. Edinburgh 55, 1935), i.e. all intervals ``[t_0, t_j]`` overlap at the start and are weighted
   so that each sample counts once: the integral-equation approach to continuous-time identification from
   sampled data (P. C. Young, "Parameter estimation for continuous-time models - a survey", Automatica 17(1),
   1981; H. Garnier, M. Mensler and A. Richard, "Continuous-time model identification from sampled data:
   implementation issues and performance evaluation", Int. J. Control 76(13), 2003).
3. The term ``b t_j`` absorbs the mean of ``e e'`` accumulated in the measured ``int x x'`` (``Sigma t``)
   and, under process noise, the Ito/Stratonovich drift ``tr(P G W G') t`` of the identity; both are
   constant-rate biases otherwise (bias compensation, e.g. W. X. Zheng, "Least-squares identification of a
   class of multivariable systems with correlated disturbances", J. Franklin Inst. 336, 1999, for the idea
   of estimating the noise-induced bias term along with the parameters).
4. ``structure="product_rule"`` imposes the zeros that the product rule alone implies: ``d/dt (x_a x_b) =
   ẋ_a x_b + x_a ẋ_b`` only involves products that contain ``x_a`` or ``x_b``. No model parameter is used
   (the nonzero coefficients stay free, ``Gamma`` is not tied to an ``(A, B)``), but each column has about
   ``2(n + m)`` instead of ``n(n+1)/2 + nm`` unknowns; ``structure="full"`` leaves ``Gamma`` dense.
5. Policy iteration (:func:`~arrl_torch.learn.learn`, any algorithm) then runs on interval data whose
   ``dxx`` is replaced by the fitted ``[Ixx Ixv] Gamma``: the identity holds exactly on these rows, so the
   learned ``K`` does not depend on the interval length, and on noise-free data the fitted ``dxx`` equals the
   true one (the exact noise-free answer is reproduced).

Measured on the consensus case (``experiments/noise_study.py``, 50 draws, 10 s at 1 kHz): at 1e-3 relative
measurement noise the median relative ``K`` error is 2.0e-3 (Algorithm 1; 1.4e-3 ARRL) against 0.21-0.46
for plain least squares at any interval length; at 1e-2 it is 2.0e-2.

Process noise is a different matter: its equation error ``2 int x'P G dw`` is independent across disjoint
intervals, so plain least squares on consecutive intervals is already the right (GLS) form, while in the
cumulative form the error is a random walk. With ``W = 1e-4 I`` on the consensus case the estimator is
worse than plain least squares (median 3.8 against 1.2; better, 2.1e-3 against 6.6e-3, at ``W = 1e-8 I``).
Use it for measurement noise.

What it is not: a maximum-likelihood estimator (the residual ``eta_j ~ 2 x_j e_j'`` is heteroscedastic and
the small noise in the measured integrals is ignored, a second-order errors-in-variables effect), nor an
identification of ``(A, B)`` (tying ``Gamma`` to ``(A, B)`` would be; it would be more efficient still).
"""
from __future__ import annotations

from dataclasses import replace
from typing import Optional

import torch

from ._checks import ShapeError
from .data import IntervalData, interval_data
from .learn import LearnResult, learn
from .linalg import sym_pairs, sym_quad
from .simulate import Trajectory
from .errors import ParameterError
from ._checks import broadcast_shapes

__all__ = ["STRUCTURES", "product_rule_mask", "integral_regression", "denoise", "learn_robust"]

STRUCTURES = ("product_rule", "full")


def product_rule_mask(n: int, m: int, *, device=None) -> torch.Tensor:
    """Which entries of ``Gamma`` the product rule allows to be nonzero.

    Returns
    -------
    (n(n+1)/2 + nm, n(n+1)/2) bool tensor: rows are the regressors (``x_c x_d``, ``c <= d``, then ``x_i v_e``
    in ``Ixu.flatten`` order ``i * m + e``), columns the outputs ``x_a x_b``. Entry true when the regressor
    contains ``x_a`` or ``x_b``.
    """
    a, b = sym_pairs(n, device)
    ra = torch.cat([a, torch.arange(n, device=device).repeat_interleave(m)])      # first state index of regressor
    rb = torch.cat([b, torch.full((n * m,), -1, device=device)])                  # second state (-1: an input)
    hit = lambda r: (r.unsqueeze(1) == a.unsqueeze(0)) | (r.unsqueeze(1) == b.unsqueeze(0))
    return hit(ra) | hit(rb)


def _cholqr2_r(M: torch.Tensor) -> torch.Tensor:
    """Triangular factor of a tall ``M : (*b, N, k)`` by CholeskyQR2 (Yamamoto et al., ETNA 44, 2015):
    two Gram/Cholesky passes, as accurate as Householder QR while ``cond(M) < ~1e7``, and BLAS-3 fast.
    Falls back to Householder QR where the Gram matrix is not numerically positive definite."""
    R1, info = torch.linalg.cholesky_ex(M.transpose(-1, -2) @ M, upper=True)
    if bool((info != 0).any()):
        return torch.linalg.qr(M, mode="r")[1]
    M1 = torch.linalg.solve_triangular(R1, M, upper=True, left=False)
    R2, info = torch.linalg.cholesky_ex(M1.transpose(-1, -2) @ M1, upper=True)
    if bool((info != 0).any()):
        return torch.linalg.qr(M, mode="r")[1]
    return R2 @ R1


def integral_regression(traj: Trajectory, *, structure: str = "product_rule", drift: bool = True,
                        total_input: bool = True) -> torch.Tensor:
    """Estimate ``Gamma`` of ``d/dt q(x) = Gamma' [x (x) x ; x (x) v]`` from measured samples.

    Parameters
    ----------
    traj : Trajectory (typically from :func:`arrl_torch.noise.measure`), batch ``(*b,)``, ``S + 1`` samples
    structure : ``"product_rule"`` (structural zeros, recommended) or ``"full"`` (dense ``Gamma``)
    drift : bool, include the ``b t`` term (absorbs the ``Sigma t`` bias of measured ``int x x'`` and the
        process-noise drift)
    total_input : bool, regress on ``v = u + psi`` (the learner's total-input record) when the trajectory
        carries a camouflage record

    Returns
    -------
    Gamma : (*b, n(n+1)/2 + nm, n(n+1)/2) tensor
    """
    if structure not in STRUCTURES:
        raise ParameterError(f"structure: expected one of {STRUCTURES}, got {structure!r}")
    if traj.Ixx is None:
        raise ParameterError("traj: has no interval integrals; simulate with integrals=True")
    n, m = traj.n, traj.m
    p = n * (n + 1) // 2
    q = p + n * m
    S1 = traj.x.shape[-2]
    use_psi = total_input and traj.Ixpsi is not None
    batch = broadcast_shapes(traj.Ixx.shape[:-2], traj.Ixu.shape[:-3], traj.x.shape[:-2],
                             *((traj.Ixpsi.shape[:-3],) if use_psi else ()))
    ne = 2 if drift else 1
    if S1 < q + ne:
        raise ShapeError(f"traj: {S1} samples cannot determine {q + ne} coefficients per "
                         f"output; record more samples")
    # One QR of the scaled [E C z] (E = [1, t], C the cumulative integrals, z = q(x)): every column's
    # sub-problem min ||[E C_S] g - z_col|| has the same solution as the tiny problem on the triangular factor
    # (X_S = Q R[:, S] exactly). [E C z] is formed in one buffer, column block by column block (the cumulative
    # sums and the scaling in place): the only large allocation besides the factorisation's.
    k = ne + q
    M = traj.x.new_empty(*batch, S1, k + p)
    M[..., 0] = 1.0
    if drift:
        M[..., 1] = (traj.t - traj.t[0]).to(M)
    C = M[..., ne:k]
    C[..., 0, :] = 0.0
    C[..., 1:, :p] = traj.Ixx
    Cv = C[..., 1:, p:].unflatten(-1, (n, m))
    Cv.copy_(traj.Ixu)                     # (broadcasting writes: the inputs' batches may be smaller than M's)
    if use_psi:
        Cv.add_(traj.Ixpsi)
    C[..., 1:, :].cumsum_(-2)
    X = M[..., :k]
    sc = torch.maximum(X.amax(-2, keepdim=True), X.amin(-2, keepdim=True).neg()).clamp_min(1e-300)  # max |X|
    X.div_(sc)
    M[..., k:k + p] = sym_quad(traj.x)                                              # z = q(x)
    Rall = _cholqr2_r(M)
    RX, Rz = Rall[..., :k, :k], Rall[..., :k, k:]
    scale = sc.squeeze(-2)                                                          # (*b, k)
    if structure == "full":
        G = torch.linalg.solve_triangular(RX, Rz, upper=True) / scale.unsqueeze(-1)
        return G[..., ne:, :]
    mask = product_rule_mask(n, m, device=C.device)
    Gamma = C.new_zeros(*batch, p + n * m, p)
    for col in range(p):
        idx = torch.cat([torch.arange(ne, device=C.device), ne + torch.nonzero(mask[:, col]).squeeze(-1)])
        # driver "gels" (Householder QR): CPU's default "gelsy" is not bit-reproducible from call to call.
        g = torch.linalg.lstsq(RX[..., :, idx], Rz[..., :, col:col + 1], driver="gels").solution[..., 0] \
            / scale[..., idx]
        Gamma[..., idx[ne:] - ne, col] = g[..., ne:]
    return Gamma


def denoise(traj: Trajectory, *, samples_per_interval: int = 1, skip: int = 0, structure: str = "product_rule",
            drift: bool = True, Gamma: Optional[torch.Tensor] = None) -> IntervalData:
    """Interval data with the noisy end-point term ``dxx`` replaced by its fit ``[Ixx Ixv] Gamma``.

    Parameters
    ----------
    traj : Trajectory of measured samples
    samples_per_interval, skip : as in :func:`~arrl_torch.data.interval_data`
    structure, drift : as in :func:`integral_regression`
    Gamma : (*b, p + nm, p) tensor, optional, a precomputed :func:`integral_regression`

    Returns
    -------
    IntervalData (the integrals are the measured ones; ``dxx`` is fitted, ``dx`` stays measured)
    """
    if Gamma is None:
        Gamma = integral_regression(traj, structure=structure, drift=drift)
    data = interval_data(traj, samples_per_interval=samples_per_interval, skip=skip)
    n, m, p = data.n, data.m, data.n * (data.n + 1) // 2
    if Gamma.shape[-2:] != (p + n * m, p):
        raise ShapeError(f"Gamma: expected shape (*batch, {p + n * m}, {p}), got {tuple(Gamma.shape)}")
    Ixv = data.total_input().Ixu
    X = torch.cat([data.Ixx, Ixv.flatten(-2)], -1)
    return replace(data, dxx=X @ Gamma)


def learn_robust(traj: Trajectory, Q, R, K0=None, *, samples_per_interval: int = 10, skip: int = 0,
                 algorithm: str = "reduced", structure: str = "product_rule", drift: bool = True,
                 **learn_kwargs) -> LearnResult:
    """Data-driven policy iteration on the cumulative-regression data (see the module docstring).

    Parameters
    ----------
    traj : Trajectory of measured samples, batch ``(*b,)`` (e.g. Monte Carlo draws)
    Q, R, K0, algorithm, learn_kwargs : as in :func:`~arrl_torch.learn.learn`
    samples_per_interval, skip : interval grouping for the policy-iteration rows
    structure, drift : as in :func:`integral_regression`

    Returns
    -------
    LearnResult
    """
    data = denoise(traj, samples_per_interval=samples_per_interval, skip=skip, structure=structure, drift=drift)
    if K0 is not None and isinstance(K0, torch.Tensor) and K0.dim() == 2 and len(data.batch_shape):
        K0 = K0.expand(*data.batch_shape, *K0.shape)
    return learn(data, Q, R, K0, algorithm=algorithm, **learn_kwargs)
