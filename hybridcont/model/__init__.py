"""Model definition: hybrid systems, problems with a physical reading, effects, units.
"""
