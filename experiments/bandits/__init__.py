"""Table 1: LinUCB and CalLinUCB on UCI and synthetic bandit tasks, against peer libraries."""
