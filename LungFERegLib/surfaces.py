"""Watertight triangle surfaces of masks, and the surface measures the pipeline needs.

A surface is a pair ``(points (p, 3) float LPS mm, triangles (t, 3) int)``. Triangles are
wound so that their normals, by the right-hand rule, point out of the enclosed region: the
signed enclosed volume is then positive.

``mask_surface`` runs VTK on a copy of the mask in a *scaled index frame*: the image axes are
the grid's i, j, k axes, the spacing is the true spacing in mm and the origin is 0. That frame
differs from LPS only by a rotation (possibly a reflection) and a shift, so smoothing in it is
geometrically faithful for any direction matrix and anisotropic spacing; the points are mapped
to LPS with ``ImageGeometry.index_to_lps`` at the end.
"""

from __future__ import annotations

import logging
from typing import Callable

import numpy as np
from scipy import ndimage
from vtkmodules.util import numpy_support

from . import vtk_imports as vtk
from .geometry import ImageGeometry
from .io import InputError

log = logging.getLogger(__name__)


def _vtk_id_array(values: np.ndarray) -> vtk.vtkIdTypeArray:
    return numpy_support.numpy_to_vtkIdTypeArray(np.ascontiguousarray(values, dtype=np.int64), deep=True)


def to_polydata(points: np.ndarray, triangles: np.ndarray,
                point_data: dict[str, np.ndarray] | None = None) -> vtk.vtkPolyData:
    """Triangle surface -> ``vtkPolyData``.

    points: (p, 3) mm (frame unchanged); triangles: (t, 3) point indices;
    point_data: name -> (p,) or (p, c) array, stored as a c-component point array.
    """
    points = np.ascontiguousarray(points, dtype=np.float64)
    triangles = np.ascontiguousarray(triangles, dtype=np.int64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"surface points must have shape (p, 3), got {points.shape}")
    if triangles.ndim != 2 or triangles.shape[1] != 3:
        raise InputError(f"triangles must have shape (t, 3), got {triangles.shape}")
    if triangles.size and (triangles.min() < 0 or triangles.max() >= points.shape[0]):
        raise InputError("triangle indices out of range of the surface points")
    vtk_points = vtk.vtkPoints()
    vtk_points.SetData(numpy_support.numpy_to_vtk(points, deep=True))
    cells = vtk.vtkCellArray()
    offsets = np.arange(0, 3 * triangles.shape[0] + 1, 3, dtype=np.int64)
    cells.SetData(_vtk_id_array(offsets), _vtk_id_array(triangles.ravel()))
    polydata = vtk.vtkPolyData()
    polydata.SetPoints(vtk_points)
    polydata.SetPolys(cells)
    for name, values in (point_data or {}).items():
        values = np.ascontiguousarray(values)
        if values.shape[0] != points.shape[0]:
            raise InputError(f"point field {name!r} has {values.shape[0]} values for {points.shape[0]} points")
        array = numpy_support.numpy_to_vtk(values, deep=True)
        array.SetName(name)
        polydata.GetPointData().AddArray(array)
    return polydata


def from_polydata(polydata: vtk.vtkPolyData) -> tuple[np.ndarray, np.ndarray]:
    """``vtkPolyData`` -> (points (p, 3) float64 in the polydata's frame, LPS mm for the library's
    surfaces, triangles (t, 3) int64).

    Polygons that are not triangles are triangulated first; vertices, lines and strips dropped
    (strips are triangulated).
    """
    polys = polydata.GetPolys()
    offsets = numpy_support.vtk_to_numpy(polys.GetOffsetsArray()) if polys is not None else np.zeros(1)
    needs_triangulation = polydata.GetNumberOfStrips() > 0 or (offsets.size > 1 and np.any(np.diff(offsets) != 3))
    if needs_triangulation:
        triangulate = vtk.vtkTriangleFilter()
        triangulate.SetInputData(polydata)
        triangulate.PassVertsOff()
        triangulate.PassLinesOff()
        triangulate.Update()
        polydata = triangulate.GetOutput()
        polys = polydata.GetPolys()
    if polydata.GetPoints() is None:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    points = numpy_support.vtk_to_numpy(polydata.GetPoints().GetData()).astype(np.float64)
    connectivity = numpy_support.vtk_to_numpy(polys.GetConnectivityArray()).astype(np.int64)
    return points, connectivity.reshape(-1, 3)


def _directed_edges(triangles: np.ndarray) -> np.ndarray:
    t = np.asarray(triangles, dtype=np.int64)
    return np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])


def is_watertight(triangles: np.ndarray) -> bool:
    """True if the triangles (t, 3) form a closed, consistently oriented 2-manifold edge set:
    every undirected edge is shared by exactly two triangles, which traverse it in opposite
    directions (each directed edge occurs once and its reverse occurs once)."""
    triangles = np.asarray(triangles)
    if triangles.size == 0:
        return False
    directed = _directed_edges(triangles)
    n = int(directed.max()) + 1
    keys = np.sort(directed[:, 0] * n + directed[:, 1])
    if np.any(keys[1:] == keys[:-1]):
        return False  # an edge traversed twice in the same direction, or by > 2 triangles
    reverse_key = directed[:, 1] * n + directed[:, 0]
    position = np.searchsorted(keys, reverse_key)  # one sort and a binary search: 3x faster than isin
    return bool(np.all(position < keys.size) and np.all(keys[np.minimum(position, keys.size - 1)] == reverse_key))


def surface_area(points: np.ndarray, triangles: np.ndarray) -> float:
    """Total area (mm^2) of triangles (t, 3) over points (p, 3) mm."""
    p = np.asarray(points, dtype=float)[np.asarray(triangles)]
    return float(0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1).sum())


def enclosed_volume(points: np.ndarray, triangles: np.ndarray) -> float:
    """Signed volume (mm^3) enclosed by a closed surface, by the divergence theorem.

    Positive when the triangle normals point outward.
    """
    p = np.asarray(points, dtype=float)[np.asarray(triangles)]
    return float(np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6.0)


def vertex_normals(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (p, 3), in the frame of ``points``; outward when the
    surface is outward-wound. Vertices in no triangle get (0, 0, 0)."""
    points = np.asarray(points, dtype=float)
    triangles = np.asarray(triangles, dtype=np.int64)
    p = points[triangles]
    face = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])  # |face| = 2 * area
    normals = np.zeros_like(points)
    for corner in range(3):
        np.add.at(normals, triangles[:, corner], face)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)


def _smoothed_indicator(mask: np.ndarray, spacing_kji: np.ndarray, sigma_mm: float,
                        pad: int) -> np.ndarray:
    padded = np.pad(mask.astype(np.float32), pad, mode="constant")
    if sigma_mm > 0:
        padded = ndimage.gaussian_filter(padded, sigma=sigma_mm / spacing_kji, mode="constant")
    return padded


def mask_surface(
    mask: np.ndarray,
    geometry: ImageGeometry,
    size_mm: float | None = None,
    smoothing_iterations: int = 20,
    pass_band: float = 0.05,
    progress: Callable[[float, str], None] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Watertight, outward-wound triangle surface of a boolean mask.

    The mask (k, j, i) is padded, anti-aliased with an isotropic Gaussian of sigma = h / 2 mm
    (h = ``size_mm``, or the largest voxel spacing when ``size_mm`` is None; per-axis sigmas in
    voxels follow the anisotropic spacing), optionally resampled to a spacing of about ``size_mm``
    along each grid axis, contoured at 0.5 with ``vtkFlyingEdges3D``, smoothed with
    ``vtkWindowedSincPolyDataFilter`` (``smoothing_iterations`` = 0 skips it), cleaned and
    reduced to triangles.

    progress: optional progress(fraction, message) callback.

    Returns (points (p, 3) LPS mm, triangles (t, 3) int64) with positive enclosed volume.
    Raises InputError for an empty mask or a shape that does not match the geometry.
    """
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != tuple(geometry.array_shape):
        raise InputError(f"mask shape {mask.shape} does not match the grid (k, j, i) {geometry.array_shape}")
    if not mask.any():
        raise InputError("mask is empty: cannot build a surface; check the segmentation or label value")
    if size_mm is not None and not size_mm > 0:
        raise InputError(f"surface size_mm must be > 0 mm, got {size_mm}")

    report = progress or (lambda fraction, message: None)
    report(0.0, "surface: anti-aliasing the mask")
    spacing_ijk = np.asarray(geometry.spacing, dtype=float)
    h = float(size_mm) if size_mm is not None else float(spacing_ijk.max())
    sigma_mm = h / 2.0
    # Work only on the mask's bounding box (plus a margin) to keep the image small.
    nonzero = np.nonzero(mask)
    lo_kji = np.array([a.min() for a in nonzero])
    hi_kji = np.array([a.max() for a in nonzero]) + 1
    cropped = mask[lo_kji[0]:hi_kji[0], lo_kji[1]:hi_kji[1], lo_kji[2]:hi_kji[2]]
    pad = int(np.ceil(3.0 * sigma_mm / spacing_ijk.min())) + 2
    image = _smoothed_indicator(cropped, spacing_ijk[::-1], sigma_mm, pad)

    return _contour(image, 0.5, 0.0, lo_kji[::-1] - pad, geometry, size_mm, smoothing_iterations, pass_band,
                    report, "mask is too thin for a surface at this size: the smoothed mask never reaches 0.5; "
                    "use a smaller size_mm or a finer segmentation")


def level_set_surface(phi: np.ndarray, geometry: ImageGeometry, size_mm: float, smoothing_iterations: int = 20,
                      pass_band: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Watertight, outward-wound triangle surface {phi = 0} of a level set, triangles ~``size_mm``.

    phi: (k, j, i) mm on ``geometry``, negative inside (``masks.lung_level_set``, whose zero set
    keeps the mask's volume; a blurred mask's 0.5 level shrinks convex parts by ~sigma^2 / radius).
    phi is resampled to about ``size_mm`` along each grid axis (trilinear), contoured with
    ``vtkFlyingEdges3D`` and smoothed as in ``mask_surface``.
    Returns (points (p, 3) LPS mm, triangles (t, 3) int64) with positive enclosed volume.
    """
    phi = np.asarray(phi)
    if phi.shape != tuple(geometry.array_shape):
        raise InputError(f"level set shape {phi.shape} does not match the grid (k, j, i) {geometry.array_shape}")
    inside = phi < 0
    if not inside.any():
        raise InputError("level set has no inside (phi < 0 nowhere): cannot build a surface")
    if not size_mm > 0:
        raise InputError(f"surface size_mm must be > 0 mm, got {size_mm}")
    nonzero = np.nonzero(inside)
    lo_kji = np.maximum(np.array([a.min() for a in nonzero]) - 2, 0)
    hi_kji = np.minimum(np.array([a.max() for a in nonzero]) + 3, phi.shape)
    crop = -phi[lo_kji[0]:hi_kji[0], lo_kji[1]:hi_kji[1], lo_kji[2]:hi_kji[2]].astype(np.float32)
    # outside layers all round, more than one resampling step deep: the last resampled sample
    # along an axis may fall up to a step short of the crop's end, and must still be outside
    pad = int(np.ceil(size_mm / min(geometry.spacing))) + 2
    image = np.pad(crop, pad, mode="constant", constant_values=min(float(crop.min()), -1.0))
    return _contour(image, 0.0, float(image.min()), lo_kji[::-1] - pad, geometry, size_mm, smoothing_iterations,
                    pass_band, lambda fraction, message: None, "level set too thin for a surface at this size: "
                    "use a smaller size_mm")


def _contour(image: np.ndarray, level: float, outside: float, offset_ijk: np.ndarray, geometry: ImageGeometry,
             size_mm: float | None, smoothing_iterations: int, pass_band: float, report, thin_message: str):
    """Contour of ``image`` ((k, j, i), inside > level, grid index = sample index + offset_ijk on
    ``geometry``), resampled to about ``size_mm`` (None: as it is; ``outside`` fills beyond it),
    flying edges, windowed sinc, cleaned; outward-wound (points LPS mm, triangles)."""
    spacing_ijk = np.asarray(geometry.spacing, dtype=float)
    # Optional resampling: new sample n along axis a sits at padded index n * step[a].
    step_ijk = np.ones(3) if size_mm is None else float(size_mm) / spacing_ijk
    if size_mm is not None:
        step_kji = step_ijk[::-1]
        out_shape = tuple(int(np.floor((n - 1) / s)) + 1 for n, s in zip(image.shape, step_kji))
        image = ndimage.affine_transform(image, np.diag(step_kji), output_shape=out_shape, order=1,
                                         mode="constant", cval=outside)

    vtk_spacing = step_ijk * spacing_ijk  # mm between resampled samples along i, j, k
    vtk_image = vtk.vtkImageData()
    vtk_image.SetDimensions(image.shape[2], image.shape[1], image.shape[0])
    vtk_image.SetSpacing(*vtk_spacing)
    vtk_image.SetOrigin(0.0, 0.0, 0.0)
    scalars = numpy_support.numpy_to_vtk(np.ascontiguousarray(image, dtype=np.float32).ravel(), deep=True)
    scalars.SetName("indicator")
    vtk_image.GetPointData().SetScalars(scalars)

    report(0.4, "surface: flying edges")
    contour = vtk.vtkFlyingEdges3D()
    contour.SetInputData(vtk_image)
    contour.SetValue(0, float(level))
    contour.ComputeNormalsOff()
    contour.ComputeGradientsOff()
    contour.ComputeScalarsOff()
    contour.Update()
    surface = contour.GetOutput()
    if surface.GetNumberOfPoints() == 0:
        raise InputError(thin_message)
    if smoothing_iterations > 0:
        report(0.6, "surface: windowed-sinc smoothing")
        smoother = vtk.vtkWindowedSincPolyDataFilter()
        smoother.SetInputData(surface)
        smoother.SetNumberOfIterations(int(smoothing_iterations))
        smoother.SetPassBand(float(pass_band))
        smoother.BoundarySmoothingOff()
        smoother.FeatureEdgeSmoothingOff()
        smoother.NonManifoldSmoothingOn()
        smoother.NormalizeCoordinatesOn()
        smoother.Update()
        surface = smoother.GetOutput()
    clean = vtk.vtkCleanPolyData()
    clean.SetInputData(surface)
    clean.PointMergingOn()
    clean.SetTolerance(0.0)
    clean.Update()
    points_vtk, triangles = from_polydata(clean.GetOutput())
    triangles = triangles[(triangles[:, 0] != triangles[:, 1]) & (triangles[:, 1] != triangles[:, 2])
                          & (triangles[:, 2] != triangles[:, 0])]

    ijk = points_vtk / spacing_ijk + offset_ijk
    points = geometry.index_to_lps(ijk)
    if enclosed_volume(points, triangles) < 0:
        triangles = triangles[:, [0, 2, 1]]
    if not is_watertight(triangles):
        log.warning("mask surface is not watertight (%d triangles); check the mask for one-voxel bridges",
                    triangles.shape[0])
    report(1.0, f"surface: {triangles.shape[0]} triangles")
    return points, triangles
