"""Error roots of the modelling layer."""


class ModelError(Exception):
    """Root of every error raised by ``models``."""


class ModelInputError(ModelError, ValueError):
    """An argument has the wrong shape, type or a non-finite value."""


class NotFittedError(ModelError):
    """A fitted attribute was read before ``fit`` was called."""


def check_fitted(model: object, attribute: str) -> None:
    """Raise ``NotFittedError`` naming ``model``'s class until ``fit`` has set ``attribute``."""
    if not hasattr(model, attribute):
        raise NotFittedError(f"{type(model).__name__} is not fitted")
