"""The pipeline: project model, configuration, readers, cached stage runner and CLI.

This package is the only code that touches files; the maths lives in `adjustment/`, `matching/` and
`orthophoto/` and takes arrays and dataclasses.
"""
