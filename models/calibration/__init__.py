"""Calibration of predictive distributions: PIT values and calibration metrics, recalibrators
of quantiles and of probabilities, the held-out event split and the refit acceptance rule."""
