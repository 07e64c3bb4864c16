"""Calibrated PETS (paper section 6.2.2, docs/paper-notes.md, section 5): the pieces, free of
environments.

- ``ensemble``: a probabilistic ensemble (PE) of Gaussian MLPs with batched member weights.
- ``training``: the PETS training step (bootstrapped members, Gaussian NLL, log-variance bounds).
- ``dynamics``: one-step predictive distributions and sampling: distribution sampling (DS) or
  trajectory sampling (TS), optionally through a per-dimension recalibrator.
- ``recalibration``: per-dimension recalibration of the predictive Gaussians, sampled by inverse
  CDF.
- ``mpc``: the MPC agent; its CEM is ``models.planning.cem``, the model rollout its objective.
- ``tasks``: reward and termination functions of gymnasium's MuJoCo tasks, and per-task settings.
- ``transitions``: logged transitions, their ``.npz`` files and splits.
- ``evaluation``: NLL, calibration error, reliability and k-step prediction error.

The loop that talks to gymnasium (Algorithm 1) lives in ``experiments/mbrl``.
"""
