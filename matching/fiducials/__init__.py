"""Fiducial-mark detection on scanned film frames, read through a window-reading callable (no file I/O here).

Frames (docs/formats.md): scan pixels ``colrow_px = (col, row)``, col right, row down, the centre of the
top-left pixel at (0, 0); film frame ``xy_film_mm``, x right, y up, viewed emulsion up with the data strip
on the left. A mark template's centre (the mark's position) is the centre of its array,
``((width - 1) / 2, (height - 1) / 2)``; templates are given as the mark appears on a scan in the standard
orientation (film x to the right, y up on screen).

Orientation of the film on the scan: ``Orientation(rotation_deg, mirrored)``: the film is first mirrored
left-right (scanned emulsion down) if ``mirrored``, then turned counterclockwise on screen by
``rotation_deg`` (0, 90, 180, 270); small extra rotations and offsets are measured, not assumed.

Steps of ``detect_fiducials``: a decimated overview (read in strips through the reader, or given) locates the
frame coarsely; for each candidate orientation the fiducial layout predicts a search window per mark; marks
are matched coarse-to-fine (normalised cross-correlation, ``cv2.matchTemplate``) and refined to sub-pixel
(least-squares template matching, or a fitted paraboloid); the orientation with the most marks, the best
scores and a consistent similarity fit wins; orientations the layout cannot tell apart (a symmetric layout of
symmetric marks) are told apart by the data strip when its film rectangle is given.

The package in four modules along the steps: `marks` (mark descriptions, orientations, templates), `frame`
(the overview and the frame), `search` (template matching, sub-pixel refinement, orientation hypotheses)
and `detection` (the whole detection, template learning, the inner orientation per image).
"""

from .detection import (FiducialDetection, FiducialDetections, InnerOrientationResult, OrientationScore,
                        detect_fiducials, inner_orientation, learn_template)
from .frame import Frame, find_frame, overview_from_reader
from .marks import (ALL_ORIENTATIONS, DrawnMark, FiducialDetectionError, MarkAppearance, MarkDescriptionError,
                    MarkShape, MarkTemplate, Orientation, Polarity, WindowReader, render_mark)
from .search import DetectionOptions

__all__ = ["ALL_ORIENTATIONS", "DetectionOptions", "DrawnMark", "FiducialDetection", "FiducialDetectionError",
           "FiducialDetections", "Frame", "InnerOrientationResult", "MarkAppearance", "MarkDescriptionError",
           "MarkShape", "MarkTemplate", "Orientation", "OrientationScore", "Polarity", "WindowReader",
           "detect_fiducials", "find_frame", "inner_orientation", "learn_template", "overview_from_reader",
           "render_mark"]
