"""Adjustment maths: rotations, camera model, bundle block adjustment. Arrays and dataclasses in and out; no file I/O."""
