"""Lungs cut by the field of view: where a mask touches its grid's border, that part of its surface
is the scan's edge, not the lung's.

A lung mask that reaches the first or last slice (row, column) of its grid continues beyond the
scan. The surfaces built from it (``surfaces.mask_surface`` for the EI lung, the EE mesh's boundary
from ``masks.lung_level_set``) close it there with a flat cap on the grid's face, its rim rounded by
their smoothing: artificial surface that no fit should match and no surface error should count
(a diaphragm that descends past the last EI slice would otherwise hold the EE base up at the cap).

- ``border_contact``: the faces of a mask's grid that it touches (``GridFace``: array axis, side,
  voxels, the world direction it faces), from the mask alone.
- ``FieldOfView``: those faces as half-spaces in LPS, each with a margin: a point is *outside the
  view* when it lies within the margin of a cut face's plane or beyond it; the cap and its rounded
  rim lie there. ``field_of_view`` builds it with the margin of the surface the mask is turned into.
- ``forward_kept`` / ``backward_kept``: the one rule of which surface correspondences count, shared
  by the fits' surface terms (``fit.terms``) and the real-surface error of the pipeline.
- ``cut_record`` and ``warn_if_cut``: the summary entry and the warning.

Masks are boolean (k, j, i) on an ``ImageGeometry`` (any direction matrix, anisotropic voxels);
points (n, 3) LPS mm; areas mm^2.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .geometry import ImageGeometry
from .io import InputError
from .mesh import facet_normals

log = logging.getLogger(__name__)

#: the LPS direction a unit vector faces most, by its largest component and that component's sign
WORLD_DIRECTIONS = {(0, 1.0): "left", (0, -1.0): "right", (1, 1.0): "posterior", (1, -1.0): "anterior",
                    (2, 1.0): "superior", (2, -1.0): "inferior"}
#: the grid axes in the order of a (k, j, i) array's axes 0, 1, 2
ARRAY_AXES = ("k", "j", "i")


@dataclass(frozen=True)
class GridFace:
    """One face of a grid that a mask touches.

    axis: the index axis "i", "j" or "k" (numpy axis 2, 1, 0 of a (k, j, i) array); side: "first"
    (index 0) or "last" (index n - 1, ``index``); voxels: mask voxels in that border layer;
    normal_lps: the face's outward unit normal (LPS); direction: the LPS direction it faces most
    ("inferior", "left", ...); offset_mm: n . x on the face's plane, the outer faces of the border
    voxels (LPS mm), so that n . x - offset_mm is how far x lies beyond the grid (mm)."""

    axis: str
    side: str
    index: int
    voxels: int
    normal_lps: tuple[float, float, float]
    direction: str
    offset_mm: float

    @property
    def array_axis(self) -> int:
        """The numpy axis of a (k, j, i) array that this face cuts."""
        return ARRAY_AXES.index(self.axis)

    def as_dict(self) -> dict:
        """JSON-ready: axis, array_axis, side, index, voxels, direction, normal_lps."""
        return {"axis": self.axis, "array_axis": self.array_axis, "side": self.side, "index": self.index,
                "voxels": self.voxels, "direction": self.direction, "normal_lps": list(self.normal_lps)}

    def label(self) -> str:
        """e.g. "k = 0 (inferior)"."""
        return f"{self.axis} = {self.index} ({self.direction})"


def _world_direction(normal: np.ndarray) -> str:
    axis = int(np.argmax(np.abs(normal)))
    return WORLD_DIRECTIONS[(axis, float(np.sign(normal[axis])))]


def face_plane(geometry: ImageGeometry, axis: str, side: str) -> tuple[np.ndarray, float]:
    """The outward unit normal (3,) LPS and the offset n . x (mm) of the plane through the outer
    faces of the border voxels on one face of the grid (index -0.5 or n - 0.5 along ``axis``):
    the grid's field of view ends there. Works for any invertible direction matrix."""
    a = "ijk".index(axis)
    to_index = np.linalg.inv(geometry.direction_matrix @ np.diag(geometry.spacing))  # LPS -> (i, j, k)
    gradient = to_index[a] if side == "last" else -to_index[a]  # d(outward index) / dx
    normal = gradient / np.linalg.norm(gradient)
    ijk = np.zeros(3)
    ijk[a] = -0.5 if side == "first" else geometry.size[a] - 0.5
    return normal, float(normal @ geometry.index_to_lps(ijk[None])[0])


def border_contact(mask: np.ndarray, geometry: ImageGeometry) -> tuple[GridFace, ...]:
    """The faces of the mask's grid that the mask touches (voxels set in the face's border layer),
    in the order k first, k last, j first, j last, i first, i last. mask: boolean (k, j, i) on
    ``geometry``. () when the lung lies wholly inside the grid."""
    mask = np.asarray(mask, dtype=bool)
    if mask.ndim != 3 or tuple(mask.shape) != tuple(geometry.array_shape):
        raise InputError(f"mask has shape {mask.shape} but its geometry expects (k, j, i) = {geometry.array_shape}")
    faces = []
    for array_axis, axis in enumerate(ARRAY_AXES):
        n = mask.shape[array_axis]
        for side, index in (("first", 0), ("last", n - 1)):
            voxels = int(np.count_nonzero(np.take(mask, index, axis=array_axis)))
            if voxels:
                normal, offset = face_plane(geometry, axis, side)
                faces.append(GridFace(axis, side, index, voxels, tuple(float(v) for v in normal),
                                      _world_direction(normal), offset))
            if n == 1:
                break  # one layer: its first and last face are the same voxels
    return tuple(faces)


@dataclass(frozen=True)
class FieldOfView:
    """The faces of one grid that cut a lung (``GridFace``), each with a margin (mm): a point is
    outside the view when it lies within ``margins_mm[f]`` of face f's plane or beyond it. The
    surface built from the mask closes the lung on those planes; the cap and its rim, rounded by
    the surface's smoothing, lie within the margin. No faces: nothing is outside (``UNCUT``)."""

    faces: tuple[GridFace, ...] = ()
    margins_mm: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if len(self.faces) != len(self.margins_mm):
            raise ValueError(f"{len(self.faces)} faces but {len(self.margins_mm)} margins")

    @property
    def cut(self) -> bool:
        """True when the lung touches at least one face of its grid."""
        return bool(self.faces)

    def beyond_mm(self, points: np.ndarray) -> np.ndarray:
        """(n, f) signed distance (mm) of each point (n, 3) LPS beyond each cut face's plane
        (negative inside the grid)."""
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        if not self.faces:
            return np.zeros((len(points), 0))
        normals = np.array([face.normal_lps for face in self.faces])
        offsets = np.array([face.offset_mm for face in self.faces])
        return points @ normals.T - offsets

    def outside(self, points: np.ndarray) -> np.ndarray:
        """(n,) bool: points (n, 3) LPS within a cut face's margin of its plane, or beyond it."""
        if not self.faces:
            return np.zeros(len(np.asarray(points).reshape(-1, 3)), dtype=bool)
        return np.any(self.beyond_mm(points) > -np.asarray(self.margins_mm), axis=1)


#: the view of a lung that touches no face of its grid
UNCUT = FieldOfView()


def field_of_view(mask: np.ndarray, geometry: ImageGeometry, rounding_mm: float,
                  working_spacing_mm: tuple[float, float, float] | None = None) -> FieldOfView:
    """The ``FieldOfView`` of a mask (boolean (k, j, i) on ``geometry``, the grid as given: the
    scan's field of view) and the surface made from it. A face's margin is ``rounding_mm`` (how far
    the surface's smoothing rounds the cap's rim: twice its Gaussian sigma) plus one voxel along
    the face's axis of the grid the surface is built from (``working_spacing_mm`` (si, sj, sk) mm,
    default the mask's own: a coarsened grid's last block may end up to half a voxel off the face)."""
    if not (np.isfinite(rounding_mm) and rounding_mm >= 0):
        raise InputError(f"the rounding of the cut surface must be a length >= 0 mm, got {rounding_mm}")
    spacing = np.asarray(geometry.spacing if working_spacing_mm is None else working_spacing_mm, dtype=float)
    faces = border_contact(mask, geometry)
    return FieldOfView(faces, tuple(float(rounding_mm + spacing["ijk".index(face.axis)]) for face in faces))


def forward_kept(positions: np.ndarray, matchable: np.ndarray, nearest_vertex: np.ndarray,
                 vertex_matchable: np.ndarray, target_view: FieldOfView) -> np.ndarray:
    """Which EE surface nodes may be pulled to the EI surface (and count in its error): (b,) bool.
    positions (b, 3) LPS mm: the nodes' current (deformed) positions; matchable (b,) bool: not on
    the EE cut; nearest_vertex (b,): each node's nearest EI vertex; vertex_matchable (p,) bool:
    EI vertices not on the EI cut; target_view: the EI lung's. A node is kept when it is real lung
    surface, its closest EI point is too, and it has not moved out of the EI view: the mechanics
    carries the others."""
    return matchable & vertex_matchable[nearest_vertex] & ~target_view.outside(positions)


def backward_kept(vertex_matchable: np.ndarray, nearest_node: np.ndarray, matchable: np.ndarray) -> np.ndarray:
    """Which EI vertices may pull the EE surface (and count in its error): (p,) bool. An EI vertex
    is kept when it is real lung surface (vertex_matchable (p,) bool) and its nearest EE surface
    node (nearest_node (p,), into matchable (b,) bool) is too: an EI vertex nearest the EE cut
    stands for tissue the EE scan did not see."""
    return vertex_matchable & matchable[nearest_node]


def cut_triangles(view: FieldOfView, points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(t,) bool: the triangles (t, 3) of a surface (points (p, 3) LPS mm) whose centroid lies
    outside the view, i.e. on the cap (or its rounded rim) that closes the lung at the cut."""
    return view.outside(np.asarray(points, dtype=float)[np.asarray(triangles)].mean(axis=1))


def cut_record(view: FieldOfView, points: np.ndarray, triangles: np.ndarray) -> dict:
    """The JSON-ready record of one lung's cut (``summary.json`` ``field_of_view.ee`` / ``.ei``):
    ``cut`` (bool), ``faces`` (``GridFace.as_dict`` with the face's ``margin_mm`` and the area of
    the surface (points (p, 3) LPS mm, triangles (t, 3)) outside the view next to it,
    ``cut_area_mm2``), and over the whole surface ``surface_area_mm2``, ``cut_area_mm2`` and
    ``cut_fraction`` (a triangle next to two faces counts once)."""
    _, areas = facet_normals(np.asarray(points, dtype=float), np.asarray(triangles))
    centroids = np.asarray(points, dtype=float)[np.asarray(triangles)].mean(axis=1)
    beyond = view.beyond_mm(centroids) > -np.asarray(view.margins_mm)  # (t, f)
    total, cut = float(areas.sum()), float(areas[beyond.any(axis=1)].sum())
    faces = [{**face.as_dict(), "margin_mm": margin, "cut_area_mm2": float(areas[beyond[:, f]].sum())}
             for f, (face, margin) in enumerate(zip(view.faces, view.margins_mm))]
    return {"cut": view.cut, "faces": faces, "surface_area_mm2": total, "cut_area_mm2": cut,
            "cut_fraction": cut / total if total > 0 else 0.0}


def cut_description(summary: dict) -> str | None:
    """The lungs a field of view cuts and where, from a run's ``summary.json``, e.g. "EI: inferior"
    or "EE: superior; EI: inferior, left" ("" when none; None for a summary from before issue 31,
    which did not look)."""
    views = summary.get("field_of_view")
    if views is None:
        return None
    return "; ".join(f"{name.upper()}: " + ", ".join(face["direction"] for face in views[name]["faces"])
                     for name in ("ee", "ei") if views[name]["cut"])


def warn_if_cut(what: str, record: dict) -> None:
    """Log a warning naming the lung (``what``, e.g. "EI"), the cut faces and the share of its
    surface they make, when ``record`` (``cut_record``) says it is cut; only a note (info) when no
    surface reaches the faces (the voxels there were a small part the mask's clean-up dropped)."""
    if not record["cut"]:
        return
    faces = ", ".join(f"{face['axis']} = {face['index']} ({face['direction']}, {face['voxels']} voxels)"
                      for face in record["faces"])
    if record["cut_area_mm2"] == 0.0:
        log.info("the %s lung mask touches the border of its grid at %s, but its surface does not reach it (only "
                 "small parts that the clean-up dropped lie there)", what, faces)
        return
    log.warning("the %s lung mask touches the border of its grid at %s: it is cut by the field of view, and "
                "%.1f %% of its surface there is the scan's edge, not the lung's; that part is left out of the "
                "surface matching and of the real-surface error", what, faces, 100.0 * record["cut_fraction"])


def real_surface(reference: np.ndarray, predicted: np.ndarray, ei_points: np.ndarray, ee_view: FieldOfView,
                 ei_view: FieldOfView) -> tuple[np.ndarray, np.ndarray]:
    """The real lung surface of a fitted state, for its surface error, by the fits' rule
    (``forward_kept``, ``backward_kept``): (predicted nodes kept (n,) bool, EI vertices kept (p,)
    bool). reference (n, 3) and predicted (n, 3): the EE boundary nodes before and after the fit,
    LPS mm; ei_points (p, 3): the EI surface's vertices; ee_view, ei_view: the lungs' views."""
    real_nodes = ~ee_view.outside(reference)
    real_vertices = ~ei_view.outside(ei_points)
    _, nearest_vertex = cKDTree(ei_points).query(predicted)
    _, nearest_node = cKDTree(predicted).query(ei_points)
    return (forward_kept(predicted, real_nodes, nearest_vertex, real_vertices, ei_view),
            backward_kept(real_vertices, nearest_node, real_nodes))
