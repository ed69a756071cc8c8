"""Defences against covert and replay attacks behind one interface: what the defender adds during
exploration and operation, what it keeps secret, and the detector it enables (docs/theory.md, section 13).

Every defence has

* ``camouflage`` : the exploration's camouflage ``F(t)`` (ARRL) or None, with its ISS bound ``gamma``;
* :meth:`Defence.draw` : the secret of one Monte Carlo batch of operation runs (a watermark sequence, an
  auxiliary system; nothing for the passive defences), drawn from a seeded generator;
* :meth:`Defence.detector` : the detector the secret enables, built from the defender's own model
  ``(Ad, Bd)`` (the designer's identification with the total input, ZOH-discretised) and the sensor noise.

The operation phase itself is :func:`~arrl_torch.operation.simulate_operation`; a detector maps its
:class:`~arrl_torch.operation.OperationRecord` and the secret to statistic traces ``(runs, T + 1)``, one per
test, which :func:`threshold_at` calibrates to a false-alarm rate on attack-free runs.

Defences
--------
``NoDefence``
    The passive residual test of the learned loop: windowed chi-square on the one-step prediction error
    ``r_k = ybar_k - Ad ybar_{k-1} - Bd u_{k-1}`` (Mo & Sinopoli, Allerton 2009, with window ``W``:
    ``g_k = sum_{i=k-W+1}^{k} r_i' Sigma^-1 r_i``, ``Sigma = sigma^2 (I + Ad Ad')`` under sensor noise only).
``CamouflageDefence``
    ARRL: the camouflage ``psi = F(t) x`` during exploration only (the paper's or a designed ``F``;
    docs/theory.md, sections 7 and 9). It biases the eavesdropper's model, so the covert attack built on it
    leaves a residual; in operation it adds nothing and uses the same chi-square test.
``WatermarkDefence``
    Physical watermarking (Mo & Sinopoli 2009; Mo, Weerakkody & Sinopoli, "Physical authentication of control
    systems", IEEE Control Systems Magazine 2015): an i.i.d. Gaussian input ``w_k ~ N(0, Sigma_w)`` added to
    the control, known only to the defender, whose residual subtracts it,
    ``r_k = ybar_k - Ad ybar_{k-1} - Bd (u_{k-1} + w_{k-1})``. Under replay the recorded measurements carry the
    response to an old watermark, ``r_k = Bd (w_old - w_{k-1}) + noise``, and the chi-square statistic grows by
    ``2 tr(Sigma^-1 Bd Sigma_w Bd')`` per sample. The second test is the dynamic-watermarking correlation test
    (Satchidanandan & Kumar, "Dynamic watermarking: active defense of networked cyber-physical systems",
    Proc. IEEE 2017): the residual without the watermark, ``r0_k = ybar_k - Ad ybar_{k-1} - Bd u_{k-1}``, must
    correlate with the watermark as ``E[w_{k-1}' Bd' Sigma^-1 r0_k] = tr(Bd' Sigma^-1 Bd Sigma_w)``; the
    statistic is the shortfall of the windowed sample correlation below that value, normalised by its
    standard deviation. ``Sigma_w`` is Gaussian i.i.d. (``sigma_w^2 I``) or designed
    (:meth:`WatermarkDefence.designed`: the input power spent along the generalised eigenvector of
    ``(Bd' Sigma^-1 Bd, R)`` that buys the largest replay chi-square increase per unit of input cost; the
    increase is linear in ``Sigma_w``, so the optimum of this linear trade-off is rank one).
``MovingTargetDefence``
    An auxiliary system coupled to the plant, with secret time-varying matrices (Weerakkody & Sinopoli,
    "Detecting integrity attacks on control systems using a moving target approach", CDC 2015; Griffioen,
    Weerakkody & Sinopoli, "A moving target defense for securing cyber-physical systems", IEEE TAC 2021,
    the extended-system design): ``xa_{k+1} = Aa_k xa_k + Ma_k x_k``, ``ya_k = Ca_k xa_k + va_k``, driven by
    the plant but not feeding back, so it does not change the control performance. The matrices are drawn
    i.i.d. every ``hold`` steps: ``Aa = rho U`` (``U`` Haar-orthogonal: ``||Aa||_2 = rho < 1``, stable
    under any switching), ``Ma`` and ``Ca`` Gaussian with zero mean. The defender predicts the auxiliary
    state from the reported measurement, ``xh_{k+1} = Aa_k xh_k + Ma_k ybar_k``, and adds the normalised
    auxiliary residual ``ya_k - Ca_k xh_k`` (covariance ``Ca P_k Ca' + sigma_a^2 I``,
    ``P_{k+1} = Aa P_k Aa' + sigma^2 Ma Ma'``) to the plant chi-square sum. A covert attack hides ``x_att``
    from ``ybar`` but not from ``xa``; a replayed ``ya`` was produced by other matrices.
"""
from __future__ import annotations

import math
from typing import Callable, Optional

import torch

from ._checks import ShapeError, as_tensor, check_count, check_scalar
from .errors import ParameterError
from .operation import AuxiliarySecret, OperationRecord

__all__ = ["Defence", "NoDefence", "CamouflageDefence", "WatermarkDefence", "MovingTargetDefence",
           "ResidualChi2Detector", "WatermarkCorrelationDetector", "MovingTargetDetector", "threshold_at",
           "DEFENCES"]

DEFENCES = ("none", "arrl", "watermarking", "mtd")


def _windowed(g: torch.Tensor, window: int) -> torch.Tensor:
    """``sum_{i=k-W+1}^{k} g_i`` along the last axis (shorter sums at the start)."""
    c = torch.cumsum(g, -1)
    out = c.clone()
    out[..., window:] = c[..., window:] - c[..., :-window]
    return out


class ResidualChi2Detector:
    """Windowed chi-square on ``r_k = ybar_k - Ad ybar_{k-1} - Bd (u_{k-1} + w_{k-1})`` (module docstring).

    Parameters
    ----------
    Ad : (n, n), Bd : (n, m) tensors, the defender's discretised model
    sigma : float or (n,) tensor, sensor noise standard deviation (> 0)
    window : int, ``W`` samples
    subtract_watermark : bool, subtract the defender's private input ``w`` (the watermark test)
    process_sigma : float or (n,) tensor, standard deviation of the per-step process noise (default 0); it
        adds ``diag(process_sigma^2)`` to ``Sigma``
    """

    def __init__(self, Ad, Bd, sigma, window: int, *, subtract_watermark: bool = False, process_sigma=0.0):
        self.Ad = as_tensor(Ad, "Ad")
        self.Bd = as_tensor(Bd, "Bd", dtype=self.Ad.dtype, device=self.Ad.device)
        n = self.Ad.shape[-1]
        s = as_tensor(sigma, "sigma", dtype=self.Ad.dtype, device=self.Ad.device).expand(n)
        if not bool((s > 0).all()):
            raise ParameterError(f"sigma: expected positive sensor noise levels, got {s.tolist()}")
        S2 = torch.diag(s ** 2)
        sp = as_tensor(process_sigma, "process_sigma", dtype=self.Ad.dtype, device=self.Ad.device).expand(n)
        Sigma = S2 + self.Ad @ S2 @ self.Ad.T + torch.diag(sp ** 2)
        self.Sigma = 0.5 * (Sigma + Sigma.T)
        self.Sigma_inv = torch.linalg.inv(self.Sigma)
        self.window = check_count(window, "window")
        self.subtract_watermark = bool(subtract_watermark)

    def residuals(self, rec: OperationRecord, *, with_watermark: Optional[bool] = None) -> torch.Tensor:
        """(runs, T + 1, n), zero at ``k = 0``."""
        sub = self.subtract_watermark if with_watermark is None else with_watermark
        v = rec.u + (rec.w if sub else 0.0)
        # The differences written into the result (no concatenation copy: a run's record is hundreds of MB at a
        # Monte Carlo batch, and every whole-record temporary is freshly allocated and page-faulted).
        out = rec.y.new_empty(rec.y.shape)
        out[:, 0] = 0.0
        torch.sub(rec.y[:, 1:], rec.y[:, :-1] @ self.Ad.T, out=out[:, 1:])
        out[:, 1:].sub_(v @ self.Bd.T)
        return out

    def per_sample(self, rec: OperationRecord) -> torch.Tensor:
        r = self.residuals(rec)
        return torch.einsum("rki,ij,rkj->rk", r, self.Sigma_inv, r)

    def statistics(self, rec: OperationRecord, secret=None) -> dict:
        """``{"chi2": (runs, T + 1)}``, the windowed sum."""
        return {"chi2": _windowed(self.per_sample(rec), self.window)}


class WatermarkCorrelationDetector(ResidualChi2Detector):
    """The watermark's two tests: the chi-square with the watermark subtracted and the correlation test
    (module docstring). ``Sigma_w : (m, m)`` is the watermark covariance."""

    def __init__(self, Ad, Bd, sigma, window: int, Sigma_w, *, process_sigma=0.0):
        super().__init__(Ad, Bd, sigma, window, subtract_watermark=True, process_sigma=process_sigma)
        Sw = as_tensor(Sigma_w, "Sigma_w", dtype=self.Ad.dtype, device=self.Ad.device)
        self.G = self.Bd.T @ self.Sigma_inv                                    # (m, n)
        H = self.G @ self.Bd                                                   # Bd' Sigma^-1 Bd
        self.mean = float(torch.trace(H @ Sw))
        # Var of one term w' G r0 under H0 (r0 = Bd w + e, e ~ N(0, Sigma) independent of w):
        # Var(w'Hw) + E[w'G Sigma G'w] = 2 tr((H Sw)^2) + tr(H Sw).
        self.var = float(2 * torch.trace(H @ Sw @ H @ Sw) + torch.trace(H @ Sw))

    def statistics(self, rec: OperationRecord, secret=None) -> dict:
        out = super().statistics(rec)
        r0 = self.residuals(rec, with_watermark=False)[:, 1:]                 # r0_k, k = 1..T
        c = torch.einsum("rki,mi,rkm->rk", r0, self.G, rec.w)                # w_{k-1}' G r0_k
        c = torch.cat([torch.zeros_like(c[:, :1]), c], 1)
        W = self.window
        shortfall = (W * self.mean - _windowed(c, W)) / math.sqrt(W * max(self.var, 1e-300))
        out["correlation"] = shortfall
        return out


class MovingTargetDetector(ResidualChi2Detector):
    """Plant chi-square plus the normalised auxiliary residual of the secret auxiliary system (module
    docstring). ``sigma_aux`` is the auxiliary sensor noise."""

    def __init__(self, Ad, Bd, sigma, window: int, sigma_aux: float, *, process_sigma=0.0):
        super().__init__(Ad, Bd, sigma, window, process_sigma=process_sigma)
        n = self.Ad.shape[-1]
        self._s2 = as_tensor(sigma, "sigma", dtype=self.Ad.dtype, device=self.Ad.device).expand(n) ** 2
        self.sigma_aux = check_scalar(sigma_aux, "sigma_aux", positive=True)

    def statistics(self, rec: OperationRecord, secret: Optional[AuxiliarySecret] = None) -> dict:
        if secret is None or rec.ya is None:
            raise ParameterError("MovingTargetDetector: needs the auxiliary secret and a record with auxiliary "
                                 "measurements (simulate_operation(..., auxiliary=secret))")
        g_plant = self.per_sample(rec)
        runs, T1 = rec.y.shape[:2]
        p = secret.Aa.shape[-1]
        s2 = self._s2.unsqueeze(-1)                                            # diag(sigma^2) Ma'
        xh = rec.y.new_zeros(runs, p)
        P = rec.y.new_zeros(runs, p, p)
        eye_q = torch.eye(secret.Ca.shape[-2], dtype=rec.y.dtype, device=rec.y.device)
        noise_q = self.sigma_aux ** 2 * eye_q
        g_aux = []
        # Per-step loop: what depends only on the segment (the secret is held for ``hold`` steps) is formed once
        # per segment, the per-step measurements come from one unbind each.
        ya_k, y_k = rec.ya.unsqueeze(-1).unbind(1), rec.y.unsqueeze(-1).unbind(1)
        xh = xh.unsqueeze(-1)
        j_seg = -1
        for k in range(T1):
            j = min(k // secret.hold, secret.Aa.shape[-3] - 1)
            if j != j_seg:
                Aa, Ma, Ca = secret.at(k)
                CaT, AaT, MsM = Ca.transpose(-1, -2), Aa.transpose(-1, -2), Ma @ (s2 * Ma.transpose(-1, -2))
                j_seg = j
            rho = ya_k[k] - Ca @ xh
            S = Ca @ P @ CaT + noise_q
            g_aux.append((rho.mT @ torch.linalg.solve(S, rho)).reshape(runs))
            xh = Aa @ xh + Ma @ y_k[k]
            P = Aa @ P @ AaT + MsM
        g = g_plant + torch.stack(g_aux, 1)
        return {"chi2": _windowed(g, self.window)}


def threshold_at(stat_free: torch.Tensor, mask: torch.Tensor, false_alarm: float) -> float:
    """The ``1 - false_alarm`` quantile over attack-free runs of ``max_k stat_k`` on the monitored samples:
    a per-run false-alarm probability ``false_alarm`` (empirical, so serial correlation is accounted for).

    stat_free : (runs, T + 1) tensor; mask : (T + 1,) bool tensor of monitored samples
    """
    fa = check_scalar(false_alarm, "false_alarm")
    if not 0 < fa < 1:
        raise ParameterError(f"false_alarm: expected a probability in (0, 1), got {false_alarm}")
    peaks = torch.where(mask, stat_free, torch.full_like(stat_free, -math.inf)).amax(-1)
    if peaks.numel() < 2:
        raise ParameterError(f"stat_free: expected at least 2 calibration runs, got {peaks.numel()}")
    return float(torch.quantile(peaks, 1 - fa))


class Defence:
    """Base class and the interface (module docstring). A defence is a description; its secret is drawn
    per Monte Carlo batch by :meth:`draw`."""

    name = "none"
    #: what the defence keeps secret (a short phrase, for reports)
    secret_kind = "nothing"

    camouflage: Optional[Callable] = None
    gamma: Optional[float] = None

    def draw(self, runs: int, n_steps: int, *, n: int, m: int, generator: torch.Generator, dtype=torch.float64,
             device=None) -> dict:
        """The secret of ``runs`` operation runs of ``n_steps`` steps: a dict of the keyword arguments of
        :func:`~arrl_torch.operation.simulate_operation` it sets (``w``, ``auxiliary``, ``aux_noise``), and
        ``secret`` (what the detector needs)."""
        return {"secret": None}

    def detector(self, Ad, Bd, sigma, *, window: int, process_sigma=0.0):
        """The detector this defence enables (a :class:`ResidualChi2Detector` by default), from the defender's
        model ``(Ad, Bd)``, the sensor noise ``sigma`` and the per-step process noise ``process_sigma``."""
        return ResidualChi2Detector(Ad, Bd, sigma, window, process_sigma=process_sigma)


class NoDefence(Defence):
    """No defence: the passive windowed chi-square residual test (module docstring)."""

    name = "none"


class CamouflageDefence(Defence):
    """ARRL: camouflage ``F(t)`` during exploration (the paper's :func:`~arrl_torch.paper_camouflage` or a
    designed one), nothing in operation; the secret is ``F`` itself (module docstring).

    Parameters
    ----------
    camouflage : callable ``F(t) -> (m, n)``
    gamma : float, optional ISS bound checked during exploration
    """

    name = "arrl"
    secret_kind = "the camouflage F(t) of the exploration"

    def __init__(self, camouflage: Callable, *, gamma: Optional[float] = None):
        if not callable(camouflage):
            raise ParameterError(f"camouflage: expected a callable F(t), got {type(camouflage).__name__}")
        self.camouflage = camouflage
        self.gamma = gamma


class WatermarkDefence(Defence):
    """Physical watermarking with covariance ``Sigma_w`` (module docstring).

    Parameters
    ----------
    Sigma_w : (m, m) tensor, symmetric positive semi-definite, not zero
    """

    name = "watermarking"
    secret_kind = "the watermark sequence w_k"

    def __init__(self, Sigma_w):
        S = as_tensor(Sigma_w, "Sigma_w")
        if S.dim() != 2 or S.shape[0] != S.shape[1]:
            raise ShapeError(f"Sigma_w: expected shape (m, m), got {tuple(S.shape)}")
        S = 0.5 * (S + S.T)
        ev, V = torch.linalg.eigh(S)
        if bool((ev < -1e-12 * ev.abs().max().clamp_min(1e-300)).any()) or not bool((ev > 0).any()):
            raise ParameterError(f"Sigma_w: expected a non-zero positive semi-definite covariance, eigenvalues "
                                 f"{ev.tolist()}")
        self.Sigma_w = S
        self._root = V * ev.clamp_min(0).sqrt()                                 # Sigma_w = root root'

    @classmethod
    def gaussian(cls, m: int, std: float, *, dtype=torch.float64, device=None) -> "WatermarkDefence":
        """I.i.d. Gaussian watermark ``N(0, std^2 I_m)``."""
        std = check_scalar(std, "std", positive=True)
        return cls(std ** 2 * torch.eye(check_count(m, "m"), dtype=dtype, device=device))

    @classmethod
    def designed(cls, Bd, Sigma_r, R, power: float) -> "WatermarkDefence":
        """The covariance of input cost ``tr(R Sigma_w) = power`` with the largest replay chi-square increase
        ``2 tr(Bd' Sigma_r^-1 Bd Sigma_w)``: ``power`` along the top generalised eigenvector ``q`` of
        ``(Bd' Sigma_r^-1 Bd, R)`` normalised to ``q'R q = 1`` (module docstring).

        Bd : (n, m), Sigma_r : (n, n) residual covariance under noise only, R : (m, m), power : float > 0
        """
        Bd = as_tensor(Bd, "Bd")
        Sr = as_tensor(Sigma_r, "Sigma_r", dtype=Bd.dtype, device=Bd.device)
        R = as_tensor(R, "R", dtype=Bd.dtype, device=Bd.device)
        power = check_scalar(power, "power", positive=True)
        H = Bd.T @ torch.linalg.solve(Sr, Bd)
        L = torch.linalg.cholesky(0.5 * (R + R.T))
        Li = torch.linalg.inv(L)
        ev, V = torch.linalg.eigh(Li @ H @ Li.T)
        q = Li.T @ V[:, -1]                                                       # q'R q = 1
        return cls(power * torch.outer(q, q))

    def draw(self, runs, n_steps, *, n, m, generator, dtype=torch.float64, device=None) -> dict:
        if self.Sigma_w.shape[0] != m:
            raise ShapeError(f"Sigma_w: is {tuple(self.Sigma_w.shape)}, the plant has m = {m} inputs")
        # device: moved (seeded CPU draw, moved below)
        xi = torch.randn(runs, n_steps, m, generator=generator, dtype=dtype).to(device)
        w = xi @ self._root.to(dtype=dtype, device=device).T
        return {"w": w, "secret": w}

    def detector(self, Ad, Bd, sigma, *, window: int, process_sigma=0.0):
        return WatermarkCorrelationDetector(Ad, Bd, sigma, window, self.Sigma_w, process_sigma=process_sigma)


class MovingTargetDefence(Defence):
    """The extended-system moving-target defence (module docstring).

    Parameters
    ----------
    n_aux : int, auxiliary states ``p`` (and sensors ``q = p``)
    rho : float in (0, 1), ``||Aa_k||_2`` (discrete-time contraction of every mode)
    coupling : float > 0, ``Ma`` entries ``N(0, coupling^2 (1 - rho^2) / n)``: the auxiliary state is of the
        plant state's size times ``coupling``
    hold : int, steps between switches of the secret matrices
    sigma_aux : float > 0, auxiliary sensor noise standard deviation
    """

    name = "mtd"
    secret_kind = "the auxiliary matrices (Aa_k, Ma_k, Ca_k)"

    def __init__(self, *, n_aux: int = 4, rho: float = 0.9, coupling: float = 1.0, hold: int = 10,
                 sigma_aux: float = 1e-4):
        self.n_aux = check_count(n_aux, "n_aux")
        self.rho = check_scalar(rho, "rho")
        if not 0 < self.rho < 1:
            raise ParameterError(f"rho: expected a contraction factor in (0, 1), got {rho}")
        self.coupling = check_scalar(coupling, "coupling", positive=True)
        self.hold = check_count(hold, "hold")
        self.sigma_aux = check_scalar(sigma_aux, "sigma_aux", positive=True)

    def draw(self, runs, n_steps, *, n, m, generator, dtype=torch.float64, device=None) -> dict:
        p = self.n_aux
        J = -(-(n_steps + 1) // self.hold)
        G = torch.randn(runs, J, p, p, generator=generator, dtype=dtype)  # device: moved (seeded CPU draw)
        U, Rr = torch.linalg.qr(G)
        U = U * torch.sign(torch.diagonal(Rr, dim1=-2, dim2=-1)).unsqueeze(-2)  # Haar: fix the QR signs
        Aa = self.rho * U
        Ma = torch.randn(runs, J, p, n, generator=generator, dtype=dtype) * (  # device: moved (seeded CPU draw)
            self.coupling * math.sqrt((1 - self.rho ** 2) / n))
        # device: moved (seeded CPU draw, moved below)
        Ca = torch.randn(runs, J, p, p, generator=generator, dtype=dtype) / math.sqrt(p)
        # device: moved (seeded CPU draw, moved below)
        va = torch.randn(runs, n_steps + 1, p, generator=generator, dtype=dtype) * self.sigma_aux
        sec = AuxiliarySecret(Aa.to(device), Ma.to(device), Ca.to(device), self.hold, self.sigma_aux)
        return {"auxiliary": sec, "aux_noise": va.to(device), "secret": sec}

    def detector(self, Ad, Bd, sigma, *, window: int, process_sigma=0.0):
        return MovingTargetDetector(Ad, Bd, sigma, window, self.sigma_aux, process_sigma=process_sigma)
