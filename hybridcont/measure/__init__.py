"""Measured data: formats, synthetic data, model-data comparison, fitting and diagnosis.
"""
