"""Pure geometry: SE(3) helpers, weighted Procrustes, Umeyama alignment, back-projection."""
