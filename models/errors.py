"""Error roots of the modelling layer."""


class ModelError(Exception):
    """Root of every error raised by ``models``."""


class ModelInputError(ModelError, ValueError):
    """An argument has the wrong shape, type or a non-finite value."""


class NotFittedError(ModelError):
    """A fitted attribute was read before ``fit`` was called."""
