"""Pure geometry: SE(3) helpers, weighted Procrustes, Umeyama alignment, the pinhole model
(back-projection, projection: pinhole.py), the one intrinsics type (camera.Camera) and ICP."""
