"""The package version (a module of its own, at the bottom of the layers: outputs record it)."""
__version__ = "0.1.0"
