"""FastAPI app: queue runs, read runs, studies and reports."""

from racelab.api.main import create_app
from racelab.api.settings import Settings

__all__ = ["Settings", "create_app"]
