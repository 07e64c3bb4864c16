"""Off-policy evaluation: estimators of a candidate policy's value from logged feedback."""
