from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.special import ndtri
from scipy.stats import norm

from caldec.models.calibration.metrics import (
    calibration_error,
    empirical_cdf,
    gaussian_calibration_error,
    gaussian_pit,
    pit_histogram,
    reliability_curve,
    sharpness,
)
from caldec.models.calibration.probability import (
    IsotonicProbabilityCalibrator,
    PlattCalibrator,
    probability_calibrator_from_state,
)
from caldec.models.calibration.recalibrators import (
    IsotonicRecalibrator,
    LogitSigmoidRecalibrator,
    SigmoidRecalibrator,
    recalibrated_gaussian_quantile,
    recalibrator_from_state,
    sample_recalibrated_gaussian,
)
from caldec.models.errors import ModelInputError, NotFittedError


def miscalibrated_stream(
    seed: int, n: int, scale: float = 0.3, bias: float = 0.5
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A forecaster whose std is ``scale`` times the truth and whose mean is off by ``bias``."""
    rng = np.random.default_rng(seed)
    true_mean = rng.normal(size=n)
    true_std = np.exp(rng.normal(scale=0.3, size=n))
    y = true_mean + true_std * rng.normal(size=n)
    return true_mean + bias * true_std, scale * true_std, y


def test_pit_of_a_well_specified_gaussian_is_uniform() -> None:
    rng = np.random.default_rng(0)
    mu, sd = rng.normal(size=20_000), np.exp(rng.normal(size=20_000))
    y = mu + sd * rng.normal(size=20_000)
    assert gaussian_calibration_error(mu, sd, y) < 2e-3
    _, density = pit_histogram(gaussian_pit(mu, sd, y))
    np.testing.assert_allclose(density, 1.0, atol=0.08)


def test_calibration_error_is_eq_2_over_the_thresholds() -> None:
    pit = np.array([0.1, 0.1, 0.1, 0.9])
    levels, observed = reliability_curve(pit, n_thresholds=3)
    np.testing.assert_allclose(levels, [0.25, 0.5, 0.75])
    np.testing.assert_allclose(observed, [0.75, 0.75, 0.75])
    assert calibration_error(pit, n_thresholds=3) == pytest.approx(0.25 + 0.0625 + 0.0)


def test_empirical_cdf_counts_values_at_or_below() -> None:
    np.testing.assert_allclose(empirical_cdf([0.5, 0.5, 0.1, 0.9]), [0.75, 0.75, 0.25, 1.0])


def test_sharpness_is_mean_variance() -> None:
    assert sharpness([1.0, 3.0]) == pytest.approx(5.0)


def test_zero_std_is_a_point_forecast() -> None:
    np.testing.assert_allclose(
        gaussian_pit([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [-1.0, 0.0, 1.0]), [0.0, 0.5, 1.0]
    )


@pytest.mark.parametrize("bad", [[np.nan], [1.5], [-0.1], []])
def test_metrics_reject_bad_pit(bad: list[float]) -> None:
    with pytest.raises(ModelInputError):
        calibration_error(bad)


@pytest.mark.parametrize(
    "recalibrator", [IsotonicRecalibrator, SigmoidRecalibrator, LogitSigmoidRecalibrator]
)
def test_recalibration_cuts_held_out_calibration_error_on_a_miscalibrated_stream(
    recalibrator: type,
) -> None:
    mu, sd, y = miscalibrated_stream(1, 6000)
    cal, test = slice(0, 3000), slice(3000, 6000)
    r = recalibrator().fit(gaussian_pit(mu[cal], sd[cal], y[cal]))
    raw_pit = gaussian_pit(mu[test], sd[test], y[test])
    raw, recal = calibration_error(raw_pit), calibration_error(r.transform(raw_pit))
    assert raw > 0.5
    # the sigmoids are two-parameter families: the one on logit(p) follows this (probit-shaped)
    # map closely, the authors' sigmoid-on-p cannot (docs/paper-notes.md, section 1)
    limits = {IsotonicRecalibrator: 50, LogitSigmoidRecalibrator: 20, SigmoidRecalibrator: 3}
    limit = raw / limits[recalibrator]
    assert recal < limit, (raw, recal)


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    scale=st.floats(0.2, 5.0),
    bias=st.floats(-1.0, 1.0),
)
def test_isotonic_recalibration_is_no_worse_on_held_out_data(
    seed: int, scale: float, bias: float
) -> None:
    mu, sd, y = miscalibrated_stream(seed, 4000, scale=scale, bias=bias)
    r = IsotonicRecalibrator().fit(gaussian_pit(mu[:2000], sd[:2000], y[:2000]))
    raw_pit = gaussian_pit(mu[2000:], sd[2000:], y[2000:])
    # eq. 2 over 20 thresholds has a sampling noise of ~20 * 0.25 / 2000 = 2.5e-3 for each of
    # the fit and the evaluation sets: "no worse" holds up to that noise.
    assert calibration_error(r.transform(raw_pit)) <= calibration_error(raw_pit) + 1e-2


@settings(max_examples=40, deadline=None)
@given(
    pit=st.lists(st.floats(0.0, 1.0).map(lambda v: round(v, 6)), min_size=2, max_size=200),
    q=st.lists(st.floats(0.0, 1.0).map(lambda v: round(v, 6)), min_size=1, max_size=20),
)
def test_isotonic_inverse_is_the_generalised_inverse(pit: list[float], q: list[float]) -> None:
    r = IsotonicRecalibrator().fit(pit)
    levels = np.array(q)
    inv = r.inverse(levels)
    assert np.all((inv >= 0.0) & (inv <= 1.0))
    assert np.all(r.transform(inv) >= levels - 1e-9)  # R(R^-1(q)) >= q
    below = np.clip(inv - 1e-6, 0.0, 1.0)
    assert np.all((r.transform(below) <= levels + 1e-9) | (inv == 0.0))  # and it is the inf
    order = np.argsort(levels)
    assert np.all(np.diff(inv[order]) >= -1e-12)


def test_recalibrated_quantiles_and_samples_are_calibrated_on_held_out_data() -> None:
    mu, sd, y = miscalibrated_stream(2, 8000, scale=0.5)
    r = IsotonicRecalibrator().fit(gaussian_pit(mu[:4000], sd[:4000], y[:4000]))
    mu_t, sd_t, y_t = mu[4000:], sd[4000:], y[4000:]
    lo = recalibrated_gaussian_quantile(mu_t, sd_t, r, 0.05)
    hi = recalibrated_gaussian_quantile(mu_t, sd_t, r, 0.95)
    raw_hi = mu_t + sd_t * norm.ppf(0.95)
    raw_lo = mu_t + sd_t * norm.ppf(0.05)
    assert np.mean((y_t >= raw_lo) & (y_t <= raw_hi)) < 0.6  # raw 90% interval covers far less
    assert np.mean((y_t >= lo) & (y_t <= hi)) == pytest.approx(0.90, abs=0.02)
    samples = sample_recalibrated_gaussian(mu_t, sd_t, r, 200, np.random.default_rng(0))
    sample_pit = np.mean(samples <= y_t, axis=0)  # the PIT of y under the sampled distribution
    assert calibration_error(sample_pit) < 0.02


def test_sigmoid_on_p_cannot_represent_the_identity() -> None:
    # docs/paper-notes.md, section 1: even a calibrated forecaster gets R(0) ~ 0.07 and
    # R(1) ~ 0.93.
    pit = np.random.default_rng(3).uniform(size=3000)
    r = SigmoidRecalibrator().fit(pit)
    r0, r1 = r.transform([0.0, 1.0])
    assert 0.03 < r0 < 0.12 and 0.88 < r1 < 0.97
    iso = IsotonicRecalibrator().fit(pit)
    np.testing.assert_allclose(iso.transform([0.0, 0.5, 1.0]), [0.0, 0.5, 1.0], atol=0.03)


def test_sigmoid_on_logit_p_leaves_a_calibrated_forecaster_as_it_was() -> None:
    # the paper's sigmoid layer on logit(p) contains the identity (A = 1, B = 0), so uniform
    # PITs are left about uniform, tails included, where the sigmoid on p moves its ends
    pit = np.random.default_rng(3).uniform(size=3000)
    r = LogitSigmoidRecalibrator().fit(pit)
    assert r.a_ == pytest.approx(1.0, abs=0.05) and r.b_ == pytest.approx(0.0, abs=0.1)
    np.testing.assert_allclose(r.transform([0.001, 0.5, 0.999]), [0.001, 0.5, 0.999], atol=0.02)
    grid = np.linspace(0.01, 0.99, 99)
    np.testing.assert_allclose(r.transform(r.inverse(grid)), grid, atol=1e-9)
    # and sampling through it keeps a well-specified Gaussian's spread
    z = ndtri(np.clip(r.inverse(np.random.default_rng(4).uniform(size=20000)), 1e-6, 1 - 1e-6))
    assert float(np.std(z)) == pytest.approx(1.0, abs=0.05)


def test_sigmoid_fit_is_reproducible_per_seed() -> None:
    pit = np.random.default_rng(4).beta(2, 5, size=500)
    a = SigmoidRecalibrator(seed=1).fit(pit).to_state()
    b = SigmoidRecalibrator(seed=1).fit(pit).to_state()
    assert a == b


@pytest.mark.parametrize(
    "recalibrator", [IsotonicRecalibrator, SigmoidRecalibrator, LogitSigmoidRecalibrator]
)
def test_recalibrator_state_round_trips(recalibrator: type) -> None:
    pit = np.random.default_rng(5).beta(0.5, 0.5, size=300)
    fitted = recalibrator().fit(pit)
    again = recalibrator_from_state(fitted.to_state())
    grid = np.linspace(0, 1, 51)
    np.testing.assert_array_equal(fitted.transform(grid), again.transform(grid))
    np.testing.assert_array_equal(fitted.inverse(grid), again.inverse(grid))


def test_unfitted_recalibrators_raise() -> None:
    with pytest.raises(NotFittedError):
        IsotonicRecalibrator().transform([0.5])
    with pytest.raises(NotFittedError):
        SigmoidRecalibrator().inverse([0.5])
    with pytest.raises(NotFittedError):
        PlattCalibrator().transform([0.5])
    with pytest.raises(NotFittedError):
        IsotonicProbabilityCalibrator().transform([0.5])


def test_platt_scaling_fixes_overconfident_probabilities() -> None:
    rng = np.random.default_rng(6)
    true_p = rng.uniform(0.05, 0.95, size=8000)
    y = (rng.uniform(size=8000) < true_p).astype(float)
    overconfident = 1 / (1 + np.exp(-3.0 * np.log(true_p / (1 - true_p))))
    scaler = PlattCalibrator().fit(overconfident[:4000], y[:4000])
    fixed = scaler.transform(overconfident[4000:])
    brier_raw = np.mean((overconfident[4000:] - y[4000:]) ** 2)
    brier_fixed = np.mean((fixed - y[4000:]) ** 2)
    assert brier_fixed < brier_raw - 0.01
    np.testing.assert_allclose(fixed, true_p[4000:], atol=0.05)


@pytest.mark.parametrize("make", [PlattCalibrator, IsotonicProbabilityCalibrator])
def test_probability_calibrators_round_trip_and_leave_calibrated_forecasts_alone(make) -> None:
    rng = np.random.default_rng(8)
    p = rng.uniform(size=20000)
    y = (rng.uniform(size=20000) < p).astype(float)
    g = make().fit(p, y)
    again = probability_calibrator_from_state(g.to_state())
    grid = np.linspace(0.05, 0.95, 19)
    np.testing.assert_array_equal(g.transform(grid), again.transform(grid))
    np.testing.assert_allclose(g.transform(grid), grid, atol=0.08)
    assert g.noise_ == pytest.approx(np.sqrt(np.mean(p * (1 - p))), rel=0.05)
