"""Data loaders: the UCI bandit tables and tasks, Favorita-shaped sales and their generator.

They read local files only; downloading public sources is the experiments' job
(``experiments/datasets.py``)."""
