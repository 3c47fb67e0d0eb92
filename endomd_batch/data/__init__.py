"""Data layer: C3VDv2 readers, omni→pinhole undistortion, HDF5 frame stores, synthetic sequences."""
