"""caldec's web and data layer: FastAPI routers, SQLAlchemy tables, the background worker."""

from caldec import __version__

__all__ = ["__version__"]
