"""Matched landmarks: points of the EE lung (airway and vessel branch points) and where they are
at EI, as a data term of every fit.

Files hold one point per row, in world millimetres:
- CSV with a header naming ``x,y,z`` (any order, case-insensitive), optional ``label`` and
  ``weight`` columns; LPS unless read with ``frame="ras"``.
- Slicer markups JSON (``.mrk.json``): the control points of its first markup, in its own
  ``coordinateSystem`` (LPS or RAS; a file without one is read in ``frame``).
- Slicer's legacy ``.fcsv``: its ``# CoordinateSystem`` line (LPS, RAS, or 1 / 0 as older Slicer
  wrote them) and its ``# columns`` line.

Everything returned is LPS mm, points (l, 3). Landmark l of the EE file matches landmark l of the
EI file. In the fit, each EE landmark X_l is located in its tet and pulls the displacement of the
tissue around it (the Gaussian-weighted mean over its lung's nodes within two radii, or with radius
0 the displacement interpolated at X_l) toward Y_l - X_l with a spring of stiffness W w_l E h (mN/mm): W the landmark weight (``--landmark-weight``), w_l the file's weight column
(1 without it), E the mean Young's modulus and h the mesh size, so that W = 1 pulls about as hard
as the surface spring of one boundary node (E / h times its vertex area, about h^2).
"""

from __future__ import annotations

import csv
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from .io import InputError
from .mesh import TetMesh, tet_signed_volumes

log = logging.getLogger(__name__)

LANDMARK_FRAMES = ("lps", "ras")
#: the landmark springs' stiffness in units of E h by default, and the radius of the tissue each
#: moves as a fraction of the EE lung's height (superior-inferior extent): chosen on COPD 1 alone
#: (30 random points, seeds 0 and 2; W 30 / 100 / 1000 and R 0 / 10 / 15 / 20 / 30 mm tried with
#: the springs and the hyperelastic step; 20 mm is 6 % of its 322 mm) and validated on the other
#: cases, counts and seeds (benchmarks/validate_landmarks.py, README *Landmarks*)
DEFAULT_LANDMARK_WEIGHT = 30.0
LANDMARK_RADIUS_FRACTION = 0.06
#: an EE landmark farther than this from the EE lung whose EI partner is also farther than this
#: from the EI lung is in no frame of these scans (RAS read as LPS, another patient): refused
FAR_OUTSIDE_MM = 20.0
_RAS = np.array([-1.0, -1.0, 1.0])  # LPS <-> RAS: negate x and y


@dataclass(frozen=True)
class Landmarks:
    """Points (l, 3) LPS mm with their labels (l,) and relative weights (l,) > 0, read from
    ``source`` (named in error messages)."""

    points: np.ndarray
    labels: tuple[str, ...]
    weights: np.ndarray
    source: str

    def __len__(self) -> int:
        return len(self.points)


@dataclass(frozen=True)
class LandmarkPairs:
    """Matched EE and EI landmarks, the same count in the same order (``pair_landmarks``)."""

    ee: Landmarks
    ei: Landmarks

    @property
    def motion_mm(self) -> np.ndarray:
        """Y_l - X_l (l, 3) LPS mm: the displacement each EE landmark should get."""
        return self.ei.points - self.ee.points


def read_landmarks(path: str | Path, frame: str = "lps") -> Landmarks:
    """Landmarks from a CSV, ``.mrk.json`` or ``.fcsv`` file (module docstring), LPS mm. frame:
    "lps" or "ras", the frame of a CSV (and of a markups file that names none). InputError naming
    the file and the row for an empty file, a missing column, a wrong column count, a value that is
    not a finite number, a weight that is not positive, or two identical points."""
    path = Path(path)
    if frame not in LANDMARK_FRAMES:
        raise InputError(f"unknown landmark frame {frame!r}; choose lps or ras")
    if not path.is_file():
        raise InputError(f"{path}: landmark file not found")
    name = path.name.lower()
    if name.endswith(".mrk.json") or name.endswith(".json"):
        rows, file_frame = _markups_json_rows(path)
    elif name.endswith(".fcsv"):
        rows, file_frame = _fcsv_rows(path)
    else:
        rows, file_frame = _csv_rows(path), None
    if not rows:
        raise InputError(f"{path}: no landmarks in the file; give one point per row")
    points = np.array([row[0] for row in rows], dtype=float)
    weights = np.array([row[2] for row in rows], dtype=float)
    if (file_frame or frame) == "ras":
        points = points * _RAS
    unique, first, counts = np.unique(points, axis=0, return_index=True, return_counts=True)
    if np.any(counts > 1):
        twice = np.flatnonzero(np.all(points == unique[counts > 1][0], axis=1))
        raise InputError(f"{path}: landmarks {twice[0] + 1} and {twice[1] + 1} are the same point "
                         f"{tuple(np.round(points[twice[0]], 3))}; remove the duplicate")
    return Landmarks(points, tuple(row[1] for row in rows), weights, str(path))


def _number(text: str, path: Path, row: int, column: str) -> float:
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise InputError(f"{path}: row {row}: {column} = {text!r} is not a number") from None
    if not np.isfinite(value):
        raise InputError(f"{path}: row {row}: {column} = {text!r} is not a finite number")
    return value


def _weight(text: str | None, path: Path, row: int) -> float:
    if text is None or not str(text).strip():
        return 1.0
    value = _number(text, path, row, "weight")
    if value <= 0:
        raise InputError(f"{path}: row {row}: weight {value:g} must be positive")
    return value


def _csv_rows(path: Path) -> list:
    """(xyz, label, weight) per row of a CSV whose header names x, y, z (row numbers count the
    header as row 1)."""
    with open(path, newline="") as handle:
        lines = [line for line in handle if line.strip()]
    if not lines:
        return []
    reader = csv.reader(lines)
    header = [column.strip().lower() for column in next(reader)]
    missing = [axis for axis in "xyz" if axis not in header]
    if missing:
        raise InputError(f"{path}: the header {','.join(header)} has no column {', '.join(missing)}; the first "
                         "row must name x,y,z (and optionally label, weight)")
    index = {name: header.index(name) for name in ("x", "y", "z", "label", "weight") if name in header}
    rows = []
    for row_number, row in enumerate(reader, start=2):
        if len(row) != len(header):
            raise InputError(f"{path}: row {row_number} has {len(row)} columns, the header {len(header)}")
        xyz = [_number(row[index[axis]], path, row_number, axis) for axis in "xyz"]
        label = row[index["label"]].strip() if "label" in index else str(row_number - 1)
        rows.append((xyz, label, _weight(row[index["weight"]] if "weight" in index else None, path, row_number)))
    return rows


def _markups_json_rows(path: Path):
    """(xyz, label, 1) per control point of the file's first markup, and its frame (None when it
    names none)."""
    try:
        document = json.loads(path.read_text())
        markup = document["markups"][0]
    except (ValueError, KeyError, IndexError, TypeError):
        raise InputError(f"{path}: not a Slicer markups file (no 'markups' list); save the point list as "
                         ".mrk.json from Slicer") from None
    system = markup.get("coordinateSystem")
    if system is not None and str(system).upper() not in ("LPS", "RAS"):
        raise InputError(f"{path}: unknown coordinateSystem {system!r}; expected LPS or RAS")
    rows = []
    for number, point in enumerate(markup.get("controlPoints") or [], start=1):
        position = point.get("position") if isinstance(point, dict) else None
        if not isinstance(position, list) or len(position) != 3:
            raise InputError(f"{path}: control point {number} has no 3-D position")
        xyz = [_number(value, path, number, axis) for value, axis in zip(position, "xyz")]
        rows.append((xyz, str(point.get("label") or number), 1.0))
    return rows, None if system is None else str(system).lower()


def _fcsv_rows(path: Path):
    """(xyz, label, 1) per row of a Slicer .fcsv, and its frame (None when the file names none)."""
    frame, columns, rows = None, ["id", "x", "y", "z"], []
    for row_number, line in enumerate(path.read_text().splitlines(), start=1):
        if line.startswith("#"):
            key, _, value = line.lstrip("#").partition("=")
            key, value = key.strip().lower(), value.strip()
            if key == "coordinatesystem":
                frame = {"0": "ras", "ras": "ras", "1": "lps", "lps": "lps"}.get(value.lower())
                if frame is None:
                    raise InputError(f"{path}: line {row_number}: unknown CoordinateSystem {value!r}")
            elif key == "columns":
                columns = [c.strip().lower() for c in value.split(",")]
            continue
        if not line.strip():
            continue
        cells = line.split(",")
        if len(cells) < min(len(columns), 4):
            raise InputError(f"{path}: line {row_number} has {len(cells)} columns, the header {len(columns)}")
        at = {name: i for i, name in enumerate(columns)}
        xyz = [_number(cells[at[axis]], path, row_number, axis) for axis in "xyz"]
        label = cells[at["label"]].strip() if "label" in at and at["label"] < len(cells) else str(len(rows) + 1)
        rows.append((xyz, label or str(len(rows) + 1), 1.0))
    return rows, frame


def pair_landmarks(ee: Landmarks, ei: Landmarks) -> LandmarkPairs:
    """The two files as matched pairs; InputError when their counts differ. The weights of the EE
    file are the pairs' (an EI weight column is read but only the EE one counts)."""
    if len(ee) != len(ei):
        raise InputError(f"{ee.source} has {len(ee)} landmarks and {ei.source} {len(ei)}: landmark l of one "
                         "file must match landmark l of the other")
    return LandmarkPairs(ee, ei)


def read_landmark_pairs(ee_path: str | Path, ei_path: str | Path, frame: str = "lps") -> LandmarkPairs:
    """``read_landmarks`` of both files, paired (``pair_landmarks``)."""
    return pair_landmarks(read_landmarks(ee_path, frame), read_landmarks(ei_path, frame))


@dataclass(frozen=True)
class PlacedLandmarks:
    """Landmark pairs located in the EE mesh: tet (l,) (-1 outside the mesh), barycentric
    weights (l, 4), and ``used`` (l,) bool, the ones inside."""

    pairs: LandmarkPairs
    tets: np.ndarray
    barycentric: np.ndarray

    @property
    def used(self) -> np.ndarray:
        return self.tets >= 0

    def displacement_at(self, mesh: TetMesh, displacement: np.ndarray) -> np.ndarray:
        """The P1 displacement (l, 3) mm of nodal displacement (n, 3) at the used landmarks (NaN
        at the others)."""
        out = np.full((len(self.tets), 3), np.nan)
        used = self.used
        out[used] = np.einsum("la,lai->li", self.barycentric[used], displacement[mesh.tets[self.tets[used]]])
        return out


def place_landmarks(mesh: TetMesh, pairs: LandmarkPairs, ee_boundary_points: np.ndarray,
                    ei_surface_points: np.ndarray) -> PlacedLandmarks:
    """Locate the EE landmarks in the EE mesh (LPS mm). Those outside it are reported by index and
    left out of the fit. InputError for a landmark far outside both lungs (more than
    ``FAR_OUTSIDE_MM`` from the EE mesh's boundary points (b, 3) and its partner as far from the EI
    surface points (p, 3)): those files are not in the scans' frame."""
    from .resample import locate_points

    tets, barycentric = locate_points(mesh, pairs.ee.points)
    outside = np.flatnonzero(tets < 0)
    if len(outside):
        to_ee, _ = cKDTree(ee_boundary_points).query(pairs.ee.points[outside])
        to_ei, _ = cKDTree(ei_surface_points).query(pairs.ei.points[outside])
        far = outside[(to_ee > FAR_OUTSIDE_MM) & (to_ei > FAR_OUTSIDE_MM)]
        if len(far):
            l = far[0]
            raise InputError(f"{pairs.ee.source}: landmark {l + 1} ({pairs.ee.labels[l]}) lies "
                             f"{to_ee[outside == l][0]:.0f} mm outside the EE lung and its partner in "
                             f"{pairs.ei.source} {to_ei[outside == l][0]:.0f} mm outside the EI lung "
                             f"({len(far)} such points): check the files' frame (--landmarks-frame lps|ras) "
                             "and that they belong to these scans")
        log.warning("landmarks %s lie outside the EE lung mesh and are left out of the fit",
                    ", ".join(str(l + 1) for l in outside))
    return PlacedLandmarks(pairs, tets, barycentric)


def landmark_term(mesh: TetMesh, placed: PlacedLandmarks, stiffness_mn_per_mm: float, radius_mm: float = 0.0):
    """The fit term (``fit.terms.LinearResiduals``) of the used landmarks: each pulls the
    displacement of its neighbourhood toward Y_l - X_l with stiffness_mn_per_mm times its weight
    (per axis). radius_mm 0: the displacement interpolated at X_l itself; R > 0: the Gaussian-
    weighted mean displacement of the tissue of its lung within 2 R of X_l (each node weighted by
    exp(-d^2 / 2R^2) times its share of the volume, a quarter of its tets'), so that a landmark says
    how the tissue around it moves, not only the point. Its Hessian couples every pair of a
    neighbourhood's dofs (30 landmarks on the COPD meshes: 57-98 M entries), so the solvers take it
    as a ``fem.LowRank``, never formed."""
    from .fit.terms import node_mean_targets, point_targets

    used = placed.used
    weights = stiffness_mn_per_mm * placed.pairs.ee.weights[used]
    if radius_mm <= 0:
        return point_targets("landmarks", mesh.tets, mesh.n_nodes, placed.tets[used], placed.barycentric[used],
                             placed.pairs.motion_mm[used], weights)
    import scipy.sparse as sp

    from .mesh import node_components

    centres = placed.pairs.ee.points[used]
    lung = node_components(mesh.n_nodes, mesh.tets)[1]
    centre_lung = lung[mesh.tets[placed.tets[used], 0]]
    near = [np.asarray(n, dtype=np.int64) for n in cKDTree(mesh.points).query_ball_point(centres, 2.0 * radius_mm)]
    rows = np.repeat(np.arange(len(centres)), [len(n) for n in near])
    nodes = np.concatenate(near)
    same = lung[nodes] == centre_lung[rows]  # one lung's tissue only
    rows, nodes = rows[same], nodes[same]
    if np.any(np.bincount(rows, minlength=len(centres)) == 0):  # no node of its lung within 2R: its tet's node
        lonely = np.flatnonzero(np.bincount(rows, minlength=len(centres)) == 0)
        rows = np.concatenate([rows, lonely])
        nodes = np.concatenate([nodes, mesh.tets[placed.tets[used][lonely], 0]])
    # each node stands for its share of the tissue (a quarter of its tets' volume), so that the mean
    # is over the volume, not over the nodes, which a graded mesh crowds near the surface
    volume = np.bincount(mesh.tets.ravel(), np.repeat(np.abs(tet_signed_volumes(mesh.points, mesh.tets)) / 4.0, 4),
                         minlength=mesh.n_nodes)
    kernel = volume[nodes] * np.exp(-0.5 * np.sum((mesh.points[nodes] - centres[rows]) ** 2, axis=1) / radius_mm**2)
    kernel /= np.bincount(rows, kernel, minlength=len(centres))[rows]
    node_weights = sp.csr_matrix((kernel, (rows, nodes)), shape=(len(centres), mesh.n_nodes))
    return node_mean_targets("landmarks", node_weights, placed.pairs.motion_mm[used], weights)


def landmark_residuals(mesh: TetMesh, placed: PlacedLandmarks, displacement: np.ndarray) -> dict:
    """Per landmark (LPS mm): the predicted EI position X + u(X) (NaN where not used), the residual
    |X + u(X) - Y| after the fit and |X - Y| before (no motion)."""
    pairs = placed.pairs
    predicted = pairs.ee.points + placed.displacement_at(mesh, displacement)
    return {"predicted": predicted, "after_mm": np.linalg.norm(predicted - pairs.ei.points, axis=1),
            "before_mm": np.linalg.norm(pairs.motion_mm, axis=1)}


def landmark_summary(placed: PlacedLandmarks, residuals: dict, weight: float) -> dict:
    """The ``landmarks`` record of summary.json: counts used and skipped (1-based indices of the
    skipped), the weight, and mean and max residual before and after the fit over the used ones."""
    used = placed.used

    def stats(values: np.ndarray) -> dict:
        return {"mean": float(values.mean()), "max": float(values.max())} if values.size else {}

    return {"count": int(len(used)), "used": int(used.sum()), "skipped": int((~used).sum()),
            "skipped_indices": [int(i) + 1 for i in np.flatnonzero(~used)], "weight": float(weight),
            "frame": "LPS", "residual_before_mm": stats(residuals["before_mm"][used]),
            "residual_after_mm": stats(residuals["after_mm"][used])}


def write_landmarks_csv(path: Path, placed: PlacedLandmarks, residuals: dict) -> None:
    """landmarks.csv: index (1-based), label, used, the EE, EI and predicted EI points (LPS mm)
    and the residuals before and after the fit (mm)."""
    pairs = placed.pairs
    header = ["index", "label", "used", "ee_x", "ee_y", "ee_z", "ei_x", "ei_y", "ei_z", "predicted_x",
              "predicted_y", "predicted_z", "residual_before_mm", "residual_after_mm"]
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(header)
        for l in range(len(placed.tets)):
            writer.writerow([l + 1, pairs.ee.labels[l], int(placed.used[l]), *np.round(pairs.ee.points[l], 4),
                             *np.round(pairs.ei.points[l], 4), *np.round(residuals["predicted"][l], 4),
                             round(float(residuals["before_mm"][l]), 4), round(float(residuals["after_mm"][l]), 4)])
