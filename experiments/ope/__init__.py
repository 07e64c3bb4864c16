"""Off-policy evaluation reports and the checks behind docs/ope."""
