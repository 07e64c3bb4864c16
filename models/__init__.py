"""Pure modelling code for caldec: bandit policies, calibration and recalibration.

Nothing here imports the web or database layers (``service/``); an import-linter
contract in ``pyproject.toml`` enforces it.
"""
