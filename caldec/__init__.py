"""caldec: decisions with calibrated uncertainty. ``caldec.client`` is the Python client."""
