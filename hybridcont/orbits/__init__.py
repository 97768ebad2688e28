"""Hybrid periodic orbits: collocation, BVP assembly, Floquet stability, restarts, the continuation driver.
"""
