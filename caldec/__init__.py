"""caldec: decisions with calibrated uncertainty. ``caldec.client`` is the Python client."""

from caldec._version import __version__

__all__ = ["__version__"]
