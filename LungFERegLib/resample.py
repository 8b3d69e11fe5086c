"""Mesh fields onto an image grid, and image fields at world points.

``locate_inside`` (and ``locate_voxels``, its result as dense (k, j, i) arrays) probes the tet mesh
with VTK in the grid's *continuous index frame*: the mesh nodes are mapped to (i, j, k) with
``ImageGeometry.lps_to_index`` and the probe input is an axis-aligned ``vtkImageData`` with unit
spacing covering the mesh's bounding box. The map from LPS to index coordinates is affine, so
containment and barycentric coordinates are the same in both frames, and any direction matrix and
spacing is handled exactly. VTK only finds the containing tet (a probed cell-data array holds the
tet index); the barycentric coordinates are then computed in numpy from that tet, so an affine field
is reproduced to round-off.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping
from typing import Callable

import numpy as np
from scipy.spatial import cKDTree
from scipy import ndimage
from vtkmodules.util import numpy_support

from . import vtk_imports as vtk
from .geometry import ImageGeometry
from .io import InputError
from .mesh import TetMesh, face_neighbours, tet_signed_volumes
from .mesh_io import to_unstructured_grid

#: Probe tolerance in voxel-index units for VTK's search (VTK's tet test itself accepts points up to
#: 1e-3 outside in parametric coordinates; ``locate_inside`` corrects that exactly afterwards).
PROBE_TOLERANCE_INDEX = 1e-7
#: A voxel centre is inside a tet when all its barycentric coordinates are >= -BARYCENTRIC_TOLERANCE.
BARYCENTRIC_TOLERANCE = 1e-9
#: Steps of the face-neighbour walk that moves a point from a tet VTK accepted loosely to its own.
MAX_WALK_STEPS = 16
#: Voxels interpolated at a time in ``mesh_to_grid`` (a clinical grid has ~10^7 inside the lung).
INTERPOLATION_CHUNK = 1_000_000


def _tet_frames(points: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per tet, its first corner (m, 3) and the inverse (m, 3, 3) of its edge matrix (columns
    p1 - p0, p2 - p0, p3 - p0): computed once, so locating millions of voxels costs one small
    matrix-vector product each."""
    corners = points[tets]
    edges = np.transpose(corners[:, 1:] - corners[:, :1], (0, 2, 1))
    volume = np.abs(np.linalg.det(edges))
    solid = volume > 1e-12 * max(float(volume.max()), 1e-300)  # a flat tet holds no voxel centre
    inverse = np.zeros_like(edges)
    inverse[solid] = np.linalg.inv(edges[solid])
    return corners[:, 0], inverse


def _barycentric(frames: tuple[np.ndarray, np.ndarray], tet: np.ndarray, points: np.ndarray,
                 chunk: int = 1_000_000) -> np.ndarray:
    """Barycentric weights (v, 4) of points (v, 3) in the tets ``tet`` (v,) (``_tet_frames``),
    in chunks so that the gathered 3 x 3 inverses stay small."""
    origin, inverse = frames
    weights = np.empty((len(tet), 4))
    for start in range(0, len(tet), chunk):
        part = slice(start, start + chunk)
        local = np.einsum("vij,vj->vi", inverse[tet[part]], points[part] - origin[tet[part]])
        weights[part, 0] = 1.0 - local.sum(axis=1)
        weights[part, 1:] = local
    return weights


def _check_mesh(mesh: TetMesh) -> None:
    if mesh.points.ndim != 2 or mesh.points.shape[1] != 3 or mesh.tets.ndim != 2 or mesh.tets.shape[1] != 4:
        raise InputError(f"mesh must have points (n, 3) and tets (m, 4), got {mesh.points.shape} and {mesh.tets.shape}")
    if mesh.n_tets == 0:
        raise InputError("mesh has no tetrahedra")


def locate_points(mesh: TetMesh, points: np.ndarray, candidates: int = 32, chunk: int = 2_000_000,
                  tolerance: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    """The tet (l,) containing each point (l, 3) (LPS mm, the mesh's frame), -1 for points outside
    the mesh, and the barycentric weights (l, 4) in it (in the nearest tet for points outside).
    Each point is tried in the tets of its ``candidates`` nearest centroids; points found in none
    of them (outside, or in a large tet of a graded mesh) are tried against every tet, about
    ``chunk`` point-tet pairs at a time."""
    _check_mesh(mesh)
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    frames = _tet_frames(mesh.points, mesh.tets)

    def best_of(tets: np.ndarray, where: np.ndarray):  # (l, k) candidate tets of points (l, 3)
        weights = _barycentric(frames, tets.ravel(), np.repeat(where, tets.shape[1], axis=0)).reshape(*tets.shape, 4)
        pick = np.argmax(weights.min(axis=2), axis=1)
        rows = np.arange(len(where))
        return tets[rows, pick], weights[rows, pick]

    k = min(candidates, mesh.n_tets)
    _, near = cKDTree(mesh.points[mesh.tets].mean(axis=1)).query(points, k=k)
    tet, weights = best_of(np.asarray(near).reshape(len(points), k), points)
    missed = np.flatnonzero(weights.min(axis=1) < -tolerance)
    step = max(1, chunk // max(1, len(missed)))  # about ``chunk`` point-tet pairs at a time
    for start in range(0, mesh.n_tets, step) if len(missed) else ():
        block = np.arange(start, min(start + step, mesh.n_tets))
        found_tet, found = best_of(np.broadcast_to(block, (len(missed), len(block))), points[missed])
        better = found.min(axis=1) > weights[missed].min(axis=1)
        tet[missed[better]], weights[missed[better]] = found_tet[better], found[better]
    inside = weights.min(axis=1) >= -tolerance
    return np.where(inside, tet, -1), weights


def locate_inside(mesh: TetMesh, geometry: ImageGeometry) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Voxel centres inside the mesh (points LPS mm, like the geometry), compactly: (flat voxel
    index (v,) into the (k, j, i) grid, containing tet (v,), barycentric weights (v, 4))."""
    _check_mesh(mesh)
    empty = (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros((0, 4)))
    ijk_nodes = geometry.lps_to_index(mesh.points)
    size = np.asarray(geometry.size)
    lo = np.maximum(np.ceil(ijk_nodes.min(axis=0) - PROBE_TOLERANCE_INDEX), 0).astype(int)
    hi = np.minimum(np.floor(ijk_nodes.max(axis=0) + PROBE_TOLERANCE_INDEX), size - 1).astype(int)
    if np.any(hi < lo):
        return empty  # the mesh misses the grid

    # Probe only the voxel box around the mesh, in index coordinates (axis-aligned, unit spacing).
    probe_grid = vtk.vtkImageData()
    probe_grid.SetOrigin(*lo.astype(float))
    probe_grid.SetSpacing(1.0, 1.0, 1.0)
    probe_grid.SetDimensions(*(hi - lo + 1))
    source = to_unstructured_grid(ijk_nodes, mesh.tets)
    ids = numpy_support.numpy_to_vtk(np.arange(mesh.n_tets, dtype=np.float64), deep=True)
    ids.SetName("tet_index")
    source.GetCellData().AddArray(ids)

    probe = vtk.vtkProbeFilter()
    probe.SetInputData(probe_grid)
    probe.SetSourceData(source)
    if vtk.vtkVersion.GetVTKMajorVersion() * 100 + vtk.vtkVersion.GetVTKMinorVersion() >= 907:
        probe.SetCellLocator(vtk.vtkStaticCellLocator())
    else:
        probe.SetCellLocatorPrototype(vtk.vtkStaticCellLocator())
    probe.ComputeToleranceOff()
    probe.SetTolerance(PROBE_TOLERANCE_INDEX)
    probe.SetValidPointMaskArrayName("valid")
    probe.Update()
    out = probe.GetOutput().GetPointData()
    valid = np.flatnonzero(numpy_support.vtk_to_numpy(out.GetArray("valid")))
    tid = np.rint(numpy_support.vtk_to_numpy(out.GetArray("tet_index"))[valid]).astype(np.int64)
    box_shape = tuple((hi - lo + 1)[::-1])  # (k, j, i) of the probed box; VTK runs i fastest
    k, j, i = np.unravel_index(valid, box_shape)
    ijk = np.stack([i, j, k], axis=1) + lo

    # Exact barycentric coordinates in the tet VTK found. VTK accepts points up to 1e-3 outside a
    # tet (parametric), so walk points with a negative weight across the face opposite their most
    # negative weight: into the right neighbour, or out of the mesh at a boundary face.
    frames = _tet_frames(ijk_nodes, mesh.tets)
    weights = _barycentric(frames, tid, ijk)
    loose = np.flatnonzero(weights.min(axis=1) < -BARYCENTRIC_TOLERANCE)  # only these are re-checked
    neighbours = face_neighbours(mesh.tets) if loose.size else None
    for _ in range(MAX_WALK_STEPS):
        if loose.size == 0:
            break
        tid[loose] = neighbours[tid[loose], np.argmin(weights[loose], axis=1)]
        moved = loose[tid[loose] >= 0]
        weights[moved] = _barycentric(frames, tid[moved], ijk[moved])
        loose = moved[weights[moved].min(axis=1) < -BARYCENTRIC_TOLERANCE]
    keep = tid >= 0
    flat = np.ravel_multi_index((ijk[keep, 2], ijk[keep, 1], ijk[keep, 0]), tuple(geometry.array_shape))
    return flat, tid[keep], weights[keep]


def locate_voxels(mesh: TetMesh, geometry: ImageGeometry) -> tuple[np.ndarray, np.ndarray]:
    """Containing tet and barycentric coordinates of every voxel centre of a grid.

    mesh: tets in LPS mm; geometry: the grid (any direction, anisotropic spacing).
    Returns (tet_index (k, j, i) int64, -1 for voxel centres outside the mesh;
    barycentric (k, j, i, 4) float64 weights of the tet's 4 nodes, 0 outside).
    A voxel centre on a face shared by two tets gets one of them (same interpolated values).
    """
    shape = tuple(geometry.array_shape)
    flat, tid, weights = locate_inside(mesh, geometry)
    tet_index = np.full(shape, -1, dtype=np.int64)
    barycentric = np.zeros(shape + (4,))
    tet_index.reshape(-1)[flat] = tid
    barycentric.reshape(-1, 4)[flat] = weights
    return tet_index, barycentric


class GriddedCellFields(Mapping):
    """Per-tet fields on a grid, kept compact: name -> (k, j, i) volume, built when asked for.

    A clinical CT grid has about 10^8 voxels, so 17 strain volumes held at once would take 7 GB;
    this mapping keeps the containing tet of each inside voxel instead and builds one volume per
    lookup (0 outside the mesh, ``dtype``). ``inside_values(name)`` gives the values of the inside
    voxels only, (v,) in the order of ``flat``, without building the volume. Read-only."""

    def __init__(self, shape: tuple[int, int, int], flat: np.ndarray, tet_of_voxel: np.ndarray,
                 fields: dict[str, np.ndarray], dtype: type = np.float64) -> None:
        self.shape, self.flat, self.tet_of_voxel, self.dtype = tuple(shape), flat, tet_of_voxel, dtype
        self._fields = {name: np.asarray(values) for name, values in fields.items()}

    def inside_values(self, name: str, step: int = 1) -> np.ndarray:
        """(v,) or (v, c) values of field ``name`` at the inside voxels (flat order); with ``step``
        only at every step-th of them (a systematic sample, for statistics that need no more)."""
        return self._values_at(name, slice(None, None, step))

    def _values_at(self, name: str, rows: np.ndarray | slice) -> np.ndarray:
        """Field ``name`` at the inside voxels ``rows`` (indices into ``flat``, or a slice of it):
        their tets' values."""
        return self._fields[name][self.tet_of_voxel[rows]].astype(self.dtype, copy=False)

    def __getitem__(self, name: str) -> np.ndarray:
        return self._scattered(self.inside_values(name), self.flat, self.shape)

    def _scattered(self, values: np.ndarray, flat: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
        """values (v[, c]) placed at the flat indices ``flat`` of a zero array of ``shape`` (+ c)."""
        grid = np.zeros(tuple(shape) + values.shape[1:], dtype=self.dtype)
        grid.reshape((-1,) + values.shape[1:])[flat] = values
        return grid

    def plane(self, axis: int, index: int, names: Iterable[str]) -> dict[str, np.ndarray]:
        """Fields ``names`` on one grid plane, without building their volumes: name -> the plane
        ``index`` of numpy axis ``axis`` (0 = k, 1 = j, 2 = i) of ``self[name]``, a 2-D array over
        the two other axes in (k, j, i) order (0 outside the mesh)."""
        strides = (self.shape[1] * self.shape[2], self.shape[2], 1)
        on = (self.flat // strides[axis]) % self.shape[axis] == index
        coordinates = np.unravel_index(self.flat[on], self.shape)
        rest = [a for a in range(3) if a != axis]
        plane_shape = (self.shape[rest[0]], self.shape[rest[1]])
        plane_flat = np.ravel_multi_index((coordinates[rest[0]], coordinates[rest[1]]), plane_shape)
        rows = np.flatnonzero(on)
        return {name: self._scattered(self._values_at(name, rows), plane_flat, plane_shape) for name in names}

    def __iter__(self) -> Iterator[str]:
        return iter(self._fields)

    def __len__(self) -> int:
        return len(self._fields)


class GriddedNodeFields(GriddedCellFields):
    """Per-node fields on a grid, kept compact like ``GriddedCellFields`` (same interface): each
    inside voxel keeps its containing tet and barycentric weights, and a lookup interpolates the
    field's node values linearly there. ``gridded_cell_fields(..., recover=True)`` makes one from
    per-tet fields."""

    def __init__(self, shape: tuple[int, int, int], flat: np.ndarray, tet_of_voxel: np.ndarray, weights: np.ndarray,
                 tets: np.ndarray, fields: dict[str, np.ndarray], dtype: type = np.float64) -> None:
        super().__init__(shape, flat, tet_of_voxel, fields, dtype)
        self.weights, self.tets = np.asarray(weights, dtype=np.float32), np.asarray(tets)

    def _values_at(self, name: str, rows: np.ndarray | slice) -> np.ndarray:
        values, tets, weights = self._fields[name], self.tet_of_voxel[rows], self.weights[rows]
        out = np.empty((len(tets),) + values.shape[1:], dtype=self.dtype)
        for start in range(0, len(tets), INTERPOLATION_CHUNK):  # bounds the (v, 4, c) gather
            part = slice(start, start + INTERPOLATION_CHUNK)
            out[part] = np.einsum("va,va...->v...", weights[part].astype(float), values[self.tets[tets[part]]])
        return out


def nodal_average(mesh: TetMesh, cell_values: np.ndarray, volumes: np.ndarray | None = None) -> np.ndarray:
    """Node values (n,) or (n, c) of per-tet values (m,) or (m, c): at each node, the average over
    the tets that share it, weighted by their volumes (the lumped L2 projection of the piecewise
    constant field onto linear ones). Exact for a constant field; for the element strain of a
    smooth displacement it is a recovered strain, of second order inside a regular mesh where the
    element values are of first order. Inverted tets count by their |volume|. volumes: the tets'
    |volumes| (m,) mm^3 when already at hand (several fields of one mesh)."""
    values = np.asarray(cell_values, dtype=float)
    volume = np.abs(tet_signed_volumes(mesh.points, mesh.tets)) if volumes is None else volumes
    nodes = mesh.tets.ravel()
    total = np.bincount(nodes, weights=np.repeat(volume, 4), minlength=mesh.n_nodes)
    columns = values.reshape(len(values), -1)
    averaged = np.column_stack([np.bincount(nodes, weights=np.repeat(volume * column, 4), minlength=mesh.n_nodes)
                                for column in columns.T]) / np.where(total > 0, total, 1.0)[:, None]
    return averaged.reshape((mesh.n_nodes,) + values.shape[1:])


def gridded_cell_fields(mesh: TetMesh, shape: tuple[int, int, int], flat: np.ndarray, tet: np.ndarray,
                        weights: np.ndarray, fields: dict[str, np.ndarray], dtype: type = np.float64,
                        recover: bool = False) -> GriddedCellFields:
    """Per-tet ``fields`` (name -> (m,) or (m, c)) on a grid of ``shape`` at the inside voxels of
    ``locate_inside`` (flat index, containing tet, weights): each voxel its tet's value, or with
    ``recover`` the fields' ``nodal_average`` interpolated linearly (``GriddedNodeFields``)."""
    if not recover:
        return GriddedCellFields(shape, flat, tet, fields, dtype)
    volumes = np.abs(tet_signed_volumes(mesh.points, mesh.tets))
    return GriddedNodeFields(shape, flat, tet, weights, mesh.tets,
                             {name: nodal_average(mesh, values, volumes) for name, values in fields.items()}, dtype)


def interpolate_inside(mesh: TetMesh, values: np.ndarray, shape: tuple[int, int, int], flat: np.ndarray,
                       tet: np.ndarray, weights: np.ndarray, dtype: type = np.float64) -> np.ndarray:
    """Node values (n,) or (n, c) (vectors in LPS, like the mesh) on a (k, j, i[, c]) grid of
    ``shape``: barycentric interpolation at the inside voxels of ``locate_inside`` (flat index,
    containing tet, weights), 0 elsewhere."""
    values = np.asarray(values, dtype=float)
    grid = np.zeros(tuple(shape) + values.shape[1:], dtype=dtype)
    target = grid.reshape((-1,) + values.shape[1:])
    for start in range(0, len(tet), INTERPOLATION_CHUNK):  # bounds the (v, 4, c) gather
        part = slice(start, start + INTERPOLATION_CHUNK)
        target[flat[part]] = np.einsum("va,va...->v...", weights[part], values[mesh.tets[tet[part]]])
    return grid


def mesh_to_grid(
    mesh: TetMesh,
    geometry: ImageGeometry,
    point_fields: dict[str, np.ndarray] | None = None,
    cell_fields: dict[str, np.ndarray] | None = None,
    progress: Callable[[float, str], None] | None = None,
    cell_dtype: type = np.float64,
    point_dtype: type = np.float64,
    recover_cell_fields: bool = False,
    located: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, dict[str, np.ndarray], GriddedCellFields]:
    """Resample mesh fields onto the voxel centres of a grid (mesh points and vector fields in LPS
    mm, like the geometry; arrays returned in (k, j, i[, c]) order).

    point_fields: name -> (n,) or (n, c) node values (e.g. displacement (n, 3) mm), interpolated
    linearly inside the containing tet (barycentric, exact for P1 fields).
    cell_fields: name -> (m,) or (m, c) per-tet values (e.g. strain), the containing tet's value;
    with ``recover_cell_fields``, their ``nodal_average`` interpolated linearly instead (smooth).
    progress: optional progress(fraction, message) callback. cell_dtype / point_dtype: dtypes of
    the gridded fields (float32 halves their memory). located: ``locate_inside(mesh, geometry)``
    when the caller already has it (it is most of this function's time).
    Returns (inside (k, j, i) bool, point fields name -> (k, j, i[, c]) arrays, cell fields as a
    ``GriddedCellFields`` (or ``GriddedNodeFields``) mapping name -> (k, j, i[, c]), each volume
    built when looked up); every gridded value is 0 outside the mesh.
    """
    report = progress or (lambda fraction, message: None)
    _check_mesh(mesh)
    point_fields = point_fields or {}
    cell_fields = cell_fields or {}
    for name, values in point_fields.items():
        if np.shape(values)[0] != mesh.n_nodes:
            raise InputError(f"point field {name!r} has {np.shape(values)[0]} rows for {mesh.n_nodes} mesh nodes")
    for name, values in cell_fields.items():
        if np.shape(values)[0] != mesh.n_tets:
            raise InputError(f"cell field {name!r} has {np.shape(values)[0]} rows for {mesh.n_tets} tets")
    report(0.0, "resampling: locating voxel centres in the mesh")
    flat, tid, weights = locate_inside(mesh, geometry) if located is None else located
    report(0.7, "resampling: interpolating fields")
    shape = tuple(geometry.array_shape)
    inside = np.zeros(shape, dtype=bool)
    inside.reshape(-1)[flat] = True
    gridded_points = {name: interpolate_inside(mesh, values, shape, flat, tid, weights, point_dtype)
                      for name, values in point_fields.items()}
    gridded_cells = gridded_cell_fields(mesh, shape, flat, tid, weights, cell_fields, cell_dtype, recover_cell_fields)
    report(1.0, f"resampling: {int(inside.sum())} voxels inside the mesh")
    return inside, gridded_points, gridded_cells


def fill_outside_nearest(values: np.ndarray, inside: np.ndarray,
                         geometry: ImageGeometry | tuple[float, float, float] | None = None,
                         box_margin: int | None = None) -> np.ndarray:
    """Give every outside voxel the value of the nearest inside voxel (Euclidean, in mm).

    values: (k, j, i) or (k, j, i, c); inside: (k, j, i) bool; geometry: the grid, or just its
    spacing (si, sj, sk) mm in ``ImageGeometry.spacing`` order (None: isotropic voxels).
    Inside voxels keep their values; among equidistant inside voxels one is picked arbitrarily.
    box_margin: when given, the nearest inside voxel is found exactly only within the bounding box
    of the inside voxels widened by this many voxels, and beyond it each voxel takes the value of
    the box voxel nearest to it along the grid axes (edge padding): the distance transform then
    covers the lung's box instead of a whole CT field of view.
    Returns a new array of the same shape.
    """
    values = np.asarray(values)
    inside = np.asarray(inside, dtype=bool)
    if values.shape[:3] != inside.shape:
        raise InputError(f"values shape {values.shape} does not match the inside mask {inside.shape}")
    if not inside.any():
        raise InputError("no inside voxels to fill from: the mesh does not overlap the output grid")
    spacing = geometry.spacing if isinstance(geometry, ImageGeometry) else geometry
    sampling = None if spacing is None else tuple(float(s) for s in spacing)[::-1]
    if box_margin is not None:
        occupied = [np.flatnonzero(inside.any(axis=tuple(a for a in range(3) if a != axis))) for axis in range(3)]
        lo = [max(int(o[0]) - box_margin, 0) for o in occupied]
        hi = [min(int(o[-1]) + 1 + box_margin, n) for o, n in zip(occupied, inside.shape)]
        box = tuple(slice(a, b) for a, b in zip(lo, hi))
        filled = fill_outside_nearest(values[box], inside[box], spacing)
        pads = [(a, n - b) for a, b, n in zip(lo, hi, inside.shape)] + [(0, 0)] * (values.ndim - 3)
        return np.pad(filled, pads, mode="edge")
    nearest = ndimage.distance_transform_edt(~inside, sampling=sampling, return_distances=False,
                                             return_indices=True)
    return values[nearest[0], nearest[1], nearest[2]]


def sample_field(field: np.ndarray, geometry: ImageGeometry, points_lps: np.ndarray, order: int = 1,
                 outside: str = "nan") -> np.ndarray:
    """Interpolate a grid field at world points.

    field: (k, j, i) scalar or (k, j, i, c) vector image on ``geometry``; points_lps: (n, 3) mm.
    order: spline order (1 = trilinear, 0 = nearest voxel, 3 = cubic).
    outside: points beyond the outermost voxel centres get NaN (``"nan"``, default) or the value
    at the nearest point of the grid (``"nearest"``, i.e. edge values extended).
    Returns (n,) for a scalar field, (n, c) for a vector field. A trilinear read (order 1) reads
    only the block of voxels around the points, so a few points on a clinical grid do not copy it.
    """
    field = np.asarray(field)
    if field.shape[:3] != tuple(geometry.array_shape):
        raise InputError(f"field shape {field.shape} does not match the grid (k, j, i) {geometry.array_shape}")
    if outside not in ("nan", "nearest"):
        raise InputError(f"outside must be 'nan' or 'nearest', got {outside!r}")
    points_lps = np.asarray(points_lps, dtype=float)
    if points_lps.ndim != 2 or points_lps.shape[1] != 3:
        raise InputError(f"points must have shape (n, 3), got {points_lps.shape}")
    ijk = geometry.lps_to_index(points_lps)
    block, coords = field, ijk[:, ::-1].T  # (3, n) in (k, j, i) order
    if order == 1 and len(points_lps):  # edge values beyond the grid either way (mode "nearest")
        size = np.asarray(geometry.size)
        clipped = np.clip(ijk, 0.0, size - 1.0)
        lo = np.floor(clipped.min(axis=0)).astype(np.int64)
        hi = np.minimum(np.floor(clipped.max(axis=0)).astype(np.int64) + 2, size)
        block, coords = field[lo[2]:hi[2], lo[1]:hi[1], lo[0]:hi[0]], (clipped - lo)[:, ::-1].T
    vector = field.ndim == 4
    channels = [block[..., c] for c in range(field.shape[3])] if vector else [block]
    sampled = np.stack([
        ndimage.map_coordinates(np.asarray(ch, dtype=float), coords, order=order, mode="nearest")
        for ch in channels
    ], axis=1)
    if outside == "nan":
        tol = 1e-9
        beyond = np.any((ijk < -tol) | (ijk > np.asarray(geometry.size) - 1 + tol), axis=1)
        sampled[beyond] = np.nan
    return sampled if vector else sampled[:, 0]
