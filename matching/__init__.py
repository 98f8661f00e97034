"""Image matching maths: pair selection, features, matching, tracks, thinning, least-squares matching.

Arrays and small dataclasses in and out; scans are read only through a caller's window-reading callable
``read_window(row0, col0, height, width) -> ndarray``; no file I/O here.
"""


class MatchingError(ValueError):
    """Matching cannot proceed with these inputs; the message names the image or pair and the fix."""
