"""The renderer's camera is the project's one intrinsics type, `geometry.camera.Camera`; this
module keeps `from endomd_batch.splat.camera import Camera` working."""

from endomd_batch.geometry.camera import Camera

__all__ = ["Camera"]
