"""Writers: arrays in, files out, atomically (TUM trajectories, per-frame logs; PLY in splat)."""
