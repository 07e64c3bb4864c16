"""The service's shared pieces: settings, the database, errors, HTTP plumbing, metrics and
the worker. They know no domain (an import-linter contract)."""
