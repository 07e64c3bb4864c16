"""caldec's web and data layer: FastAPI routers, SQLAlchemy tables, the refit scheduler."""

from models import __version__

__all__ = ["__version__"]
