"""Contextual-bandit policies: LinUCB, CalLinUCB, their factory, serving rules and refit."""
