"""The operator's page: its static files, served by :mod:`service.routes.operator`."""

from pathlib import Path

STATIC_DIR = Path(__file__).resolve().parent / "static"
