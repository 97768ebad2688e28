"""HDF5 output and readers.
"""
