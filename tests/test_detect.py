"""Set-point and residual detectors. References: scipy.linalg.expm, scipy.stats.chi2, a numpy CUSUM loop."""
import math

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg
import scipy.stats
import torch

from arrl_torch import ShapeError
from arrl_torch.detect import (ResidualDetector, ResidualEnergyDetector, SetPointDetector, add_measurement_noise,
                               noise_sigma)
from arrl_torch.metrics import detection_time

# The one-step predictor of an exactly discretised (expm) closed loop leaves rounding only.
EXACT_RESIDUAL_ATOL = 1e-12
# Monte Carlo mean of chi2(n) from N draws: std sqrt(2n / N); 5 standard deviations.
MC_SIGMAS = 5.0


@pytest.fixture
def loop():
    rng = np.random.default_rng(0)
    n, m = 3, 2
    A = rng.standard_normal((n, n)) - 2 * np.eye(n)
    B = rng.standard_normal((n, m))
    K = rng.standard_normal((m, n)) * 0.1
    dt = 0.01
    Phi = scipy.linalg.expm((A - B @ K) * dt)
    x = [np.array([1.0, -0.5, 0.25])]
    for _ in range(400):
        x.append(Phi @ x[-1])
    t = torch.arange(401, dtype=torch.float64) * dt
    return dict(A=A, B=B, K=K, dt=dt, Phi=Phi, x=torch.tensor(np.stack(x)), t=t, n=n)


def design(loop, sigma=1e-3, false_alarm=1e-2):
    return ResidualDetector.design(torch.tensor(loop["A"]), torch.tensor(loop["B"]), torch.tensor(loop["K"]),
                                   loop["dt"], sigma, (0.0, 4.0), false_alarm=false_alarm)


def test_predictor_and_threshold_match_scipy(loop):
    det = design(loop)
    np.testing.assert_allclose(det.Phi.numpy(), loop["Phi"], rtol=1e-12, atol=1e-14)
    N = 400                                                   # residuals in the 4 s window at 0.01 s
    assert det.chi2_threshold == pytest.approx(scipy.stats.chi2.isf(1e-2 / N, loop["n"]), rel=1e-12)
    r = det.residuals(loop["t"], loop["x"])
    assert float(r.abs().max()) < EXACT_RESIDUAL_ATOL


def test_chi2_statistic_is_chi2_under_noise(loop):
    sigma = 1e-3
    det = design(loop, sigma)
    noisy = add_measurement_noise(loop["x"], sigma, n_runs=200, seed=1)
    g = det.chi2_statistic(loop["t"], noisy)[..., 1:]
    n, N = loop["n"], g.numel()
    assert abs(float(g.mean()) - n) < MC_SIGMAS * math.sqrt(2 * n / N)


def test_false_alarm_rate_is_at_most_the_stated_one(loop):
    det = design(loop, 1e-3, false_alarm=0.05)
    noisy = add_measurement_noise(loop["x"], 1e-3, n_runs=400, seed=2)
    rate = float((det.chi2_statistic(loop["t"], noisy) > det.chi2_threshold).any(-1).double().mean())
    # Bonferroni bound 0.05; binomial std of the estimate sqrt(0.05 * 0.95 / 400) = 0.011
    assert rate <= 0.05 + 3 * 0.011


def test_cusum_matches_numpy_loop(loop):
    det = design(loop)
    noisy = add_measurement_noise(loop["x"], 1e-3, seed=3)
    g = det.chi2_statistic(loop["t"], noisy).numpy()
    S, ref = 0.0, []
    for k, gk in enumerate(g):
        if k >= 1:                     # the first residual needs the previous sample in the window
            S = max(0.0, S + gk - det.cusum_drift)
        ref.append(S)
    np.testing.assert_allclose(det.cusum_statistic(loop["t"], noisy).numpy(), ref, rtol=1e-12, atol=1e-12)
    assert det.cusum_drift == pytest.approx(3 + 2 * math.sqrt(6))


def test_cusum_calibration_and_detection_of_a_jump(loop):
    det = design(loop, 1e-3, false_alarm=0.05)
    cal = add_measurement_noise(loop["x"], 1e-3, n_runs=100, seed=4)
    det = det.calibrate_cusum(loop["t"], cal)
    peaks = det.cusum_statistic(loop["t"], cal).amax(-1)
    assert float((peaks > det.cusum_threshold).double().mean()) <= 0.05 + 1e-12
    attacked = loop["x"].clone()
    attacked[200:] += 0.01                         # a sensor offset of 10 sigma from t = 2 s
    al = det.alarms(loop["t"], add_measurement_noise(attacked, 1e-3, seed=5))
    assert bool(al["chi2"][200]) and bool(al["cusum"][200:].any())


def test_cusum_needs_calibration(loop):
    with pytest.raises(ValueError, match="calibrate_cusum"):
        design(loop).alarms(loop["t"], loop["x"])


def test_setpoint_detector(loop):
    t, x = loop["t"], loop["x"]
    sp = SetPointDetector.calibrate(t, x, (1.0, 4.0), margin=0.2)
    sel = t >= 1.0
    np.testing.assert_allclose(sp.threshold.numpy(), 1.2 * x[sel].abs().amax(0).numpy())
    assert not bool(sp.alarm(t, x).any())
    y = x.clone()
    y[300, 1] = 2 * float(sp.threshold[1])
    al = sp.alarm(t, y)
    assert bool(al[300]) and int(al.sum()) == 1
    y[50, 0] = 100.0                                 # outside the window: ignored
    assert int(sp.alarm(t, y).sum()) == 1


def test_noise_helpers():
    x = torch.ones(1000, 2, dtype=torch.float64) * 3.0
    assert noise_sigma(x, 1e-2) == pytest.approx(3e-2)
    a = add_measurement_noise(x, 0.5, seed=7)
    b = add_measurement_noise(x, 0.5, seed=7)
    torch.testing.assert_close(a, b)
    assert abs(float((a - x).std()) - 0.5) < 0.05
    assert add_measurement_noise(x, 0.5, n_runs=3).shape == (3, 1000, 2)


def test_detector_input_errors(loop):
    A, B, K = (torch.tensor(loop[k]) for k in ("A", "B", "K"))
    with pytest.raises(ValueError, match="sigma"):
        ResidualDetector.design(A, B, K, 0.01, 0.0, (0.0, 4.0))
    with pytest.raises(ValueError, match="false_alarm"):
        ResidualDetector.design(A, B, K, 0.01, 1e-3, (0.0, 4.0), false_alarm=1.5)
    with pytest.raises(ShapeError, match="K"):
        ResidualDetector.design(A, B, K.T, 0.01, 1e-3, (0.0, 4.0))
    with pytest.raises(ShapeError, match="xbar"):
        design(loop).chi2_statistic(loop["t"], loop["x"][:, :2])
    with pytest.raises(ShapeError, match="sigma"):
        add_measurement_noise(loop["x"], torch.ones(2))


def test_residual_energy_detector_against_scipy_cumulative_trapezoid():
    rng = np.random.default_rng(3)
    t = np.sort(rng.uniform(0.0, 2.0, 50))                      # a non-uniform grid
    r = rng.standard_normal((2, 50, 3))
    det = ResidualEnergyDetector(4.0)
    S = det.statistic(torch.tensor(t), torch.tensor(r))
    ref = scipy.integrate.cumulative_trapezoid((r ** 2).sum(-1), t, initial=0.0)
    np.testing.assert_allclose(S.numpy(), ref, rtol=1e-13, atol=1e-15)
    alarm = det.alarm(torch.tensor(t), torch.tensor(r))
    delay = detection_time(torch.tensor(t), alarm, float(t[0]))
    for b in range(2):
        hit = np.nonzero(ref[b] > 4.0)[0]
        assert float(delay[b]) == pytest.approx(t[hit[0]] - t[0]) if hit.size else math.isnan(float(delay[b]))
    r_bad = r.copy()
    r_bad[0, 10, 0] = np.nan                                      # a blown-up residual alarms from there on
    assert bool(det.alarm(torch.tensor(t), torch.tensor(r_bad))[0, 11])
    with pytest.raises(ValueError, match="threshold"):
        ResidualEnergyDetector(0.0)


@pytest.mark.parametrize("n", [2, 4, 6, 15, 38])
@pytest.mark.parametrize("alpha", [1e-2 / 400, 1e-2 / 2000, 1e-3, 0.05 / 37])
def test_threshold_is_scipy_stats_chi2_isf_bit_for_bit(n, alpha):
    """The detector's threshold comes from scipy.special.chdtri (no scipy.stats import): the same float as
    scipy.stats.chi2.isf."""
    from scipy.special import chdtri
    assert float(chdtri(n, alpha)) == float(scipy.stats.chi2.isf(alpha, n))
