"""Correspondences between frames, global descriptors, retrieval, and the HDF5 matcher cache."""
