"""Event-driven simulation of hybrid systems (exact flows of affine modes, a general path).
"""
