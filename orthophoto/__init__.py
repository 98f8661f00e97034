"""Products of an oriented block (issue #8): orthophotos and mosaics, DSMs, normalised stereo pairs.

Pure maths on arrays and dataclasses; images come in through window-reading callables
``read_window(row0, col0, height, width)`` so that scans are never read whole. File I/O is in
``pipeline/rasters.py``.
"""

from .errors import OrthophotoError
from .grid import Grid, GridError, Surface, fill_holes, median_fuse, surface_from_points
from .mosaic import NO_IMAGE, Mosaic, rectified_tiles
from .rectify import (IDENTITY, GroundFrame, Interp, OrientedImage, OrthoError, PixelFilm, affine_pixel_film,
                      as_pixel_film, footprint_bounds, ground_pixel_m, local_ground_frame, nadir_grid_xy,
                      orthophoto_grid, pixel_maps, rectify_image, rectify_window)

__all__ = ["OrthophotoError", "Grid", "GridError", "Surface", "fill_holes", "median_fuse", "surface_from_points",
           "NO_IMAGE", "Mosaic", "rectified_tiles", "IDENTITY", "GroundFrame", "Interp", "OrientedImage", "OrthoError",
           "PixelFilm", "affine_pixel_film", "as_pixel_film", "footprint_bounds", "ground_pixel_m",
           "local_ground_frame", "nadir_grid_xy", "orthophoto_grid", "pixel_maps", "rectify_image",
           "rectify_window"]
