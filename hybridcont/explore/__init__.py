"""Brute-force exploration by simulation: sweeps, basins of attraction, regions; executors.
"""
