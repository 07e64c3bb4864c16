"""API keys with scopes and policy restrictions, and signed webhooks."""
