"""Boundary regions of the EE mesh: which surface the lung touches at each boundary facet.

Every boundary facet gets one code:

=====  ============  ==========================================================
code   name          meaning
=====  ============  ==========================================================
0      free          no load, no support (reserved: no rule assigns it)
1      fixed         airways / hilum: displacement held at zero; with ``hilum``
                     translate at its lung's fitted rigid shift, and deform
                     releases it in the hyperelastic and image steps
2      diaphragm     base of the lung, pulled caudally by the diaphragm
3      rib_cage      lateral, anterior, posterior and apical pleura
4      mediastinal   medial surface facing the heart and the other lung
=====  ============  ==========================================================

Automatic rules (all in LPS mm, +z superior, +x patient left), with facet normals averaged over a
disc of ``normal_radius_mm`` so staircase or lattice normals do not decide the label:

1. diaphragm: smoothed outward normal points caudally (n_z < -cos 50°) and the facet lies in the
   lower 60 % of its lung's superior-inferior extent;
2. mediastinal: not diaphragm, and the smoothed normal points toward the body midline
   (n · m > cos 60°, m = unit x-vector toward the midline, the midline being the x of the centroid
   of the whole mesh) and the facet lies in the medial half of its lung (when both lungs form one
   mesh, as touching masks do: the medial half of its side of the midline);
3. rib cage: everything else.
4. fixed: facets within half a mesh size of the fixed-region mask when one is given;
   otherwise (a reported fallback) each lung's mediastinal facets within ``hilum_radius_mm`` of the
   point of its mediastinal surface nearest the area-weighted centre of that surface — where the
   main bronchus and vessels enter (one hilum per side of the midline when both lungs form one mesh).

Override: a diaphragm mask relabels the facets within half a mesh size of it as diaphragm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy import ndimage
from scipy.spatial import cKDTree

from .geometry import ImageGeometry
from .io import InputError
from .mesh import TetMesh, facet_normals, node_components
from .resample import sample_field

FREE, FIXED, DIAPHRAGM, RIB_CAGE, MEDIASTINAL = 0, 1, 2, 3, 4
REGION_NAMES = {FREE: "free", FIXED: "fixed", DIAPHRAGM: "diaphragm", RIB_CAGE: "rib_cage",
                MEDIASTINAL: "mediastinal"}


@dataclass(frozen=True)
class BoundaryRegions:
    """Region labels of the boundary facets of one mesh.

    facets: (f, 3) outward boundary triangles; labels: (f,) codes above; facet_lung: (f,) index of
    the mesh component (lung) each facet belongs to; fixed_nodes: sorted node indices held fixed;
    fixed_source: "mask" or "automatic hilum" (the fallback); notes: human-readable decisions.
    """

    facets: np.ndarray
    labels: np.ndarray
    facet_lung: np.ndarray
    fixed_nodes: np.ndarray
    fixed_source: str
    notes: tuple[str, ...] = ()

    def counts(self) -> dict[str, int]:
        return {name: int(np.sum(self.labels == code)) for code, name in REGION_NAMES.items()}


def surface_smoothing_weights(positions: np.ndarray, radius_mm: float, part: np.ndarray | None = None) -> sp.csr_matrix:
    """Gaussian weights exp(-2 (d / r)^2) between points (f, 3) LPS mm closer than r, 1 on the
    diagonal; with ``part`` (f,) labels (the lung of each point) points of different parts get no
    weight, so the two lungs never mix across the mediastinal gap. Returns (f, f) CSR."""
    pairs = _gaussian_pair_weights(positions, positions, radius_mm, part, part)
    pairs.setdiag(1.0)
    return pairs.tocsr()


def _gaussian_pair_weights(targets: np.ndarray, sources: np.ndarray, radius_mm: float,
                           target_part: np.ndarray | None, source_part: np.ndarray | None) -> sp.coo_matrix:
    """(t, s) COO weights exp(-2 (d / r)^2) between targets (t, 3) and sources (s, 3) closer than
    r (pairs at distance 0 included), 0 between different parts when the parts are given."""
    pairs = cKDTree(targets).sparse_distance_matrix(cKDTree(sources), radius_mm, output_type="coo_matrix")
    pairs.data = np.exp(-2.0 * (pairs.data / radius_mm) ** 2)
    if target_part is not None:
        pairs.data[target_part[pairs.row] != source_part[pairs.col]] = 0.0
    return pairs


#: Facets per cube (on average) from which smoothed_facet_normals sums the sources per cube.
CUBE_FACETS = 3


def smoothed_facet_normals(points: np.ndarray, facets: np.ndarray, radius_mm: float,
                           facet_lung: np.ndarray | None = None) -> np.ndarray:
    """Gaussian-weighted (``surface_smoothing_weights``) average of the area-weighted facet normals
    of the same lung (when facet_lung is given) within radius_mm, renormalised. points (n, 3)
    LPS mm, facets (f, 3). Returns (f, 3) unit vectors.

    When the facets are much denser than the radius (at least ``CUBE_FACETS`` per cube of
    radius_mm / 4 on average, e.g. the 4 mm floor at 1 M phantom tets: ~700 facets per disc), the
    sources are first summed per lung over those cubes (area-weighted centroid, summed
    area-weighted normal), ~50 per disc: 0.9 s instead of 22 s there, normals within 3.5 deg
    (mean 0.4 deg) of the facet-by-facet sum. Other meshes (the usual radius of 3 mesh sizes)
    get the facet-by-facet sum."""
    normals, areas = facet_normals(points, facets)
    centroids = points[facets].mean(axis=1)
    weighted = normals * areas[:, None]
    if len(facets) == 0:
        return np.zeros((0, 3))
    lung = np.zeros(len(facets), dtype=np.int64) if facet_lung is None else np.asarray(facet_lung, dtype=np.int64)
    cube = np.floor((centroids - centroids.min(axis=0)) / (0.25 * radius_mm)).astype(np.int64)
    _, source, counts = np.unique(np.column_stack([lung, cube]), axis=0, return_inverse=True, return_counts=True)
    if len(facets) < CUBE_FACETS * len(counts):
        summed = surface_smoothing_weights(centroids, radius_mm, facet_lung) @ weighted
        return summed / np.maximum(np.linalg.norm(summed, axis=1), 1e-300)[:, None]
    source = source.ravel()
    cube_normal = np.stack([np.bincount(source, weighted[:, a], len(counts)) for a in range(3)], axis=1)
    cube_area = np.bincount(source, areas, len(counts))
    plain = cube_area <= 0  # only degenerate facets: their plain mean, not 0 / 0
    centre_weight = np.where(plain[source], 1.0, areas)
    cube_centre = np.stack([np.bincount(source, centre_weight * centroids[:, a], len(counts)) for a in range(3)],
                           axis=1) / np.bincount(source, centre_weight, len(counts))[:, None]
    cube_lung = np.zeros(len(counts), dtype=np.int64)
    cube_lung[source] = lung
    summed = _gaussian_pair_weights(centroids, cube_centre, radius_mm, lung, cube_lung).tocsr() @ cube_normal
    return summed / np.maximum(np.linalg.norm(summed, axis=1), 1e-300)[:, None]


def _distance_to_mask_mm(mask: np.ndarray, geometry: ImageGeometry, points: np.ndarray) -> np.ndarray:
    """Distance (mm) from each LPS point to the nearest voxel of mask (0 inside)."""
    distance = ndimage.distance_transform_edt(~mask, sampling=geometry.spacing[::-1])
    return sample_field(distance, geometry, points, order=1, outside="nearest")


def automatic_labels(points: np.ndarray, facets: np.ndarray, facet_lung: np.ndarray,
                     normal_radius_mm: float) -> np.ndarray:
    """Diaphragm / mediastinal / rib-cage codes (f,) from smoothed normals and position (rules 1-3).
    points (n, 3) LPS mm (the rules read +z as superior and x across the body midline); facets
    (f, 3) node indices; facet_lung (f,) component of each facet."""
    normals = smoothed_facet_normals(points, facets, normal_radius_mm, facet_lung)
    centroids = points[facets].mean(axis=1)
    midline_x = points.mean(axis=0)[0]
    labels = np.full(len(facets), RIB_CAGE, dtype=np.int8)
    for lung in np.unique(facet_lung):
        sel = facet_lung == lung
        z = centroids[sel, 2]
        z_low, z_high = z.min(), z.max()
        lower = z <= z_low + 0.6 * (z_high - z_low)
        diaphragm = (normals[sel, 2] < -np.cos(np.radians(50.0))) & lower
        # medial direction per facet: toward the midline from the facet's own side, so a mesh
        # holding both lungs (touching masks) gets both medial walls
        offset = centroids[sel, 0] - midline_x
        toward_mid = np.where(offset > 0, -1.0, 1.0)
        side_extent = np.where(offset > 0, max(offset.max(), 1e-9), max(-offset.min(), 1e-9))
        medial_half = np.abs(offset) <= 0.5 * side_extent
        if len(np.unique(facet_lung)) > 1:  # separate lungs: the medial half of this lung
            lung_x = centroids[sel, 0].mean()
            toward = np.sign(midline_x - lung_x) or 1.0
            toward_mid = np.full(sel.sum(), toward)
            medial_half = (centroids[sel, 0] - lung_x) * toward >= 0
        mediastinal = ~diaphragm & medial_half & (normals[sel, 0] * toward_mid > np.cos(np.radians(60.0)))
        sub = labels[sel]
        sub[diaphragm] = DIAPHRAGM
        sub[mediastinal] = MEDIASTINAL
        labels[sel] = sub
    return labels


def automatic_hilum(points: np.ndarray, facets: np.ndarray, labels: np.ndarray,
                    facet_lung: np.ndarray, radius_mm: float) -> np.ndarray:
    """Boolean (f,) of the facets chosen as the hilum of each lung (rule 4, fallback). points
    (n, 3) LPS mm (x across the body midline), facets (f, 3), labels and facet_lung (f,)."""
    _, areas = facet_normals(points, facets)
    centroids = points[facets].mean(axis=1)
    chosen = np.zeros(len(facets), dtype=bool)
    midline_x = points.mean(axis=0)[0]
    groups = [facet_lung == lung for lung in np.unique(facet_lung)]
    if len(groups) == 1:  # both lungs in one mesh: one hilum on each side of the midline
        side = centroids[:, 0] > midline_x
        groups = [g for g in (side, ~side) if (g & (labels == MEDIASTINAL)).any()] or groups
    for group in groups:
        medial = group & (labels == MEDIASTINAL)
        if not medial.any():
            medial = group
        centre = np.average(centroids[medial], axis=0, weights=areas[medial])
        nearest = centroids[medial][np.argmin(np.linalg.norm(centroids[medial] - centre, axis=1))]
        chosen |= medial & (np.linalg.norm(centroids - nearest, axis=1) <= radius_mm)
    return chosen


def label_boundary(
    mesh: TetMesh,
    facets: np.ndarray,
    mesh_size_mm: float,
    fixed_mask: np.ndarray | None = None,
    fixed_geometry: ImageGeometry | None = None,
    diaphragm_mask: np.ndarray | None = None,
    diaphragm_geometry: ImageGeometry | None = None,
    normal_radius_mm: float | None = None,
    hilum_radius_mm: float | None = None,
) -> BoundaryRegions:
    """Label every boundary facet (f, 3) of ``mesh`` (LPS mm) and choose the fixed nodes.

    Masks are boolean (k, j, i) on their own geometry.
    Raises InputError when a fixed mask is given but touches no facet of some lung.
    """
    points = mesh.points
    n_lungs, node_lung = node_components(mesh.n_nodes, mesh.tets)
    facet_lung = node_lung[facets[:, 0]]
    radius = normal_radius_mm if normal_radius_mm is not None else max(3.0 * mesh_size_mm, 4.0)
    labels = automatic_labels(points, facets, facet_lung, radius)
    centroids = points[facets].mean(axis=1)
    notes = [f"{n_lungs} lung component(s); normals averaged over {radius:.1f} mm"]

    if diaphragm_mask is not None:
        hit = _distance_to_mask_mm(diaphragm_mask, diaphragm_geometry, centroids) <= 0.5 * mesh_size_mm
        labels[hit] = DIAPHRAGM
        notes.append(f"diaphragm mask relabelled {int(hit.sum())} facets")

    if fixed_mask is not None:
        if not fixed_mask.any():
            raise InputError("the fixed-region mask is empty: give a mask of the airways/hilum, or omit it "
                             "to use the automatic hilum")
        fixed = _distance_to_mask_mm(fixed_mask, fixed_geometry, centroids) <= 0.5 * mesh_size_mm
        missing = [lung for lung in range(n_lungs) if not fixed[facet_lung == lung].any()]
        if missing:
            centres = [np.round(points[node_lung == lung].mean(axis=0), 1).tolist() for lung in missing]
            raise InputError(
                f"the fixed-region mask does not touch lung component(s) {missing} (centroids LPS mm "
                f"{centres}): every lung must be anchored; extend the mask over each lung's hilum/airways")
        source = "mask"
    else:
        h_radius = hilum_radius_mm if hilum_radius_mm is not None else max(2.5 * mesh_size_mm, 3.0)
        fixed = automatic_hilum(points, facets, labels, facet_lung, h_radius)
        source = "automatic hilum"
        notes.append(f"no fixed mask: fixed the hilum of each lung ({h_radius:.1f} mm radius, fallback)")
    labels[fixed] = FIXED
    fixed_nodes = np.unique(facets[labels == FIXED])
    return BoundaryRegions(facets, labels, facet_lung, fixed_nodes, source, tuple(notes))
