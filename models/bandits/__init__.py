"""Contextual-bandit policies: LinUCB, CalLinUCB, their configuration, serving and refit."""
