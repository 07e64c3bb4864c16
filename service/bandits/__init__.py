"""Contextual-bandit policies (LinUCB, CalLinUCB) served over HTTP."""
