"""CPU rendering of the hand mesh by ray casting: rasters, shading, texture lookup.

Entry point: ``RayCaster(K, width, height).cast(vertices, faces) -> Raster``.
"""

from vrmi.render.raycast import Raster, RayCaster, sample_texture, shade, vertex_normals

__all__ = ["Raster", "RayCaster", "sample_texture", "shade", "vertex_normals"]
