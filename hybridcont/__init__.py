"""hybridcont: continuation and bifurcation analysis of hybrid dynamical systems."""
__version__ = "0.1.0"
