"""LungFEReg: regional lung deformation from two static CT scans by finite-element fitting.

The library works in LPS world millimetres at every boundary (README *Conventions*). numpy arrays of
image voxels are in SimpleITK order (k, j, i); point arrays are (n, 3) with columns (x, y, z).
It never imports slicer, qt or ctk.
"""

__version__ = "0.1.0"
