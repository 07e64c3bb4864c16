"""The grids of the exact Thompson probability (``models.bandits.exploration``): 32-node
probabilists' Gauss-Hermite quadrature (``E[f(Z)] ~ sum_j w_j f(z_j)``), and the uniform grid
on which each arm's draw CDF is tabulated, so a lookup is O(1)."""

from __future__ import annotations

import numpy as np
from numpy.polynomial.hermite_e import hermegauss
from scipy.special import ndtr

NODES, _weights = hermegauss(32)
WEIGHTS = _weights / _weights.sum()
U_GRID = np.linspace(-8.0, 8.0, 1601)
U_STEP = float(U_GRID[1] - U_GRID[0])
PHI_U = ndtr(U_GRID)  # the identity draw's CDF (a plain Gaussian posterior)
IDENTITY_NODES = NODES[None, :]
