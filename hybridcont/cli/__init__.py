"""The ``hybridcont`` command (click): ``app`` holds the group, the shared helpers and ``simulate``;
``continuation``, ``explore`` and ``measure`` register the other commands."""
from .app import main

__all__ = ["main"]
