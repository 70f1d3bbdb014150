"""pocket-timelapse core: ingest, labels, registration, stitching and time splatting.

Plain functions over arrays and DataFrames; no Jupyter imports anywhere in this package.
"""

__version__ = "0.1.0"
