"""The one place where Slicer's conventions (RAS, IJK-to-RAS matrices, grid transforms, table
columns, node names) meet the library's (LPS, ``ImageGeometry``). Node-free and Slicer-free: it
never imports slicer, qt or ctk, so pytest checks every conversion the Slicer module relies on.

Frames: Slicer holds everything in memory in RAS; the library works in LPS. RAS = diag(-1, -1, 1)
LPS for points and vectors; for symmetric tensors only the xz and yz components change sign.
Arrays on image grids are numpy (k, j, i[, 3]) as ``slicer.util.arrayFromVolume`` gives them.

The VTK builders at the end import vtk lazily (VTK is bundled with Slicer and a library
dependency); they create plain VTK data objects, never MRML nodes.
"""

from __future__ import annotations

import importlib.metadata
import math
import re
from dataclasses import dataclass
from typing import Any, Iterable

import numpy as np

from .geometry import ImageGeometry, lps_to_ras_points, ras_matrix_to_geometry, ras_to_lps_points
from .io import InputError

#: Order of the strain outputs as the library names them (strain.strain_measures).
STRAIN_OUTPUTS = ("xx", "yy", "zz", "xy", "xz", "yz", "J", "e1", "e2", "e3",
                  "E_xx", "E_yy", "E_zz", "E_xy", "E_xz", "E_yz")

_FLIPPED_COMPONENTS = ("xz", "yz")

#: Suffix of a summary key -> unit shown in the table (checked in this order, so a longer suffix
#: comes before the shorter one it ends with).
_UNIT_SUFFIXES = (
    ("_kpa_per_mm", "kPa/mm"), ("_hu", "HU"), ("_uj", "uJ"),
    ("_mm3", "mm^3"), ("_mm2", "mm^2"), ("_mm", "mm"), ("_kpa", "kPa"), ("_pa", "Pa"),
    ("_percent", "%"), ("_pct", "%"), ("_deg", "deg"), ("_ms", "ms"), ("_s", "s"),
    ("_ml", "mL"), ("_cm3", "cm^3"),
)


# --- geometry: IJK-to-RAS <-> ImageGeometry ------------------------------------------------------

def geometry_from_ijk_to_ras(matrix: np.ndarray, array_shape_kji: tuple[int, int, int]) -> ImageGeometry:
    """Slicer's IJK-to-RAS 4x4 matrix (``node.GetIJKToRASMatrix``) and the numpy shape (nk, nj, ni)
    of ``arrayFromVolume`` -> LPS ``ImageGeometry`` (origin mm, spacing mm, unit direction columns).
    """
    m = np.asarray(matrix, dtype=float)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise InputError(f"IJK-to-RAS matrix must be a finite 4x4 array, got shape {m.shape}; "
                         "pass node.GetIJKToRASMatrix() converted with slicer.util.arrayFromVTKMatrix")
    shape = tuple(int(n) for n in array_shape_kji)
    if len(shape) != 3 or min(shape) < 1:
        raise InputError(f"array shape must be (nk, nj, ni) with positive sizes, got {array_shape_kji}")
    a = m[:3, :3]
    spacing = np.linalg.norm(a, axis=0)
    if np.any(spacing <= 0) or abs(np.linalg.det(a)) < 1e-12 * np.prod(spacing):
        raise InputError("IJK-to-RAS matrix is singular (zero spacing or parallel axes); "
                         "fix the volume's spacing/directions in the Volumes module")
    direction = a / spacing
    if not np.allclose(direction.T @ direction, np.eye(3), atol=1e-4):
        raise InputError("IJK-to-RAS axes are not orthogonal (sheared grid); resample the volume "
                         "onto an orthogonal grid first")
    return ras_matrix_to_geometry(m, (shape[2], shape[1], shape[0]))


def ijk_to_ras_from_geometry(geometry: ImageGeometry) -> np.ndarray:
    """LPS ``ImageGeometry`` -> 4x4 IJK-to-RAS matrix for ``addVolumeFromArray`` / ``SetIJKToRASMatrix``."""
    return geometry.index_to_ras_matrix()


def voxel_centres_ras(geometry: ImageGeometry, k_start: int = 0, k_stop: int | None = None) -> np.ndarray:
    """RAS positions (mm) of the voxel centres of slices ``k_start:k_stop`` (default: all), shape
    (n, 3), in numpy (k, j, i) order."""
    nk, nj, ni = geometry.array_shape
    k, j, i = np.meshgrid(np.arange(k_start, nk if k_stop is None else k_stop), np.arange(nj), np.arange(ni),
                          indexing="ij")
    return lps_to_ras_points(geometry.index_to_lps(np.stack([i.ravel(), j.ravel(), k.ravel()], axis=1)))


def k_slabs(geometry: ImageGeometry, max_voxels: int = 2_000_000) -> list[tuple[int, int]]:
    """(k_start, k_stop) ranges of whole slices with at most ``max_voxels`` voxels each (at least
    one slice), to process a clinical grid (~1e8 voxels) piece by piece with progress between."""
    nk, nj, ni = geometry.array_shape
    step = max(1, max_voxels // (nj * ni))
    return [(k, min(k + step, nk)) for k in range(0, nk, step)]


# --- points, vectors, tensors ----------------------------------------------------------------------

def points_lps_to_ras(points: np.ndarray) -> np.ndarray:
    """Points or vectors (..., 3) LPS mm -> RAS mm (negate x and y). Returns a new float array."""
    return lps_to_ras_points(points)


def points_ras_to_lps(points: np.ndarray) -> np.ndarray:
    """Points or vectors (..., 3) RAS mm -> LPS mm (negate x and y). Returns a new float array."""
    return ras_to_lps_points(points)


def _is_flipped_component(name: str) -> bool:
    base = name.split("_")[-1]
    return base in _FLIPPED_COMPONENTS


def strain_to_ras(strain: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Strain outputs keyed as the library names them (xx..yz, E_xx..E_yz, J, e1..e3) from LPS to
    RAS axes: the xz and yz components (also E_xz, E_yz) change sign; diagonal and xy components,
    J and principal strains are frame invariants under diag(-1, -1, 1). Works for any array shape;
    its own inverse."""
    return {name: (-np.asarray(value) if _is_flipped_component(name) else value)
            for name, value in strain.items()}


strain_to_lps = strain_to_ras


def strain_component_ras(strain: dict[str, np.ndarray], name: str) -> np.ndarray:
    """One strain output in RAS axes as a new float32 array (for one output volume at a time:
    on a clinical grid each component is ~0.4 GB in float32, all of them at once several GB)."""
    values = np.asarray(strain[name], dtype=np.float32)
    return np.negative(values) if _is_flipped_component(name) else values.copy()


# --- grid transform (vtkOrientedGridTransform) -----------------------------------------------------

@dataclass(frozen=True)
class GridTransformArrays:
    """Everything a Slicer ``vtkOrientedGridTransform`` needs, in RAS.

    origin_ras: RAS position (mm) of grid voxel (0, 0, 0). spacing: (si, sj, sk) mm.
    direction_ras: 3x3, columns are the RAS directions of the i, j, k axes (``SetGridDirectionMatrix``).
    dimensions: (ni, nj, nk) for ``vtkImageData.SetDimensions``.
    vectors_ras: (nk, nj, ni, 3) float64 RAS displacement, the layout of ``arrayFromGridTransform``.
    """

    origin_ras: tuple[float, float, float]
    spacing: tuple[float, float, float]
    direction_ras: np.ndarray
    dimensions: tuple[int, int, int]
    vectors_ras: np.ndarray

    def direction_matrix4(self) -> np.ndarray:
        """4x4 homogeneous form of ``direction_ras`` (for ``slicer.util.vtkMatrixFromArray``)."""
        m = np.eye(4)
        m[:3, :3] = self.direction_ras
        return m


def displacement_lps_to_grid_transform_ras(u_lps: np.ndarray, dtype=np.float64) -> np.ndarray:
    """Displacement field (k, j, i, 3) of LPS vectors (mm) -> the same field as RAS vectors, C-contiguous
    ``dtype`` (float64 or float32: Slicer's grid transforms interpolate and save both), ready to
    copy into ``arrayFromGridTransform(node)``."""
    u = np.asarray(u_lps)
    if u.ndim != 4 or u.shape[-1] != 3:
        raise InputError(f"displacement field must have shape (k, j, i, 3), got {u.shape}")
    out = np.array(u, dtype=dtype, order="C")  # one copy in the output type, flipped in place
    out[..., :2] *= -1
    return out


def grid_direction_ras(geometry: ImageGeometry) -> np.ndarray:
    """3x3 RAS direction matrix of a grid (columns: i, j, k axes), for ``SetGridDirectionMatrix``."""
    return np.diag([-1.0, -1.0, 1.0]) @ geometry.direction_matrix


def grid_origin_ras(geometry: ImageGeometry) -> tuple[float, float, float]:
    """RAS position (mm) of voxel (0, 0, 0) of a grid."""
    o = lps_to_ras_points(np.asarray(geometry.origin, dtype=float))
    return tuple(float(v) for v in o)


def grid_transform_ras(u_lps: np.ndarray, geometry: ImageGeometry, dtype=np.float64) -> GridTransformArrays:
    """Lagrangian EE displacement u (k, j, i, 3) LPS mm on ``geometry`` -> the arrays of a Slicer
    grid transform whose *from-parent* ("resampling") direction maps EE points X to X + u(X).
    ``dtype`` float32 halves the transform's memory (12 bytes per voxel)."""
    vectors = displacement_lps_to_grid_transform_ras(u_lps, dtype)
    if tuple(vectors.shape[:3]) != geometry.array_shape:
        raise InputError(f"displacement field shape {vectors.shape[:3]} does not match the grid "
                         f"(k, j, i) {geometry.array_shape}")
    return GridTransformArrays(
        origin_ras=grid_origin_ras(geometry),
        spacing=tuple(float(s) for s in geometry.spacing),
        direction_ras=grid_direction_ras(geometry),
        dimensions=tuple(int(n) for n in geometry.size),
        vectors_ras=vectors,
    )


def apply_grid_transform_ras(points_ras: np.ndarray, grid: GridTransformArrays) -> np.ndarray:
    """What ``vtkOrientedGridTransform.TransformPoint`` computes, in numpy: p + u(p) with u
    trilinearly interpolated at grid index inv(direction @ diag(spacing)) (p - origin).
    points_ras (n, 3) mm -> (n, 3) mm. Points outside the grid get the nearest edge value."""
    from scipy.ndimage import map_coordinates

    p = np.atleast_2d(np.asarray(points_ras, dtype=float))
    a = grid.direction_ras @ np.diag(grid.spacing)
    ijk = (p - np.asarray(grid.origin_ras)) @ np.linalg.inv(a).T
    coords = ijk[:, ::-1].T  # array axes (k, j, i)
    u = np.stack([map_coordinates(grid.vectors_ras[..., c], coords, order=1, mode="nearest")
                  for c in range(3)], axis=-1)
    return p + u


def displacement_from_mapped_points_ras(mapped_ras: np.ndarray, geometry: ImageGeometry) -> np.ndarray:
    """Images (n, 3) RAS mm of the voxel centres of ``geometry`` (in ``voxel_centres_ras`` order)
    under a transform -> displacement field u (k, j, i, 3) in LPS mm (u = T(X) - X)."""
    mapped = np.asarray(mapped_ras, dtype=float)
    n = int(np.prod(geometry.array_shape))
    if mapped.shape != (n, 3):
        raise InputError(f"expected {n} mapped points (one per voxel), got shape {mapped.shape}")
    u_ras = mapped - voxel_centres_ras(geometry)
    return ras_to_lps_points(u_ras).reshape(*geometry.array_shape, 3)


# --- markups -> fixed region ---------------------------------------------------------------------

def markups_ras_to_fixed_mask(points_ras: np.ndarray, radius_mm: float, geometry: ImageGeometry) -> np.ndarray:
    """Boolean mask (k, j, i) of the voxels whose centre lies within ``radius_mm`` of any of the
    markup points (n, 3) RAS mm (a fixed airway/hilum region picked with markups)."""
    pts = np.asarray(points_ras, dtype=float).reshape(-1, 3)
    if pts.shape[0] == 0:
        raise InputError("the fixed-region markups node has no control points; place at least one "
                         "point on the hilum/airway, or clear the markups selection")
    if not np.all(np.isfinite(pts)):
        raise InputError("the fixed-region markups contain undefined (NaN) points; remove them")
    if not radius_mm > 0:
        raise InputError(f"fixed-region radius must be > 0 mm, got {radius_mm}")
    pts_lps = ras_to_lps_points(pts)
    mask = np.zeros(geometry.array_shape, dtype=bool)
    # Candidate voxels: the index box around each point (a world sphere of radius r spans r / s_a
    # voxels along index axis a for an orthonormal direction matrix).
    ijk = geometry.lps_to_index(pts_lps)
    margin = np.ceil(radius_mm / np.asarray(geometry.spacing)) + 1
    size = np.asarray(geometry.size)
    lo = np.clip(np.floor(ijk.min(axis=0) - margin), 0, size).astype(int)
    hi = np.clip(np.ceil(ijk.max(axis=0) + margin) + 1, 0, size).astype(int)
    if np.any(hi <= lo):
        return mask
    k, j, i = np.meshgrid(np.arange(lo[2], hi[2]), np.arange(lo[1], hi[1]), np.arange(lo[0], hi[0]),
                          indexing="ij")
    box_ijk = np.stack([i.ravel(), j.ravel(), k.ravel()], axis=-1)
    from scipy.spatial import cKDTree  # lazily: this module is imported at every Slicer start

    distance, _ = cKDTree(pts_lps).query(geometry.index_to_lps(box_ijk), k=1)
    inside = distance <= radius_mm
    mask[k.ravel()[inside], j.ravel()[inside], i.ravel()[inside]] = True
    return mask


# --- landmarks from markups and back ----------------------------------------------------------------

def landmarks_from_markups_ras(points_ras: np.ndarray, labels: list[str], name: str,
                               defined: list[bool] | None = None):
    """One markups point list (control points (l, 3) world RAS mm, their labels, whether each
    position is defined) -> ``landmarks.Landmarks`` in LPS mm with weights 1, named ``name`` in
    messages. InputError, worded for the GUI, for an empty list, an unplaced or non-finite point,
    or two identical points."""
    from .landmarks import Landmarks

    pts = np.asarray(points_ras, dtype=float).reshape(-1, 3)
    if len(labels) != len(pts):
        raise ValueError("one label per control point")
    if not len(pts):
        raise InputError(f"the landmark list '{name}' has no control points; place the points or clear the selection")
    bad = [l for l in range(len(pts)) if not np.all(np.isfinite(pts[l])) or (defined is not None and not defined[l])]
    if bad:
        raise InputError(f"the landmark list '{name}': point {bad[0] + 1} ({labels[bad[0]]}) has no position; "
                         "place it or delete it")
    unique, counts = np.unique(pts, axis=0, return_counts=True)
    if np.any(counts > 1):
        twice = np.flatnonzero(np.all(pts == unique[counts > 1][0], axis=1))
        raise InputError(f"the landmark list '{name}': points {twice[0] + 1} and {twice[1] + 1} are at the same "
                         "position; delete the duplicate")
    return Landmarks(ras_to_lps_points(pts), tuple(labels), np.ones(len(pts)), f"landmark list '{name}'")


def landmark_pairs_from_markups(ee, ei):
    """EE and EI ``Landmarks`` (``landmarks_from_markups_ras``) as matched pairs; InputError, worded
    for the GUI, when the two lists hold different numbers of points."""
    from .landmarks import pair_landmarks

    if len(ee) != len(ei):
        raise InputError(f"the EE {ee.source} has {len(ee)} points and the EI {ei.source} {len(ei)}: point l of "
                         "one list must be point l of the other; add or delete points so that both lists have "
                         "the same points in the same order")
    return pair_landmarks(ee, ei)


def predicted_landmarks_ras(placed, residuals: dict) -> tuple[np.ndarray, list[str]]:
    """The predicted EI positions (u, 3) RAS mm of the landmarks the fit used (``result.landmarks``,
    ``result.landmark_residuals``), with their labels, in the input order."""
    used = np.asarray(placed.used, dtype=bool)
    labels = [label for label, keep in zip(placed.pairs.ee.labels, used) if keep]
    return lps_to_ras_points(np.asarray(residuals["predicted"])[used]), labels


def landmark_note(summary: dict) -> str | None:
    """One sentence for the status line from ``summary["landmarks"]``: how many were used and
    skipped, mean and max residual before and after the fit (mm); None without landmarks."""
    record = summary.get("landmarks")
    if not record:
        return None
    text = f"Landmarks: {record['used']} of {record['count']} used"
    if record["skipped"]:
        text += f" ({record['skipped']} outside the EE lung skipped: {', '.join(map(str, record['skipped_indices']))})"
    before, after = record.get("residual_before_mm") or {}, record.get("residual_after_mm") or {}
    if before and after:
        text += (f"; residual mean {before['mean']:.2f} -> {after['mean']:.2f} mm, "
                 f"max {before['max']:.2f} -> {after['max']:.2f} mm")
    return text + "."


# --- frames on the reference grid ------------------------------------------------------------------

#: Per-tet fields of each frame shown as volume sequences (as ``frame_files.FRAME_VOLUMES``).
FRAME_VOLUME_OUTPUTS = ("J", "xx", "yy", "zz", "xy", "xz", "yz")


def frame_grids(result, fields: Iterable[str] = FRAME_VOLUME_OUTPUTS, include_ee: bool = True):
    """Yield (frame, displacement (k, j, i, 3) float32 LPS mm, {field: (k, j, i) float32 volume
    built on lookup, RAS axes}) for each frame of ``result`` (``RegistrationResult.frames``) on its
    reference grid, after the EE state itself as frame 0 (no motion) with ``include_ee`` (so that a
    played sequence starts at EE); nothing when the result has no frames. The voxels are located in the EE mesh once; each frame is then interpolated
    and filled outside the lung as the main displacement is (``pipeline.FILL_MARGIN_MM``), and only
    one frame is held on the grid at a time (what the caller keeps is its choice)."""
    from .frame_files import gridded_frames
    from .frames import Frame, deformed_volume
    from .pipeline import FILL_MARGIN_MM
    from .strain import strain_measures

    mesh = result.ee_mesh
    zero = np.zeros_like(mesh.points)
    volume = deformed_volume(mesh, zero)
    ee = Frame(0, zero, strain_measures(np.zeros((mesh.n_tets, 3, 3))), 0.0, volume, volume, 0.0)
    frames = ([ee] if include_ee and result.frames else []) + list(result.frames)
    for frame, _, u, cells in gridded_frames(mesh, frames, result.reference_geometry, FILL_MARGIN_MM, tuple(fields),
                                             convert=strain_to_ras,
                                             strain_volumes=result.summary["options"]["strain_volumes"]):
        yield frame, u, cells


def frame_index_value(frame) -> str:
    """The sequence index value of a frame: its 1-based number (0 is EE), as text."""
    return str(int(frame.index))


# --- segments ------------------------------------------------------------------------------------

def resolve_segment_id(requested: str | None, segment_ids: list[str], segment_names: list[str],
                       what: str = "segment") -> str:
    """Pick a segment: ``requested`` may be a segment ID or a (case-insensitive) segment name; an
    empty request is accepted only when the segmentation has exactly one segment."""
    if len(segment_ids) != len(segment_names):
        raise ValueError("segment_ids and segment_names must have the same length")
    if not segment_ids:
        raise InputError(f"the {what} segmentation has no segments; add one in Segment Editor")
    if not requested:
        if len(segment_ids) == 1:
            return segment_ids[0]
        raise InputError(f"choose the {what} segment: the segmentation has {len(segment_ids)} "
                         f"({', '.join(segment_names)})")
    if requested in segment_ids:
        return requested
    lowered = [n.lower() for n in segment_names]
    if requested.lower() in lowered:
        return segment_ids[lowered.index(requested.lower())]
    raise InputError(f"{what} segment '{requested}' not found; available: {', '.join(segment_names)}")


# --- display -------------------------------------------------------------------------------------

def display_window_level(values: np.ndarray, mask: np.ndarray | None = None, centre: float = 0.0,
                         percentile: float = 99.0) -> tuple[float, float]:
    """Symmetric (window, level) about ``centre`` for a diverging colour map: the window spans
    +-the ``percentile`` of |value - centre| inside ``mask`` (whole array when None)."""
    return 2.0 * _masked_percentile(np.asarray(values, dtype=float) - centre, mask, percentile), float(centre)


def _masked_percentile(values: np.ndarray, mask: np.ndarray | None, percentile: float) -> float:
    """The ``percentile`` of the finite |values| inside ``mask`` (all when None); 1e-3 when that
    is not positive (an empty or constant volume still gets a usable window)."""
    v = np.abs(np.asarray(values, dtype=float))
    if mask is not None:
        v = v[np.asarray(mask, dtype=bool)]
    v = v[np.isfinite(v)]
    top = float(np.percentile(v, percentile)) if v.size else 0.0
    return top if top > 0 else 1e-3


def strain_display_centre(name: str) -> float:
    """Neutral value of a strain or stress output: 1 for the Jacobian J, 0 for every strain
    component and for the stresses (``stress_mean``, ``von_mises``, kPa)."""
    return 1.0 if name == "J" else 0.0


#: Outputs that are never negative: shown from 0 with a sequential colour map, not a diverging one.
NONNEGATIVE_OUTPUTS = ("von_mises",)


def volume_display(name: str, values: np.ndarray, mask: np.ndarray | None = None,
                   percentile: float = 99.0) -> tuple[bool, float, float]:
    """How to show an output volume: (diverging, window, level). Signed outputs (strain
    components, J, principal strains, the mean stress) get a diverging map centred on their
    neutral value (``display_window_level``); ``NONNEGATIVE_OUTPUTS`` (von Mises stress) a
    sequential one from 0 to the ``percentile`` of their values inside ``mask``."""
    if name not in NONNEGATIVE_OUTPUTS:
        return (True, *display_window_level(values, mask, strain_display_centre(name), percentile))
    top = _masked_percentile(values, mask, percentile)  # von Mises >= 0, so |values| = values
    return False, top, 0.5 * top


def strain_array_name(name: str) -> str:
    """Name of a strain output on a Slicer model/volume: tensor components get an ``eps_`` prefix
    (``xx`` -> ``eps_xx``); ``J``, ``e1..e3`` and Green-Lagrange ``E_..`` keep their names."""
    return f"eps_{name}" if name in ("xx", "yy", "zz", "xy", "xz", "yz") else name


# --- surfaces ------------------------------------------------------------------------------------

def boundary_surface_arrays(points_lps: np.ndarray, facets: np.ndarray, node_values: np.ndarray | None = None,
                            value_nodes: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Compact triangle surface from mesh boundary facets.

    points_lps (n, 3) mm; facets (f, 3) node indices; node_values (b,) values at the nodes
    ``value_nodes`` (b,) (e.g. surface distance at boundary nodes). Returns (surface points (p, 3)
    LPS mm, as given: convert with ``points_lps_to_ras`` for Slicer,
    triangles (f, 3) re-indexed into them, per-point values (p,), NaN where none was given)."""
    facets = np.asarray(facets, dtype=np.int64)
    used, triangles = np.unique(facets.ravel(), return_inverse=True)
    values = np.full(used.size, np.nan)
    if node_values is not None:
        nodes = np.asarray(value_nodes, dtype=np.int64)
        vals = np.asarray(node_values, dtype=float)
        if nodes.shape != vals.shape:
            raise ValueError(f"value_nodes {nodes.shape} and node_values {vals.shape} differ in shape")
        full = np.full(np.asarray(points_lps).shape[0], np.nan)
        full[nodes] = vals
        values = full[used]
    return np.asarray(points_lps, dtype=float)[used], triangles.reshape(-1, 3), values


# --- tables --------------------------------------------------------------------------------------

def _unit_of(key: str) -> str:
    lowered = key.lower()
    if lowered.startswith("n_"):  # counts: n_tets, n_below_10_deg
        return ""
    for suffix, unit in _UNIT_SUFFIXES:
        if lowered.endswith(suffix):
            return unit
    return ""


def _format_value(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, (bool, np.bool_)):
        return "true" if value else "false"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return "nan" if math.isnan(value) else f"{float(value):.6g}"
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_format_value(v) for v in value) + "]"
    return str(value)


def _flatten(prefix: str, value: Any, rows: list[tuple[str, str, str]], unit: str) -> None:
    if isinstance(value, dict):
        for key, item in value.items():
            name = f"{prefix}.{key}" if prefix else str(key)
            _flatten(name, item, rows, _unit_of(str(key)) or unit)
    elif isinstance(value, (list, tuple)) and any(isinstance(v, dict) for v in value):
        for index, item in enumerate(value):
            _flatten(f"{prefix}[{index}]", item, rows, unit)
    else:
        rows.append((prefix, _format_value(value), unit))


def summary_to_table_columns(summary: dict) -> tuple[list[np.ndarray], list[str]]:
    """Flatten a nested summary (the JSON summary of a run, or a comparison dict) into three string
    columns for a vtkMRMLTableNode: Quantity (dotted key path, ``loads[0].name`` for lists of
    dicts), Value (numbers with 6 significant digits, lists in brackets) and Unit (from the key
    suffix: ``_mm`` -> mm, ``_kpa`` -> kPa, ``_s`` -> s, ...; inherited by nested keys).
    Returns ([quantity, value, unit] as numpy str arrays, ["Quantity", "Value", "Unit"])."""
    if not isinstance(summary, dict):
        raise InputError(f"summary must be a dict, got {type(summary).__name__}")
    rows: list[tuple[str, str, str]] = []
    _flatten("", summary, rows, "")
    columns = [np.array([r[c] for r in rows], dtype=str) for c in range(3)]
    return columns, ["Quantity", "Value", "Unit"]


def run_notes(summary: dict) -> list[str]:
    """What the user should read after a run, for the module's status line (the library logs these
    as warnings, which a GUI user does not see): the HU offset between the CTs that the image step
    would take, when it is beyond ``fit.image_mismatch.OFFSET_WARNING_HU`` and was not fitted, inverted
    elements kept by ``allow_inverted``, and EE and EI lungs that overlap less than breathing
    makes them (``masks.WARN_OVERLAP``). Returns short sentences, possibly none."""
    from .fit.image_mismatch import OFFSET_WARNING_HU
    from .masks import WARN_OVERLAP

    notes = []
    overlap = summary.get("masks", {}).get("ee_inside_ei_fraction")
    if overlap is not None and overlap < WARN_OVERLAP:
        notes.append(f"Only {100 * overlap:.0f} % of the EE lung lies inside the EI lung; check that both "
                     "segmentations are in one patient frame.")
    info = summary.get("loads", {}).get("fine_info") or {}
    suggested = info.get("ei_offset_suggested_HU")
    if suggested is not None and info.get("ei_offset_HU") is None and abs(suggested) > OFFSET_WARNING_HU:
        notes.append(f"The EI CT reads {-suggested:+.0f} HU against the EE CT after the density change, which "
                     "biases J; if the scans differ in scanner or protocol, tick 'Fit an HU offset between the CTs'.")
    inverted = summary.get("mesh", {}).get("inverted_elements", 0)
    if inverted:
        notes.append(f"{inverted} elements are inverted (kept because inverted results were allowed).")
    return notes


# --- names ---------------------------------------------------------------------------------------

def output_names(prefix: str = "LungFEReg", strain_outputs: Iterable[str] = STRAIN_OUTPUTS) -> dict[str, str]:
    """Node names of every output of one run, so that GUI, console and tests agree.

    Keys: ``folder``, ``ee_mesh``, ``ei_mesh`` (predicted EI boundary surface), ``ei_surface`` (true
    EI surface), ``transform``, ``summary_table``, ``comparison_table``, ``landmarks_predicted``, the
    frames' ``frames_browser``, ``frames_transform``, ``frames_mesh``, ``frames_ct`` (the EE CT
    shown under the frame transform) and ``frames_<field>`` (``FRAME_VOLUME_OUTPUTS``), and ``strain_<name>`` for
    each gridded output (``strain_xx``, ``strain_J``, ``strain_E_xx``, ..., and the stresses
    ``strain_stress_mean``, ``strain_von_mises``, whose nodes are named ``<prefix>_stress_mean``...)."""
    p = re.sub(r"\s+", "_", (prefix or "").strip()) or "LungFEReg"
    names = {
        "folder": p,
        "ee_mesh": f"{p}_EE_mesh",
        "ei_mesh": f"{p}_EI_predicted_surface",
        "ei_surface": f"{p}_EI_surface",
        "transform": f"{p}_EE_to_EI_transform",
        "summary_table": f"{p}_summary",
        "comparison_table": f"{p}_comparison",
        "landmarks_predicted": f"{p}_EI_predicted_landmarks",
        "frames_browser": f"{p}_frames",
        "frames_transform": f"{p}_frames_EE_to_frame_transform",
        "frames_mesh": f"{p}_frames_mesh",
        "frames_ct": f"{p}_frames_EE_CT",
    }
    for name in FRAME_VOLUME_OUTPUTS:
        names[f"frames_{name}"] = f"{p}_frames_{strain_array_name(name)}"
    for name in strain_outputs:
        names[f"strain_{name}"] = f"{p}_{strain_array_name(name)}"
    return names


# --- regional stiffness from the GUI -------------------------------------------------------------

def regional_moduli_from_gui(map_selected: bool, moduli_text: str) -> tuple[tuple[int, float], ...]:
    """The module's "Stiffness map" selector and "Regional moduli" text (``"1=0.5, 2=3"``: label of
    the map = Young's modulus in kPa) -> ``RegistrationOptions.regional_moduli_kpa``. Raises
    InputError, worded for the GUI, when only one of the two is given or an item is malformed."""
    from .pipeline import parse_regional_moduli

    moduli = parse_regional_moduli(moduli_text)
    if map_selected and not moduli:
        raise InputError("a stiffness map is selected but no regional moduli are given: type LABEL=KPA "
                         "pairs into 'Regional moduli' (e.g. 1=0.5 for a softer label 1), or clear the map")
    if moduli and not map_selected:
        raise InputError("regional moduli are given but no stiffness map is selected: select the label "
                         "map whose labels they name, or clear 'Regional moduli'")
    return moduli


def field_spacing_from_gui(spacing_mm: float, fine_method: str, ei_ct_selected: bool) -> float | None:
    """The module's "Pressure-field spacing" (0 = automatic) -> ``RegistrationOptions.field_spacing_mm``.
    Raises InputError, worded for the GUI, when a spacing is set but the fine step is not the
    pressure field (the automatic choice never is: the image step when an EI CT volume is selected,
    else distance-hyperelastic, or hyperelastic with landmarks)."""
    if spacing_mm <= 0:
        return None
    if fine_method != "pressure-field":
        auto = (" (auto chooses the image step because an EI CT volume is selected)" if ei_ct_selected
                else " (auto chooses distance-hyperelastic, or hyperelastic with landmarks)")
        why = auto if fine_method == "auto" else ""
        raise InputError(f"a pressure-field spacing is set but the fine step is '{fine_method}'{why}: set the fine "
                         "step to pressure-field, or the spacing to 0")
    return float(spacing_mm)


def _gui_hyperelastic_step(fine_method: str, ei_ct_selected: bool) -> tuple[bool, str, str]:
    """Whether the module's fine-step choice runs a hyperelastic step (auto does without an EI CT
    volume: distance-hyperelastic, or hyperelastic with landmarks), the step it runs as far as the
    GUI can tell, and the reason to quote when auto chose the image step."""
    from .pipeline import HYPERELASTIC_STEPS

    if fine_method == "auto" and ei_ct_selected:
        return False, "image", " (auto chooses it because an EI CT volume is selected)"
    return fine_method in (*HYPERELASTIC_STEPS, "auto"), fine_method, ""


def hyperelastic_iterations_from_gui(iterations: int, fine_method: str, ei_ct_selected: bool = False) -> int | None:
    """The module's "Hyperelastic iterations" (0 = automatic) ->
    ``RegistrationOptions.hyperelastic_iterations``. Raises InputError, worded for the GUI, when a
    number is set but the fine step is not a hyperelastic one (auto is one without an EI CT volume)."""
    if iterations <= 0:
        return None
    hyperelastic, fine, why = _gui_hyperelastic_step(fine_method, ei_ct_selected)
    if not hyperelastic:
        raise InputError(f"hyperelastic iterations are set but the fine step is '{fine}'{why}: set the fine "
                         "step to hyperelastic, or the iterations to 0")
    return int(iterations)


def far_power_from_gui(power: float, fine_method: str, ei_ct_selected: bool) -> float | None:
    """The module's "Hyperelastic far-point power" -> ``RegistrationOptions.hyperelastic_far_power``:
    the power with a hyperelastic fine step (auto is one without an EI CT volume: distance-hyperelastic,
    or hyperelastic with landmarks); with another step None (the library's: none) when the box holds
    its default or 0, else InputError, worded for the GUI."""
    from .pipeline import HYPERELASTIC_FAR_POWER

    hyperelastic, fine, why = _gui_hyperelastic_step(fine_method, ei_ct_selected)
    if hyperelastic:
        return float(power)
    if power in (0.0, HYPERELASTIC_FAR_POWER):
        return None
    raise InputError(f"a hyperelastic far-point power of {power:g} is set but the fine step is '{fine}'{why}: set "
                     f"the fine step to hyperelastic or distance-hyperelastic, or the power back to "
                     f"{HYPERELASTIC_FAR_POWER:g}")


def mask_border_note(mask: np.ndarray, what: str) -> str | None:
    """A warning when a lung/region mask (k, j, i) touches the border of its grid, i.e. the image
    it was read on may not contain all of it (the fit leaves the cut out, ``field_of_view``; the
    log names the faces and the share of the surface)."""
    m = np.asarray(mask, dtype=bool)
    faces = (m[0], m[-1], m[:, 0], m[:, -1], m[:, :, 0], m[:, :, -1])
    if not any(face.any() for face in faces):
        return None
    return (f"the {what} mask touches the border of the grid it was read on: part of it may lie outside "
            "that image, and the fit leaves that edge out of the surface matching and of the surface error; "
            "check the segment or give a volume that contains it")


def optional_path(value) -> str | None:
    """A file parameter (``pathlib.Path`` from the parameter node, or str) -> its path, or None for
    the empty value (the parameter node's default ``Path()`` is ``"."``)."""
    text = str(value) if value is not None else ""
    return None if text in ("", ".") else text


# --- dependencies --------------------------------------------------------------------------------

def installed_versions() -> dict[str, str]:
    """{lower-case distribution name: version} of this Python's installed distributions."""
    importlib.invalidate_caches()
    return {(d.metadata["Name"] or "").lower(): d.version for d in importlib.metadata.distributions()}


def upgraded_imported_distributions(before: dict[str, str], after: dict[str, str],
                                    imported_modules: Iterable[str]) -> list[str]:
    """Distributions whose version changed between ``before`` and ``after`` while one of their
    top-level modules is already imported (e.g. SciPy upgraded by pip inside a running Slicer):
    the old code stays loaded until a restart. Returns "name old -> new" lines."""
    imported = {m.split(".")[0] for m in imported_modules}
    providers: dict[str, set[str]] = {}
    for module, dists in importlib.metadata.packages_distributions().items():
        for dist in dists:
            providers.setdefault(dist.lower(), set()).add(module)
    changed = []
    for name, old in sorted(before.items()):
        new = after.get(name)
        if new is not None and new != old and providers.get(name, {name}) & imported:
            changed.append(f"{name} {old} -> {new}")
    return changed


def parse_requirements(text: str) -> list[tuple[str, str]]:
    """requirements.txt content -> [(distribution name, full requirement line)], skipping blank
    lines, comments and pip options (lines starting with '-')."""
    out = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line or line.startswith("-"):
            continue
        match = re.match(r"[A-Za-z0-9][A-Za-z0-9._-]*", line)
        if match:
            out.append((match.group(0), line))
    return out


def _applies_here(line: str) -> bool:
    """False when the requirement's environment marker (after ';') excludes this platform, e.g.
    pypardiso on an Apple-silicon Mac; True without a marker or when ``packaging`` is missing."""
    if ";" not in line:
        return True
    try:
        from packaging.markers import Marker
    except ImportError:
        return True
    return Marker(line.split(";", 1)[1].strip()).evaluate()


def _satisfies(line: str, installed: str) -> bool:
    """Whether an installed version meets the requirement line's specifiers (``>=3.8``); True
    when the line has none, when ``packaging`` is missing, or when the version cannot be parsed."""
    try:
        from packaging.requirements import InvalidRequirement, Requirement
        from packaging.version import InvalidVersion
    except ImportError:
        return True
    try:
        return Requirement(line).specifier.contains(installed, prereleases=True)
    except (InvalidRequirement, InvalidVersion):
        return True


def missing_distributions(requirements: list[tuple[str, str]]) -> list[str]:
    """Requirement lines for this platform whose distribution is not installed in this Python or
    is older than the line allows (e.g. threadpoolctl 3.5 against ``threadpoolctl>=3.8``), so that
    ``pip install LINE`` installs or upgrades it."""
    missing = []
    for name, line in requirements:
        if not _applies_here(line):
            continue
        try:
            installed = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            missing.append(line)
            continue
        if not _satisfies(line, installed):
            missing.append(line)
    return missing


# --- VTK data objects (lazy vtk import; no MRML) ---------------------------------------------------

def _vtk_array(values: np.ndarray, name: str):
    from vtk.util import numpy_support

    array = numpy_support.numpy_to_vtk(np.ascontiguousarray(values, dtype=np.float64), deep=True)
    array.SetName(name)
    return array


def _vtk_cells(cells: np.ndarray):
    import vtk
    from vtk.util import numpy_support

    cells = np.ascontiguousarray(cells, dtype=np.int64)
    n, width = cells.shape
    offsets = np.arange(0, (n + 1) * width, width, dtype=np.int64)
    cell_array = vtk.vtkCellArray()
    cell_array.SetData(numpy_support.numpy_to_vtkIdTypeArray(offsets, deep=True),
                       numpy_support.numpy_to_vtkIdTypeArray(cells.ravel(), deep=True))
    return cell_array


def _vtk_points(points: np.ndarray):
    import vtk

    pts = vtk.vtkPoints()
    pts.SetData(_vtk_array(np.asarray(points, dtype=float).reshape(-1, 3), "Points"))
    return pts


def tet_mesh_to_vtk(points_ras: np.ndarray, tets: np.ndarray, point_data: dict[str, np.ndarray] | None = None,
                    cell_data: dict[str, np.ndarray] | None = None):
    """vtkUnstructuredGrid of linear tetrahedra: points (n, 3) RAS mm, tets (m, 4), point arrays
    (n,) or (n, 3), cell arrays (m,). For ``modelNode.SetAndObserveMesh``."""
    import vtk

    grid = vtk.vtkUnstructuredGrid()
    grid.SetPoints(_vtk_points(points_ras))
    grid.SetCells(vtk.VTK_TETRA, _vtk_cells(tets))
    for name, values in (point_data or {}).items():
        grid.GetPointData().AddArray(_vtk_array(values, name))
    for name, values in (cell_data or {}).items():
        grid.GetCellData().AddArray(_vtk_array(values, name))
    return grid


def triangles_to_vtk(points_ras: np.ndarray, triangles: np.ndarray, point_data: dict[str, np.ndarray] | None = None):
    """vtkPolyData of triangles: points (p, 3) RAS mm, triangles (t, 3), point arrays (p,) or (p, 3)."""
    import vtk

    poly = vtk.vtkPolyData()
    poly.SetPoints(_vtk_points(points_ras))
    poly.SetPolys(_vtk_cells(triangles))
    for name, values in (point_data or {}).items():
        poly.GetPointData().AddArray(_vtk_array(values, name))
    return poly


def displacement_grid_image(grid: GridTransformArrays):
    """vtkImageData for ``vtkOrientedGridTransform.SetDisplacementGridData``: dimensions (ni, nj, nk),
    RAS origin and spacing, 3 float or double components (as ``grid.vectors_ras``) holding ``grid.vectors_ras`` (identity image
    direction: the orientation goes into ``SetGridDirectionMatrix(grid.direction_matrix4())``)."""
    import vtk

    image = vtk.vtkImageData()
    image.SetDimensions(*grid.dimensions)
    image.SetOrigin(*grid.origin_ras)
    image.SetSpacing(*grid.spacing)
    image.AllocateScalars(vtk.VTK_FLOAT if grid.vectors_ras.dtype == np.float32 else vtk.VTK_DOUBLE, 3)
    from vtk.util import numpy_support

    target = numpy_support.vtk_to_numpy(image.GetPointData().GetScalars())
    target[:] = grid.vectors_ras.reshape(-1, 3)
    return image
