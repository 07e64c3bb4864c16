"""Calibrated PETS on gymnasium's MuJoCo tasks as an offline job (paper section 6.3, Figure 3)."""
