"""Distances between point sets and surfaces: Hausdorff (paper eq. 3), HD95, mean, per-node maps.

All inputs are in one world frame (LPS mm in the library); distances are in mm. Two kinds of
distance appear and every key says which:

- *node-set* distances: nearest-neighbour distances between the vertices of two point sets (the
  paper's eq. 3 Hausdorff uses these: max of the two directed maxima);
- *point-to-surface* distances: exact Euclidean distance from a point to the nearest point of a
  triangle surface (anywhere on a triangle, not only its vertices), always <= the node-set one.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree
from vtkmodules.util import numpy_support

from . import vtk_imports as vtk
from .geometry import ImageGeometry
from .io import InputError
from .mesh import boundary_facets
from .meshing import mesh_mask
from .surfaces import to_polydata


def _as_points(points: np.ndarray, name: str) -> np.ndarray:
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] == 0:
        raise InputError(f"{name} must be a non-empty (n, 3) array of points in mm, got shape {points.shape}")
    if not np.isfinite(points).all():
        raise InputError(f"{name} contains NaN or infinite coordinates")
    return points


def directed_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance (mm) from each point of a (n, 3) to its nearest point of b (m, 3); shape (n,)."""
    a = _as_points(a, "a")
    b = _as_points(b, "b")
    distances, _ = cKDTree(b).query(a, k=1)
    return distances


def _summary(a_to_b: np.ndarray, b_to_a: np.ndarray) -> dict[str, float]:
    return {
        "hausdorff_mm": float(max(a_to_b.max(), b_to_a.max())),
        "hd95_mm": float(max(np.percentile(a_to_b, 95), np.percentile(b_to_a, 95))),
        "mean_mm": float(np.concatenate([a_to_b, b_to_a]).mean()),
        "a_to_b_max": float(a_to_b.max()),
        "b_to_a_max": float(b_to_a.max()),
    }


def node_set_hausdorff(a: np.ndarray, b: np.ndarray) -> dict[str, float]:
    """Symmetric node-set distances between point sets a (n, 3) and b (m, 3), mm.

    Returns a dict: ``hausdorff_mm`` = max(max_a d(a, B), max_b d(b, A)) (paper eq. 3);
    ``hd95_mm`` = larger of the two directed 95th percentiles; ``mean_mm`` = mean of all n + m
    directed distances; ``a_to_b_max``, ``b_to_a_max`` = the directed maxima.
    """
    return _summary(directed_distances(a, b), directed_distances(b, a))


def point_to_surface_distance(points: np.ndarray, surface_points: np.ndarray,
                              surface_triangles: np.ndarray) -> np.ndarray:
    """Exact unsigned distance (mm) from each point (n, 3) to a triangle surface; shape (n,).

    The surface is surface_points (p, 3) and surface_triangles (t, 3), same frame as points.
    Evaluated in C++ by ``vtkImplicitPolyDataDistance.FunctionValue`` on the whole point array
    (closest point on any triangle via a cell locator), so there is no Python loop per point.
    """
    points = _as_points(points, "points")
    surface_points = _as_points(surface_points, "surface_points")
    surface_triangles = np.asarray(surface_triangles)
    if surface_triangles.ndim != 2 or surface_triangles.shape[1] != 3 or surface_triangles.shape[0] == 0:
        raise InputError(f"surface_triangles must be a non-empty (t, 3) array, got shape {surface_triangles.shape}")
    implicit = vtk.vtkImplicitPolyDataDistance()
    implicit.SetInput(to_polydata(surface_points, surface_triangles))
    query = numpy_support.numpy_to_vtk(np.ascontiguousarray(points), deep=True)
    result = vtk.vtkDoubleArray()
    result.SetNumberOfComponents(1)
    result.SetNumberOfTuples(points.shape[0])
    implicit.FunctionValue(query, result)
    return np.abs(numpy_support.vtk_to_numpy(result).astype(float))


def lung_height_mm(points: np.ndarray) -> float:
    """Superior-inferior extent (mm) of points (n, 3) LPS: max z - min z. The paper normalises
    the Hausdorff distance by the lung height at EE (pass EE mesh or surface points)."""
    points = _as_points(points, "points")
    return float(np.ptp(points[:, 2]))


def surface_errors(
    pred_points: np.ndarray,
    true_points: np.ndarray,
    true_triangles: np.ndarray,
    pred_triangles: np.ndarray | None = None,
    *,
    characteristic_length_mm: float,
    pred_kept: np.ndarray | None = None,
    true_kept: np.ndarray | None = None,
) -> dict:
    """Surface error of a predicted EI surface against the true EI surface (CLI ``surface_error``).

    pred_points: (n, 3) predicted EI boundary nodes (deformed EE boundary), LPS mm.
    true_points (p, 3), true_triangles (t, 3): the true EI surface, LPS mm.
    pred_triangles: optional (f, 3) triangles over pred_points (the deformed EE boundary facets,
    re-indexed to pred_points); with them the true->pred direction is point-to-surface too.
    characteristic_length_mm: normaliser for the percentage (the paper: the EE lung height; the
    pipeline passes ``masks.superior_inferior_extent_mm`` of the EE mask).
    pred_kept (n,) / true_kept (p,) bool: the points of the real lung surface (default: all), when
    a grid cuts a lung (``field_of_view.forward_kept``, ``backward_kept``): every statistic below is
    taken over them, each point's distance still measured to the whole other surface.

    Returns a dict:
    - ``hausdorff_mm``: node-set Hausdorff between pred_points and true_points (paper eq. 3);
    - ``hausdorff_percent``: 100 * hausdorff_mm / characteristic_length_mm;
    - ``hd95_mm``: larger of the two directed 95th percentiles of *point-to-surface* distances:
      pred nodes -> true surface, and true vertices -> predicted surface (or -> pred nodes, a
      node-set distance, when pred_triangles is None);
    - ``mean_mm``: mean of all those directed distances, both ways together;
    - ``surface_hausdorff_mm``: max of those directed distances (point-to-surface Hausdorff);
    - ``node_set_hd95_mm``, ``node_set_mean_mm``: the node-set counterparts of hd95 and mean;
    - ``characteristic_length_mm``: the normaliser used;
    - ``per_node_mm``: (n,) array, point-to-surface distance of each pred node to the true
      surface (the per-node error map of the paper's Fig. 3, every node); the only non-scalar
      entry, so popping it leaves a JSON-ready dict;
    - with ``pred_kept`` or ``true_kept``: ``whole_surface``, the same statistics over every point
      (the cut parts included), and ``left_out`` {"predicted_nodes", "ei_vertices"}: how many
      points the statistics above leave out.
    Raises InputError when the kept points of either surface are none.
    """
    if not characteristic_length_mm > 0:
        raise InputError(f"characteristic_length_mm must be > 0 mm, got {characteristic_length_mm}")
    pred_points = _as_points(pred_points, "pred_points")
    true_points = _as_points(true_points, "true_points")
    split = pred_kept is not None or true_kept is not None
    pred_kept = np.ones(len(pred_points), bool) if pred_kept is None else np.asarray(pred_kept, dtype=bool)
    true_kept = np.ones(len(true_points), bool) if true_kept is None else np.asarray(true_kept, dtype=bool)
    if pred_kept.shape != (len(pred_points),) or true_kept.shape != (len(true_points),):
        raise InputError(f"pred_kept and true_kept must have one value per point ({len(pred_points)}, "
                         f"{len(true_points)}), got shapes {pred_kept.shape} and {true_kept.shape}")
    if not (pred_kept.any() and true_kept.any()):
        raise InputError("no real lung surface is left to compare: the field of view cuts away all of the "
                         "predicted or of the EI surface")
    node_pred = directed_distances(pred_points, true_points)  # node-set distances, both ways
    node_true = directed_distances(true_points, pred_points)
    pred_to_true = point_to_surface_distance(pred_points, true_points, true_triangles)
    if pred_triangles is not None:
        true_to_pred = point_to_surface_distance(true_points, pred_points, pred_triangles)
    else:
        true_to_pred = node_true

    def statistics(p: np.ndarray, t: np.ndarray) -> dict:
        node_set = _summary(node_pred[p], node_true[t])
        surface = _summary(pred_to_true[p], true_to_pred[t])
        return {
            "hausdorff_mm": node_set["hausdorff_mm"],
            "hausdorff_percent": 100.0 * node_set["hausdorff_mm"] / float(characteristic_length_mm),
            "hd95_mm": surface["hd95_mm"],
            "mean_mm": surface["mean_mm"],
            "surface_hausdorff_mm": surface["hausdorff_mm"],
            "node_set_hd95_mm": node_set["hd95_mm"],
            "node_set_mean_mm": node_set["mean_mm"],
            "characteristic_length_mm": float(characteristic_length_mm),
        }

    errors = statistics(pred_kept, true_kept)
    if split:
        errors["whole_surface"] = statistics(slice(None), slice(None))
        errors["left_out"] = {"predicted_nodes": int(np.count_nonzero(~pred_kept)),
                              "ei_vertices": int(np.count_nonzero(~true_kept))}
    errors["per_node_mm"] = pred_to_true
    return errors


def mesh_hausdorff_floor(mask: np.ndarray, geometry: ImageGeometry, size_mm: float, surface_points: np.ndarray,
                         *, characteristic_length_mm: float, mesher: str = "stuffing",
                         surface_size_mm: float | None = None) -> dict:
    """The node-set Hausdorff distance a mesh of this size can reach at best against a surface.

    The mask (boolean (k, j, i) on ``geometry``; for a run, its EI mask) is meshed with the
    library's mesher (``meshing.mesh_mask``, lattice spacing ``size_mm``, its default smoothing),
    and its boundary nodes are compared with ``surface_points`` ((p, 3) LPS mm; the true EI
    surface's vertices) by ``node_set_hausdorff``. A perfect fit on a mesh of this size still
    misses features the lattice cannot hold (a wedge thinner than about ``size_mm``, such as the
    tip of a costophrenic recess), so a fitted Hausdorff distance close to this floor is limited
    by the mesh, not by the loads.

    Returns the ``node_set_hausdorff`` dict (a = the mesh's boundary nodes, b = surface_points)
    plus ``hausdorff_percent`` (100 * hausdorff_mm / characteristic_length_mm), ``mesh_size_mm``,
    ``tets`` (the floor mesh's size) and ``boundary_points`` ((b, 3) LPS mm, the mesh's boundary
    nodes: the node set the paper's eq. 3 compares a prediction with when the EI lung is meshed
    too); the last is the only non-scalar entry, so popping it leaves a JSON-ready dict.
    """
    if not characteristic_length_mm > 0:
        raise InputError(f"characteristic_length_mm must be > 0 mm, got {characteristic_length_mm}")
    mesh = mesh_mask(mask, geometry, size_mm=size_mm, mesher=mesher, surface_size_mm=surface_size_mm)
    nodes = np.unique(boundary_facets(mesh.tets)[0])
    floor = node_set_hausdorff(mesh.points[nodes], surface_points)
    return {**floor, "hausdorff_percent": 100.0 * floor["hausdorff_mm"] / float(characteristic_length_mm),
            "mesh_size_mm": float(size_mm), "mesher": mesher, "surface_size_mm": surface_size_mm,
            "tets": int(mesh.n_tets), "boundary_points": mesh.points[nodes]}
