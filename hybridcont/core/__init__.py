"""The continuation core: Newton, pseudo-arclength continuation, events, bifurcation test functions.

It knows nothing of hybrid systems: it sees residuals and Jacobians.
"""
