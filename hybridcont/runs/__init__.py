"""Continuation run files (TOML) and their execution.
"""
