"""The ``caldec`` command line: the top floor, above ``experiments/``, ``service/`` and
``models/``. It extends the service's own commands (``cli/serve.py``) with the paper's
experiments, replays and benchmarks."""
