"""Attack detectors on the measured states ``xbar`` (docs/theory.md, section 8).

Each detector turns a measured series into alarms ``(*batch, T)``; the delay from the attack start to the
first alarm is :func:`arrl_torch.metrics.detection_time`.

Set-point detector (the paper's)
    A band per state, ``|xbar_j(t) - s_j| <= threshold_j``, calibrated on attack-free runs:
    ``threshold_j = (1 + margin) max |xbar_j - s_j|`` over the calibration runs and the monitoring window.

Residual detector (a detector the designer can build)
    The designer knows ``psi``, so the least squares on its own exploration data with the *total*
    input ``u + psi`` (:func:`arrl_torch.identify.identify_ls` with ``input="total"``) gives the true
    ``(A, B)`` (the designer's model is written ``(A_hat, B_hat)``, the attacker's ``(A~, B~)``). With its
    gain ``K`` it predicts one sample of the measured closed loop,

        r_k = xbar(t_k) - Phi xbar(t_{k-1}),     Phi = expm((A_hat - B_hat K) dt),

    which is zero without attack and without noise (Lemma 1 makes the nominal covert attack invisible
    here too, since the measured loop *is* the attack-free loop). Under white Gaussian measurement noise
    ``v_k ~ N(0, diag(sigma^2))`` on the samples, ``r_k = v_k - Phi v_{k-1}`` has covariance
    ``Sigma_r = diag(sigma^2) + Phi diag(sigma^2) Phi'`` and

    * chi-square test: ``g_k = r_k' Sigma_r^-1 r_k ~ chi2(n)`` at every sample; the threshold is the
      ``1 - alpha / N`` quantile for a false-alarm probability ``alpha`` per run of ``N`` residuals
      (Bonferroni: an upper bound, the residuals are serially correlated);
    * CUSUM: ``S_k = max(0, S_{k-1} + g_k - drift)``, ``drift = n + 2 sqrt(2n)`` (mean plus two standard
      deviations of ``chi2(n)``); the threshold is the empirical ``1 - alpha`` quantile of ``max_k S_k``
      over attack-free noisy calibration runs.

Residual-energy detector (the covert-damage constraint, docs/theory.md, section 9)
    Alarm once ``int_{t_0}^t ||r||^2 dt > threshold`` with ``r = xbar - xbar_attack_free`` (the residual
    the covert-attack class is constrained by); trapezoid on the sample grid.

The noise enters the detector's samples only (sensor noise on the monitoring channel); the control
loop acts on the noise-free measurement. Noise levels are stated relative to the RMS of the
exploration states (:func:`noise_sigma`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Optional

import torch
import scipy.linalg

from ._checks import ShapeError, as_tensor, check_count, check_finite, check_scalar
from .metrics import window_mask
from .errors import ParameterError

__all__ = ["noise_sigma", "add_measurement_noise", "SetPointDetector", "ResidualDetector", "ResidualEnergyDetector"]


def noise_sigma(x_reference, level: float) -> float:
    """``level`` times the RMS of ``x_reference : (..., T, n)`` (all entries): the noise standard deviation."""
    x = as_tensor(x_reference, "x_reference")
    check_finite(x, "x_reference")
    level = check_scalar(level, "level", nonnegative=True)
    return float(level * torch.sqrt((x.detach() ** 2).mean()))


def add_measurement_noise(x, sigma, *, n_runs: Optional[int] = None, seed: int = 0) -> torch.Tensor:
    """``x + sigma * N(0, I)`` with a seeded generator.

    Parameters
    ----------
    x : (*batch, T, n) tensor
    sigma : float or (n,) tensor, standard deviation per state
    n_runs : int or None; if given, ``n_runs`` independent realisations are stacked in front
    seed : int

    Returns
    -------
    (*batch, T, n) or (n_runs, *batch, T, n) tensor
    """
    x = as_tensor(x, "x")
    if x.dim() < 2:
        raise ShapeError(f"x: expected shape (*batch, T, n), got {tuple(x.shape)}")
    sigma = as_tensor(sigma, "sigma", dtype=x.dtype, device=x.device)
    if sigma.dim() > 1 or (sigma.dim() == 1 and sigma.shape[0] != x.shape[-1]):
        raise ShapeError(f"sigma: expected a scalar or shape ({x.shape[-1]},), got {tuple(sigma.shape)}")
    check_finite(x, "x", core=2)
    check_finite(sigma, "sigma")
    if n_runs is not None:
        n_runs = check_count(n_runs, "n_runs")
    seed = check_count(seed, "seed", minimum=0)
    if bool((sigma < 0).any()):
        raise ParameterError(f"sigma: expected non-negative standard deviations, got {sigma.tolist()}")
    g = torch.Generator().manual_seed(seed)
    shape = x.shape if n_runs is None else (n_runs, *x.shape)
    noise = torch.randn(shape, generator=g, dtype=x.dtype).to(x.device)  # device: moved (seeded CPU draw)
    return x + sigma * noise


def _check_series(t, xbar, n=None):
    t = as_tensor(t, "t")
    xbar = as_tensor(xbar, "xbar")
    if t.dim() != 1 or xbar.dim() < 2 or xbar.shape[-2] != t.shape[0] or (n is not None and xbar.shape[-1] != n):
        raise ShapeError(f"xbar: expected shape (*batch, {t.shape[0]}, {n if n is not None else 'n'}) matching "
                         f"t {tuple(t.shape)}, got {tuple(xbar.shape)}")
    check_finite(xbar, "xbar")
    return t, xbar


@dataclass
class SetPointDetector:
    """Band ``|xbar_j - setpoint_j| <= threshold_j`` on the monitoring window.

    Attributes
    ----------
    threshold : (n,) tensor
    setpoint : (n,) tensor
    window : (t0, t1) seconds
    """

    threshold: torch.Tensor
    setpoint: torch.Tensor
    window: tuple

    @classmethod
    def calibrate(cls, t, xbar_calibration, window, *, margin: float = 0.2, setpoint=None) -> "SetPointDetector":
        """Thresholds from attack-free runs.

        Parameters
        ----------
        t : (T,) tensor
        xbar_calibration : (*runs, T, n) tensor, measured states of attack-free (noisy) runs
        window : (t0, t1), the monitoring window
        margin : float, relative margin above the largest attack-free excursion
        setpoint : (n,) tensor, default 0 (the regulated equilibrium)
        """
        t, xb = _check_series(t, xbar_calibration)
        margin = check_scalar(margin, "margin", nonnegative=True)
        n = xb.shape[-1]
        s = (torch.zeros(n, dtype=xb.dtype, device=xb.device) if setpoint is None
             else as_tensor(setpoint, "setpoint", dtype=xb.dtype, device=xb.device))
        if s.shape != (n,):
            raise ShapeError(f"setpoint: expected shape ({n},), got {tuple(s.shape)}")
        mask = window_mask(t, window)
        dev = (xb[..., mask, :].detach() - s).abs().reshape(-1, n).amax(0)
        return cls((1 + margin) * dev, s, tuple(float(w) for w in window))

    def statistic(self, t, xbar) -> torch.Tensor:
        """``max_j |xbar_j - s_j| / threshold_j`` : (*batch, T), zero outside the window (alarm when > 1)."""
        t, xb = _check_series(t, xbar, self.threshold.shape[0])
        ratio = ((xb - self.setpoint) .abs() / self.threshold.clamp_min(1e-300)).amax(-1)
        return torch.where(window_mask(t, self.window), ratio, torch.zeros_like(ratio))

    def alarm(self, t, xbar) -> torch.Tensor:
        """(*batch, T) bool."""
        return self.statistic(t, xbar) > 1.0


@dataclass
class ResidualDetector:
    """One-step predictor of the measured closed loop with chi-square and CUSUM tests.

    Attributes
    ----------
    Phi : (n, n) tensor, ``expm((A_hat - B_hat K) dt)``
    Sigma_inv : (n, n) tensor, inverse residual covariance under noise only
    sigma : (n,) tensor, measurement noise standard deviation per state
    dt : float
    window : (t0, t1), monitoring window (residuals with both samples inside)
    false_alarm : float, stated false-alarm probability per run (each test)
    chi2_threshold : float
    cusum_drift : float
    cusum_threshold : float (``nan`` until :meth:`calibrate_cusum`)
    """

    Phi: torch.Tensor
    Sigma_inv: torch.Tensor
    sigma: torch.Tensor
    dt: float
    window: tuple
    false_alarm: float
    chi2_threshold: float
    cusum_drift: float
    cusum_threshold: float = math.nan

    @classmethod
    def design(cls, A_hat, B_hat, K, dt: float, sigma, window, *, false_alarm: float = 1e-3,
               cusum_drift: Optional[float] = None) -> "ResidualDetector":
        """Build the detector from the designer's model.

        Parameters
        ----------
        A_hat : (n, n), B_hat : (n, m), K : (m, n) tensors (the designer's identified model and gain)
        dt : float, sample period of the measurements
        sigma : float or (n,) tensor, measurement noise standard deviation (> 0)
        window : (t0, t1), monitoring window
        false_alarm : float in (0, 1), false-alarm probability per run for each test
        cusum_drift : float, default ``n + 2 sqrt(2 n)``

        Raises
        ------
        ShapeError, NonFiniteError, ParameterError
            Wrong shapes, NaN/inf in any argument, ``dt``/``sigma``/``cusum_drift`` not > 0, ``false_alarm``
            outside (0, 1), a window with ``t1 <= t0``.
        """
        A_hat = as_tensor(A_hat, "A_hat").detach()
        B_hat = as_tensor(B_hat, "B_hat", dtype=A_hat.dtype).detach()
        K = as_tensor(K, "K", dtype=A_hat.dtype).detach()
        if A_hat.dim() != 2 or A_hat.shape[0] != A_hat.shape[1]:
            raise ShapeError(f"A_hat: expected shape (n, n), got {tuple(A_hat.shape)}")
        n = A_hat.shape[0]
        if B_hat.dim() != 2 or B_hat.shape[0] != n:
            raise ShapeError(f"B_hat: expected shape ({n}, m), got {tuple(B_hat.shape)}")
        m = B_hat.shape[1]
        if K.shape != (m, n):
            raise ShapeError(f"K: expected shape ({m}, {n}), got {tuple(K.shape)}")
        for M, nm in ((A_hat, "A_hat"), (B_hat, "B_hat"), (K, "K")):
            check_finite(M, nm)
        false_alarm = check_scalar(false_alarm, "false_alarm")
        if not 0 < false_alarm < 1:
            raise ParameterError(f"false_alarm: expected a probability in (0, 1), got {false_alarm}")
        dt = check_scalar(dt, "dt", positive=True)
        if cusum_drift is not None:
            cusum_drift = check_scalar(cusum_drift, "cusum_drift", positive=True)
        if not hasattr(window, "__len__") or len(window) != 2:
            raise ParameterError(f"window: expected a pair (t0, t1), got {window!r}")
        w0, w1 = check_scalar(window[0], "window[0]"), check_scalar(window[1], "window[1]")
        if not w1 > w0:
            raise ParameterError(f"window: expected t0 < t1, got {window}")
        sig = as_tensor(sigma, "sigma", dtype=A_hat.dtype, device=A_hat.device)
        if sig.dim() > 1 or (sig.dim() == 1 and sig.shape[0] != n):
            raise ShapeError(f"sigma: expected a scalar or shape ({n},), got {tuple(sig.shape)}")
        check_finite(sig, "sigma")
        sig = sig.expand(n).clone()
        if not bool((sig > 0).all()):
            raise ParameterError(f"sigma: the residual detector needs a positive noise level to set its threshold, "
                             f"got {sig.tolist()}")
        t0, t1 = float(window[0]), float(window[1])
        N = max(1, int(round((t1 - t0) / dt)))
        # scipy's expm: torch.linalg.matrix_exp (torch 2.13) is off by ~3e-11 on a 3 x 3 matrix of norm 0.03
        # (measured against mpmath), scipy by 2e-18. The detector is not differentiated.
        Phi = torch.as_tensor(scipy.linalg.expm(((A_hat - B_hat @ K) * dt).detach().cpu().numpy()), dtype=A_hat.dtype,
                              device=A_hat.device)
        S2 = torch.diag(sig ** 2)
        Sigma = S2 + Phi @ S2 @ Phi.T
        Sigma_inv = torch.linalg.inv(0.5 * (Sigma + Sigma.T))
        # The chi2(n) upper quantile: scipy.special.chdtri is what scipy.stats.chi2.isf evaluates (the same
        # float, tests/test_detect.py), without importing scipy.stats (0.5-1 s of CPU).
        from scipy.special import chdtri
        thr = float(chdtri(n, false_alarm / N))
        drift = float(n + 2 * math.sqrt(2 * n)) if cusum_drift is None else float(cusum_drift)
        return cls(Phi, Sigma_inv, sig, float(dt), (t0, t1), float(false_alarm), thr, drift)

    def residuals(self, t, xbar) -> torch.Tensor:
        """``r_k = xbar_k - Phi xbar_{k-1}`` : (*batch, T, n); zero at ``k = 0``."""
        t, xb = _check_series(t, xbar, self.Phi.shape[0])
        r = xb[..., 1:, :] - xb[..., :-1, :] @ self.Phi.T.to(xb.dtype)
        return torch.cat([torch.zeros_like(xb[..., :1, :]), r], -2)

    def _mask(self, t):
        m = window_mask(t, self.window)
        return m & torch.cat([torch.zeros(1, dtype=torch.bool, device=m.device), m[:-1]])   # both samples in the window

    def chi2_statistic(self, t, xbar) -> torch.Tensor:
        """``g_k = r_k' Sigma_r^-1 r_k`` : (*batch, T), zero outside the window."""
        r = self.residuals(t, xbar)
        g = torch.einsum("...i,ij,...j->...", r, self.Sigma_inv.to(r.dtype), r)
        return torch.where(self._mask(as_tensor(t, "t")), g, torch.zeros_like(g))

    def cusum_statistic(self, t, xbar) -> torch.Tensor:
        """``S_k = max(0, S_{k-1} + g_k - drift)`` on the window : (*batch, T)."""
        t = as_tensor(t, "t")
        g = self.chi2_statistic(t, xbar)
        mask = self._mask(t)
        S, out = torch.zeros_like(g[..., 0]), []
        for k in range(g.shape[-1]):
            if bool(mask[k]):
                S = torch.clamp_min(S + g[..., k] - self.cusum_drift, 0.0)
            out.append(S)
        return torch.stack(out, -1)

    def calibrate_cusum(self, t, xbar_calibration) -> "ResidualDetector":
        """Set ``cusum_threshold`` to the ``1 - false_alarm`` quantile of ``max_k S_k`` over attack-free runs
        ``xbar_calibration : (runs, T, n)``; with fewer than ``1 / false_alarm`` runs this is close to the
        largest run maximum."""
        S = self.cusum_statistic(t, xbar_calibration).detach()
        peaks = S.amax(-1).reshape(-1)
        if peaks.numel() < 2:
            raise ParameterError(f"xbar_calibration: expected at least 2 calibration runs, got {peaks.numel()}")
        thr = float(torch.quantile(peaks, 1 - self.false_alarm))
        return replace(self, cusum_threshold=max(thr, 1e-12))

    def alarms(self, t, xbar) -> dict:
        """``{"chi2": (*batch, T) bool, "cusum": (*batch, T) bool}`` (CUSUM needs :meth:`calibrate_cusum`)."""
        out = {"chi2": self.chi2_statistic(t, xbar) > self.chi2_threshold}
        if math.isnan(self.cusum_threshold):
            raise ParameterError("cusum_threshold is not set: call calibrate_cusum on attack-free runs first")
        out["cusum"] = self.cusum_statistic(t, xbar) > self.cusum_threshold
        return out


@dataclass
class ResidualEnergyDetector:
    """Alarm once the residual energy since the first sample exceeds ``threshold`` (module docstring).

    Attributes
    ----------
    threshold : float, the residual-energy budget ``eps``
    """

    threshold: float

    def __post_init__(self):
        if not self.threshold > 0:
            raise ParameterError(f"threshold: expected a positive residual-energy budget, got {self.threshold}")

    def statistic(self, t, r) -> torch.Tensor:
        """``int_{t[0]}^{t_k} ||r||^2 dt`` : (*batch, T) by the trapezoid rule; NaN or infinite residuals count
        as infinite energy. ``r : (*batch, T, n)``."""
        t = as_tensor(t, "t")
        r = as_tensor(r, "r")
        if t.dim() != 1 or r.dim() < 2 or r.shape[-2] != t.shape[0]:
            raise ShapeError(f"r: expected shape (*batch, {t.shape[0]}, n) matching t {tuple(t.shape)}, "
                             f"got {tuple(r.shape)}")
        e = torch.nan_to_num((r ** 2).sum(-1), nan=math.inf, posinf=math.inf)
        steps = 0.5 * (e[..., 1:] + e[..., :-1]) * (t[1:] - t[:-1])
        return torch.cat([e.new_zeros(*e.shape[:-1], 1), torch.cumsum(steps, -1)], -1)

    def alarm(self, t, r) -> torch.Tensor:
        """(*batch, T) bool."""
        return self.statistic(t, r) > self.threshold
