"""Fitting the loads so that the deformed EE lung matches the EI lung.

Linear elasticity is linear in the loads. With K assembled and factorised once, each load pattern
f_k costs one solve, U_k = K^-1 f_k, and any combination u = u0 + sum_k a_k U_k is free. The
mismatch between the deformed EE boundary and the EI surface is measured point-to-plane, both ways:

    forward  (EE -> EI): r_s = n(q_s) . (x_s - q_s),  q_s the EI vertex nearest x_s = X_s + u_s
    backward (EI -> EE): r_t = n_t . (x_s(t) - y_t),   x_s(t) the deformed EE node nearest y_t

each weighted by the square root of its share of the surface area. For fixed correspondences r is
linear in a, so Gauss–Newton is a bounded linear least-squares solve (scipy ``lsq_linear``);
correspondences are re-found every iteration.

Coarse step: uniform outward normal traction per region and lung (the paper's diaphragm and
rib-cage pressures, plus the rib cage split into lateral/anterior/posterior thirds and the
mediastinal surface, which together span whole-surface pleural inflation).

Fine steps (on top of the coarse solution):
- ``pressure-field``: a smooth, spatially varying normal traction on each region (Gaussian
  radial basis functions on the surface), Tikhonov-regularised Gauss–Newton; the surface may slide.
- ``springs``: point-to-plane (sliding) penalty springs to the EI surface, K + alpha P re-solved
  as correspondences update.
- ``displacement``: the paper's: prescribe every boundary node's displacement toward its closest EI
  point, the correction smoothed over the surface, and solve for the interior.
- ``hyperelastic``: the sliding springs, forward then both ways, on the compressible neo-Hookean
  model, by projected Newton with a line search that admits no inverted element; it stops once
  its energy settles and keeps its least-energy state (``fine_hyperelastic``).

All positions LPS mm; tractions in kPa (positive pulls outward); displacements mm.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np
import scipy.sparse as sp
from scipy.optimize import lsq_linear
from scipy.spatial import cKDTree

from . import mechanics
from .mesh import TetMesh, facet_normals, node_components, tet_signed_volumes
from .regions import DIAPHRAGM, MEDIASTINAL, REGION_NAMES, RIB_CAGE, BoundaryRegions, surface_smoothing_weights
from .surfaces import vertex_normals

log = logging.getLogger(__name__)
Progress = Callable[[float, str], None]

#: ``fine_hyperelastic``'s most Newton iterations by default (it stops earlier once its energy
#: settles: after 9 on the phantoms, 18-27 on the real lungs; benchmarks/README.md, *When the
#: hyperelastic fit stops*), and how many of them use forward springs only.
HYPERELASTIC_ITERATIONS = 40
HYPERELASTIC_FORWARD = 4
#: the stopping rule: a relative fall of the energy that counts as progress, and how many two-way
#: iterations in a row without it end the fit
HYPERELASTIC_TOLERANCE = 1e-3
HYPERELASTIC_PATIENCE = 4
#: with a released hilum, the stiffness of the tethers holding the hilum nodes near their coarse
#: positions, relative to the surface springs' (0.1 and 0.01 fitted COPD 1 alike: the springs lead)
HILUM_TETHER = 0.1


@dataclass(frozen=True)
class TargetSurface:
    """The EI surface the deformed EE boundary must reach. points (p, 3) LPS mm, unit outward
    normals (p, 3), vertex areas (p,) mm^2."""

    points: np.ndarray
    normals: np.ndarray
    areas: np.ndarray

    @property
    def tree(self) -> cKDTree:
        return cKDTree(self.points)


def vertex_areas(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """One third of the area of every triangle around each vertex, (p,) mm^2."""
    _, areas = facet_normals(points, triangles)
    return np.bincount(triangles.ravel(), np.repeat(areas / 3.0, 3), minlength=len(points))


def subdivide(points: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One level of midpoint subdivision: every triangle (t, 3) becomes four, same orientation."""
    edges = np.sort(triangles[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)
    unique, inverse = np.unique(edges, axis=0, return_inverse=True)
    mid = len(points) + inverse.reshape(-1, 3)  # midpoints of edges 01, 12, 20
    a, b, c = triangles.T
    ab, bc, ca = mid.T
    new_triangles = np.concatenate([np.stack(t, axis=1) for t in
                                    ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))])
    return np.vstack([points, points[unique].mean(axis=1)]), new_triangles


def target_surface(points: np.ndarray, triangles: np.ndarray, max_edge_mm: float | None = None) -> TargetSurface:
    """The target of the fit from a closed, outward triangle surface (LPS mm). With max_edge_mm the
    triangles are subdivided until no edge is longer, so that the nearest target vertex is close to
    the true closest surface point."""
    while max_edge_mm is not None:
        edge = np.linalg.norm(points[triangles] - points[np.roll(triangles, 1, axis=1)], axis=2).max()
        if edge <= max_edge_mm:
            break
        points, triangles = subdivide(points, triangles)
    return TargetSurface(points, vertex_normals(points, triangles), vertex_areas(points, triangles))


@dataclass(frozen=True)
class LoadPattern:
    """One load pattern: ``load`` (3n,) is the consistent nodal force (mN) of a unit (1 kPa)
    outward traction; the fitted magnitude is bounded to [lower, upper] kPa."""

    name: str
    load: np.ndarray
    lower: float = 0.0
    upper: float = np.inf


@dataclass
class FitResult:
    """Fitted displacement (n, 3) LPS mm and the record of how it was found.

    rms_residual_mm is the fit's own surface measure at the returned state, and history that
    measure per iteration. The load fits (``fit_magnitudes``: the coarse fit and the pressure
    field) measure the symmetric point-to-plane mismatch, both directions area-weighted; the
    displacement, springs, hyperelastic and image steps measure the forward direction only
    (``surface_plane_rms``), from their starting state on. So the two are comparable within a
    step, not across; ``distance.surface_errors`` is the common yardstick."""

    displacement: np.ndarray
    magnitudes: dict[str, float]
    iterations: int
    rms_residual_mm: float
    history: list[float] = field(default_factory=list)
    info: dict = field(default_factory=dict)


# --------------------------------------------------------------------------- load patterns

def _rib_cage_sectors(points: np.ndarray, facets: np.ndarray, facet_lung: np.ndarray,
                      selected: np.ndarray) -> np.ndarray:
    """Split rib-cage facets into lateral (0), anterior (1) and posterior (2) thirds by the angle
    of the facet centroid around the lung's vertical axis (LPS: anterior is -y)."""
    centroids = points[facets].mean(axis=1)
    sector = np.zeros(len(facets), dtype=int)
    for lung in np.unique(facet_lung):
        sel = selected & (facet_lung == lung)
        if not sel.any():
            continue
        centre = centroids[facet_lung == lung].mean(axis=0)
        d = centroids[sel] - centre
        lateral = np.sign(centre[0] - points[:, 0].mean()) or 1.0
        angle = np.degrees(np.arctan2(d[:, 1], d[:, 0] * lateral))  # 0 lateral, -90 anterior, 90 posterior
        sector[sel] = np.where(np.abs(angle) <= 45.0, 0, np.where(angle < 0, 1, 2))
    return sector


def region_load_patterns(mesh: TetMesh, regions: BoundaryRegions, basis: str = "regional") -> list[LoadPattern]:
    """Uniform outward-traction patterns.

    basis "paper": one diaphragm and one rib-cage pressure for the whole mesh (the paper's two).
    basis "regional" (default): per lung, diaphragm, rib cage lateral / anterior / posterior,
    and mediastinal (which may push or pull); together they span whole-surface inflation.
    """
    points, facets = mesh.points, regions.facets
    groups: list[tuple[str, np.ndarray, float]] = []
    if basis == "paper":
        groups += [("diaphragm", regions.labels == DIAPHRAGM, 0.0),
                   ("rib_cage", regions.labels == RIB_CAGE, 0.0)]
    elif basis == "regional":
        rib = regions.labels == RIB_CAGE
        sector = _rib_cage_sectors(points, facets, regions.facet_lung, rib)
        for lung in np.unique(regions.facet_lung):
            in_lung = regions.facet_lung == lung
            groups.append((f"lung{lung}/diaphragm", in_lung & (regions.labels == DIAPHRAGM), 0.0))
            for code, part in enumerate(("lateral", "anterior", "posterior")):
                groups.append((f"lung{lung}/rib_cage_{part}", in_lung & rib & (sector == code), 0.0))
            groups.append((f"lung{lung}/mediastinal", in_lung & (regions.labels == MEDIASTINAL), -np.inf))
    else:
        raise ValueError(f"unknown load basis {basis!r}; use 'paper' or 'regional'")
    patterns = []
    for name, selected, lower in groups:
        if selected.sum() == 0:
            continue
        operator = mechanics.normal_traction_operator(points, facets[selected])
        patterns.append(LoadPattern(name, operator @ np.ones(mesh.n_nodes), lower=lower))
    return patterns


def grid_subsample(points: np.ndarray, spacing: float) -> np.ndarray:
    """Indices of one point (n, 3) per occupied cube of a grid of cell size ``spacing`` mm, the
    cubes aligned with the points' own axes (LPS here): a near-uniform subset about ``spacing``
    apart, in linear time."""
    order = np.lexsort(np.floor(points / spacing).T)
    cells = np.floor(points[order] / spacing).astype(np.int64)
    _, first = np.unique(cells, axis=0, return_index=True)
    return order[first]


def pressure_field_patterns(mesh: TetMesh, regions: BoundaryRegions, spacing_mm: float) -> list[LoadPattern]:
    """Smooth spatially varying normal traction: on each (lung, region) surface, Gaussian radial
    basis functions exp(-|X - c|^2 / (2 s^2)) with centres about ``spacing_mm`` apart (s = spacing),
    normalised to a partition of unity on that surface. Magnitudes are unbounded (kPa)."""
    points, facets = mesh.points, regions.facets
    patterns = []
    for lung in np.unique(regions.facet_lung):
        for code in (DIAPHRAGM, RIB_CAGE, MEDIASTINAL):
            selected = (regions.facet_lung == lung) & (regions.labels == code)
            if not selected.any():
                continue
            region_facets = facets[selected]
            nodes = np.unique(region_facets)
            centres = points[nodes[grid_subsample(points[nodes], spacing_mm)]]
            d2 = ((points[nodes, None, :] - centres[None, :, :]) ** 2).sum(axis=2)
            phi = np.exp(-d2 / (2.0 * spacing_mm**2))
            phi /= phi.sum(axis=1, keepdims=True)
            nodal = np.zeros((mesh.n_nodes, len(centres)))
            nodal[nodes] = phi
            loads = mechanics.normal_traction_operator(points, region_facets) @ nodal
            for j in range(len(centres)):
                patterns.append(LoadPattern(f"lung{lung}/{REGION_NAMES[code]}/rbf{j}", loads[:, j],
                                            lower=-np.inf))
    return patterns


# --------------------------------------------------------------------------- mismatch

@dataclass(frozen=True)
class SurfaceNodes:
    """Boundary nodes of the EE mesh that take part in the mismatch: node indices (b,), reference
    positions (b, 3) LPS mm and area weights (b,) mm^2. Fixed nodes are excluded."""

    nodes: np.ndarray
    reference: np.ndarray
    areas: np.ndarray


def surface_nodes(mesh: TetMesh, regions: BoundaryRegions) -> SurfaceNodes:
    """The boundary nodes that are not fixed, with their reference positions (b, 3) LPS mm and
    vertex areas (b,) mm^2: the nodes the surface fits move."""
    areas = vertex_areas(mesh.points, regions.facets)
    nodes = np.setdiff1d(np.unique(regions.facets), regions.fixed_nodes)
    return SurfaceNodes(nodes, mesh.points[nodes], areas[nodes])


def _sum_by_node(index: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """Sum rows of values (p, ...) into n bins by index (p,) (a vectorised scatter-add)."""
    flat = values.reshape(len(index), int(np.prod(values.shape[1:])))
    out = np.stack([np.bincount(index, flat[:, c], minlength=n) for c in range(flat.shape[1])], axis=1)
    return out.reshape(n, *values.shape[1:])


def linearised_mismatch(positions: np.ndarray, sensitivities: np.ndarray, surf: SurfaceNodes,
                        target: TargetSurface, target_tree: cKDTree) -> tuple[np.ndarray, np.ndarray, float]:
    """Point-to-plane residuals at the current surface positions (b, 3) LPS mm and their derivative
    with respect to the unknown magnitudes, sensitivities (b, 3, k) = d x_s / d a (mm per unit).

    Returns (jacobian (r, k), residual (r,), rms_mm). The forward terms are one row per EE node.
    The backward terms of all EI vertices whose nearest EE node is s form the quadratic
    x_s' A_s x_s - 2 b_s' x_s + c with A_s = sum w n n', which is written exactly (up to the
    constant) as three rows per node, Lambda^1/2 Q' x_s - Lambda^-1/2 Q' b_s (A_s = Q Lambda Q').
    Weights are sqrt(area share / 2), so rms_mm^2 is the area-weighted mean squared distance of
    both directions.
    """
    _, fwd = target_tree.query(positions)
    n_f = target.normals[fwd]
    w_f = np.sqrt(0.5 * surf.areas / surf.areas.sum())
    r_f = np.einsum("ij,ij->i", n_f, positions - target.points[fwd]) * w_f
    j_f = np.einsum("ij,ijk->ik", n_f, sensitivities) * w_f[:, None]

    _, bwd = cKDTree(positions).query(target.points)
    w2 = 0.5 * target.areas / target.areas.sum()
    n_b = target.normals
    plane_offset = np.einsum("ij,ij->i", n_b, target.points)
    distances = np.einsum("ij,ij->i", n_b, positions[bwd]) - plane_offset
    rms = float(np.sqrt(np.sum(r_f**2) + np.sum(w2 * distances**2)))
    b = len(positions)
    a_s = _sum_by_node(bwd, w2[:, None, None] * n_b[:, :, None] * n_b[:, None, :], b)
    b_s = _sum_by_node(bwd, (w2 * plane_offset)[:, None] * n_b, b)
    eigenvalues, q = np.linalg.eigh(a_s)
    keep = eigenvalues > 1e-12 * max(eigenvalues.max(), 1e-300)
    root = np.sqrt(np.where(keep, eigenvalues, 0.0))
    inv_root = np.where(keep, 1.0 / np.where(keep, root, 1.0), 0.0)
    qt_x = np.einsum("sji,sj->si", q, positions)
    qt_b = np.einsum("sji,sj->si", q, b_s)
    r_b = (root * qt_x - inv_root * qt_b)[keep]
    j_b = (root[:, :, None] * np.einsum("sji,sjk->sik", q, sensitivities))[keep]
    return np.vstack([j_f, j_b]), np.concatenate([r_f, r_b]), rms


def fit_magnitudes(
    base_displacement: np.ndarray,
    unit_displacements: np.ndarray,
    names: list[str],
    lower: np.ndarray,
    upper: np.ndarray,
    surf: SurfaceNodes,
    target: TargetSurface,
    regularisation: float = 0.0,
    max_iterations: int = 30,
    tolerance_mm: float = 1e-3,
    progress: Progress | None = None,
    regularised: np.ndarray | None = None,
) -> FitResult:
    """Gauss–Newton on the symmetric point-to-plane mismatch for u = u0 + U a.

    base_displacement: (n, 3) LPS mm. unit_displacements: (n, 3, k) LPS mm per kPa. Bounds (k,) in kPa.
    regularisation: Tikhonov weight on a, relative to the mean diagonal of J^T J, on the columns
    where ``regularised`` (k,) bool is True (default: all).
    Stops when the largest change of a surface displacement is below tolerance_mm, or when the
    residual has not improved over two iterations (the correspondences then only cycle).
    """
    k = unit_displacements.shape[2]
    a = np.clip(np.zeros(k), lower, upper)
    sens = unit_displacements[surf.nodes]
    tree = target.tree
    history: list[float] = []
    iterations = 0
    for iterations in range(1, max_iterations + 1):
        u_s = base_displacement[surf.nodes] + sens @ a
        jac, res, rms = linearised_mismatch(surf.reference + u_s, sens, surf, target, tree)
        history.append(rms)
        # residual is affine in a: res(a') = res + jac (a' - a) -> solve for a' directly
        rhs = jac @ a - res
        lhs = jac
        if regularisation > 0:
            penalised = np.ones(k, bool) if regularised is None else np.asarray(regularised, bool)
            lam = np.sqrt(regularisation * np.mean(np.sum(jac[:, penalised] ** 2, axis=0)))
            rows = np.eye(k)[penalised]
            lhs = np.vstack([jac, lam * rows])
            rhs = np.concatenate([rhs, np.zeros(len(rows))])
        a_new = lsq_linear(lhs, rhs, bounds=(lower, upper), method="bvls" if k <= 40 else "trf",
                           lsmr_tol="auto").x
        change = np.max(np.abs(sens @ (a_new - a))) if k else 0.0
        a = a_new
        if progress is not None:
            progress(iterations / max_iterations, f"iteration {iterations}: rms {history[-1]:.3f} mm")
        stalled = len(history) > 2 and history[-3] - history[-1] < 1e-4 * history[-1]
        if change < tolerance_mm or stalled:  # converged, or cycling between correspondences
            break
    u = base_displacement + unit_displacements @ a
    history.append(linearised_mismatch(surf.reference + u[surf.nodes], sens, surf, target, tree)[2])
    return FitResult(u, dict(zip(names, map(float, a))), iterations, history[-1], history)


def translation_modes(mesh: TetMesh) -> tuple[list[str], np.ndarray]:
    """Rigid translations of each lung (mesh component c) as unit displacements (n, 3, 3c), named
    "lung{c}/shift_{x,y,z}" (LPS axes, mm per mm).

    Added to a fit, they let each lung, its hilum included, move as a whole while the loads fit
    its deformation relative to the hilum. K holds rigid motions in its null space, so a shift
    carries no stress and changes no strain. Use them when the fixed airways need not be at the
    same place in both scans: breathing moves the carina by a centimetre or more, and data sets
    that are pre-aligned per phase move it further."""
    count, label = node_components(mesh.n_nodes, mesh.tets)
    units = np.zeros((mesh.n_nodes, 3, 3 * count))
    axes = np.arange(3)
    units[np.arange(mesh.n_nodes)[:, None], axes, 3 * label[:, None] + axes] = 1.0
    names = [f"lung{c}/shift_{axis}" for c in range(count) for axis in "xyz"]
    return names, units


def _split_shifts(result: FitResult, shift_names: list[str], earlier: dict | None = None) -> FitResult:
    """Move the fitted shift magnitudes (mm) out of ``result.magnitudes`` (kPa) into
    ``result.info["hilum_shift_mm"]`` = {lung: [x, y, z]}, added to ``earlier`` shifts."""
    shifts = {name: result.magnitudes.pop(name) for name in shift_names}
    total = {lung: list(values) for lung, values in (earlier or {}).items()}
    for name, value in shifts.items():
        lung, axis = name.split("/shift_")
        total.setdefault(lung, [0.0, 0.0, 0.0])["xyz".index(axis)] += value
    result.info["hilum_shift_mm"] = total
    return result


def unit_solutions(solver, patterns: list[LoadPattern], n_nodes: int) -> np.ndarray:
    """Displacements (n, 3, k) of each pattern at unit magnitude (one multi-RHS solve)."""
    loads = np.stack([p.load for p in patterns], axis=1)
    return solver.solve(loads).reshape(n_nodes, 3, len(patterns))


def fit_loads(solver, mesh: TetMesh, patterns: list[LoadPattern], surf: SurfaceNodes,
              target: TargetSurface, shifts: bool = False, progress: Progress | None = None,
              **kwargs) -> FitResult:
    """Solve each pattern once, then fit the magnitudes from zero displacement (see
    ``fit_magnitudes``, which takes ``kwargs``).
    shifts: also fit a rigid translation of each lung (``translation_modes``), reported in
    ``info["hilum_shift_mm"]``; otherwise the fixed region stays where it is in the EE scan."""
    columns = _fit_columns(mesh, patterns, unit_solutions(solver, patterns, mesh.n_nodes), shifts)
    units, names, lower, upper, regularised, shift_names = columns
    result = fit_magnitudes(np.zeros((mesh.n_nodes, 3)), units, names, lower, upper, surf, target,
                            regularised=regularised, progress=progress, **kwargs)
    return _split_shifts(result, shift_names) if shifts else result


def _fit_columns(mesh: TetMesh, patterns: list[LoadPattern], units: np.ndarray, shifts: bool):
    """The unknowns of a fit: the load patterns' unit displacements (n, 3, k), names and bounds,
    with the lungs' rigid translations appended when ``shifts`` (unbounded, not regularised).
    Returns (units, names, lower, upper, regularised (k',) bool, shift_names)."""
    names = [p.name for p in patterns]
    lower = np.array([p.lower for p in patterns])
    upper = np.array([p.upper for p in patterns])
    shift_names: list[str] = []
    if shifts:
        shift_names, shift_units = translation_modes(mesh)
        units = np.concatenate([units, shift_units], axis=2)
        lower = np.concatenate([lower, np.full(len(shift_names), -np.inf)])
        upper = np.concatenate([upper, np.full(len(shift_names), np.inf)])
    regularised = np.arange(len(names) + len(shift_names)) < len(names)
    return units, names + shift_names, lower, upper, regularised, shift_names


# --------------------------------------------------------------------------- fine steps

def inverted_elements(mesh: TetMesh, displacement: np.ndarray) -> int:
    """Number of tets with det F <= 0 after displacement (n, 3) mm: det F is the ratio of the
    deformed to the reference signed volume, which is positive (``TetMesh``), so no gradient and
    no reference volume is needed."""
    deformed = tet_signed_volumes(mesh.points + np.asarray(displacement, dtype=float).reshape(-1, 3), mesh.tets)
    return int(np.count_nonzero(deformed <= 0))


def fine_pressure_field(solver, mesh: TetMesh, regions: BoundaryRegions, surf: SurfaceNodes,
                        target: TargetSurface, coarse: FitResult, spacing_mm: float,
                        regularisation: float = 1e-3, shifts: bool = False,
                        progress: Progress | None = None) -> FitResult:
    """Smooth normal-traction field on top of the coarse solution (see module docstring). The
    Tikhonov weight grows tenfold until no element is inverted (at most four times).
    shifts: refit the lungs' rigid translations with the field (unregularised; see
    ``translation_modes``), starting from the coarse fit's."""
    patterns = pressure_field_patterns(mesh, regions, spacing_mm)
    columns = _fit_columns(mesh, patterns, unit_solutions(solver, patterns, mesh.n_nodes), shifts)
    units, names, lower, upper, regularised, shift_names = columns
    weight = regularisation
    for attempt in range(5):
        result = fit_magnitudes(coarse.displacement, units, names, lower, upper, surf, target,
                                regularisation=weight, max_iterations=15, progress=progress,
                                regularised=regularised)
        n_inverted = inverted_elements(mesh, result.displacement)
        if n_inverted == 0 or attempt == 4:
            break
        log.info("pressure field: %d inverted elements at regularisation %.1e, raising it", n_inverted, weight)
        weight *= 10.0
    if n_inverted:
        log.warning("pressure field: %d inverted elements remain at regularisation %.1e", n_inverted, weight)
    if shifts:
        _split_shifts(result, shift_names, earlier=coarse.info.get("hilum_shift_mm"))
    result.info.update(n_basis=len(patterns), basis_spacing_mm=spacing_mm, regularisation=weight)
    values = np.array(list(result.magnitudes.values()))
    result.magnitudes = {"field_min_kPa": float(values.min()), "field_max_kPa": float(values.max()),
                         "field_rms_kPa": float(np.sqrt(np.mean(values**2)))}
    return result


def _closest_on_planes(positions: np.ndarray, target: TargetSurface, tree: cKDTree) -> tuple[np.ndarray, np.ndarray]:
    """Projection of each position (b, 3) onto the tangent plane of its nearest target vertex;
    returns (targets (b, 3), normals (b, 3))."""
    _, idx = tree.query(positions)
    n = target.normals[idx]
    distance = np.einsum("ij,ij->i", n, positions - target.points[idx])
    return positions - distance[:, None] * n, n


def _smooth_on_surface(values: np.ndarray, positions: np.ndarray, radius_mm: float, lung: np.ndarray) -> np.ndarray:
    """Gaussian-weighted average of per-node values (b, c) over nodes of the same lung within radius_mm."""
    weights = surface_smoothing_weights(positions, radius_mm, lung)
    return (weights @ values) / np.asarray(weights.sum(axis=1))


def fine_displacement(matrix, mesh: TetMesh, regions: BoundaryRegions, surf: SurfaceNodes,
                      target: TargetSurface, coarse: FitResult, smoothing_mm: float,
                      iterations: int = 3, method: str = "auto") -> FitResult:
    """The paper's fine step: prescribe boundary displacements toward the EI surface (closest
    point-on-plane correspondence, correction smoothed over ``smoothing_mm``) and solve the
    interior with every boundary node held (one factorisation, reused across iterations)."""
    boundary = np.unique(regions.facets)
    dofs = (3 * boundary[:, None] + np.arange(3)).ravel()
    solver = mechanics.make_solver(matrix, dofs, method=method, points=mesh.points)
    node_lung = node_components(mesh.n_nodes, mesh.tets)[1]
    tree = target.tree
    u = coarse.displacement.copy()
    history = [surface_plane_rms(u, surf, target, tree)]
    for _ in range(iterations):
        x = surf.reference + u[surf.nodes]
        goal, _ = _closest_on_planes(x, target, tree)
        correction = _smooth_on_surface(goal - x, surf.reference, smoothing_mm, node_lung[surf.nodes])
        prescribed = u.copy()
        prescribed[surf.nodes] += correction
        prescribed[regions.fixed_nodes] = coarse.displacement[regions.fixed_nodes]  # 0 unless shifted
        u = solver.solve(np.zeros(3 * mesh.n_nodes), prescribed=prescribed.ravel()).reshape(-1, 3)
        history.append(surface_plane_rms(u, surf, target, tree))
    return FitResult(u, {}, iterations, history[-1], history, {"smoothing_mm": smoothing_mm})


@dataclass(frozen=True)
class SpringPlanes:
    """Point-to-plane springs: spring c pulls mesh node ``nodes[c]`` towards the plane
    n_c . x = offset_c (unit normals (c, 3), offsets (c,) mm, LPS) with stiffness ``weights[c]``
    (mN/mm); energy sum_c weights_c / 2 (n_c . x - offset_c)^2 (uJ) at the deformed positions x."""

    nodes: np.ndarray
    normals: np.ndarray
    offsets: np.ndarray
    weights: np.ndarray

    def energy(self, points: np.ndarray) -> float:
        """Spring energy (uJ) at deformed node positions (n, 3) LPS mm."""
        gap = np.einsum("ij,ij->i", self.normals, points[self.nodes]) - self.offsets
        return float(0.5 * np.sum(self.weights * gap**2))

    def gradient(self, points: np.ndarray) -> np.ndarray:
        """d energy / d x (3n,) mN, interleaved, at deformed node positions (n, 3)."""
        gap = np.einsum("ij,ij->i", self.normals, points[self.nodes]) - self.offsets
        return _sum_by_node(self.nodes, (self.weights * gap)[:, None] * self.normals, len(points)).ravel()

    def hessian(self, n_nodes: int) -> sp.csr_matrix:
        """d^2 energy / d x^2 (3n, 3n) mN/mm: sum_c weights_c n_c n_c' on the node blocks."""
        blocks = self.weights[:, None, None] * self.normals[:, :, None] * self.normals[:, None, :]
        dofs = 3 * self.nodes[:, None] + np.arange(3)
        rows = np.repeat(dofs[:, :, None], 3, axis=2)
        return sp.csr_matrix((blocks.ravel(), (rows.ravel(), np.swapaxes(rows, 1, 2).ravel())),
                             shape=(3 * n_nodes, 3 * n_nodes))


def spring_planes(positions: np.ndarray, surf: SurfaceNodes, target: TargetSurface, tree: cKDTree,
                  forward_weights: np.ndarray, backward_weights: np.ndarray | None = None,
                  fixed_positions: np.ndarray | None = None, fixed_reach_mm: float = np.inf,
                  far_power: float = 0.0, far_scale_mm: float = 1.0,
                  plane_reach_mm: float | None = None) -> SpringPlanes:
    """The springs of the current correspondences, surface positions (b, 3) LPS mm of ``surf``:
    forward, each surface node to the tangent plane of its nearest EI vertex (weights (b,) mN/mm);
    with ``backward_weights`` (p,) also backward, each EI vertex's tangent plane pulling the surface
    node nearest to it. Forward springs alone let the EE surface slide along the EI surface but
    never reach into EI parts that no EE node is near (a recess the EE lung does not fill yet);
    backward springs pull a node into each of them. EI vertices nearer to one of the fixed
    boundary nodes (``fixed_positions`` (f, 3) LPS mm) than to any surface node, and within
    ``fixed_reach_mm`` of it, pull nothing: the hilum already matches them, and pulling its free
    neighbours onto it would only distort the lung around it. EI vertices farther away pull their
    nearest free node even when a fixed node is nearer: no fixed node can reach them.
    far_power p > 0: an EI vertex at distance d > ``far_scale_mm`` from the node it pulls pulls
    (d / far_scale_mm)^p times harder, so that the worst-fitted points (the Hausdorff distance),
    not only the mean, drive the fit (an iteratively reweighted step toward the energy d^(2 + p)).
    plane_reach_mm r: a tangent plane stands for the surface only near its vertex. Where the node
    lies more than r from the vertex along the plane, the node is past a rim of the surface (an EI
    fin or recess the predicted surface does not cover, or the reverse), where a plane spring
    pulls it nowhere; there the spring's normal turns toward the line from the node to the vertex,
    fully at 2r (linearly in between), so that it pulls the node to the vertex. None: planes only."""
    _, nearest = tree.query(positions)
    normals, points, nodes, weights = target.normals[nearest], target.points[nearest], surf.nodes, forward_weights
    pulled_from = positions
    if backward_weights is not None:
        fixed = np.empty((0, 3)) if fixed_positions is None else np.asarray(fixed_positions, dtype=float)
        to_free, pulled = cKDTree(positions).query(target.points)
        free = np.ones(len(target.points), bool)
        if len(fixed):
            to_fixed, _ = cKDTree(fixed).query(target.points)
            free = ~((to_fixed < to_free) & (to_fixed <= fixed_reach_mm))
        backward = np.asarray(backward_weights, dtype=float) * np.maximum(1.0, to_free / far_scale_mm) ** far_power
        normals = np.vstack([normals, target.normals[free]])
        points = np.vstack([points, target.points[free]])
        nodes = np.concatenate([nodes, surf.nodes[pulled[free]]])
        weights = np.concatenate([weights, backward[free]])
        pulled_from = np.vstack([positions, positions[pulled[free]]])
    if plane_reach_mm is not None:
        normals = _toward_sight(normals, points - pulled_from, plane_reach_mm)
    return SpringPlanes(nodes, normals, np.einsum("ij,ij->i", normals, points), np.asarray(weights, dtype=float))


def _toward_sight(normals: np.ndarray, offsets: np.ndarray, reach_mm: float) -> np.ndarray:
    """Unit spring directions (c, 3): the plane normals (c, 3) where the offsets (c, 3) mm from
    node to vertex run within ``reach_mm`` of the normal line, the line of sight (on the normal's
    side) where they run 2 reach_mm or more away from it along the plane, linearly blended between."""
    along = np.einsum("ij,ij->i", normals, offsets)
    tangential = np.linalg.norm(offsets - along[:, None] * normals, axis=1)
    blend = np.clip(tangential / reach_mm - 1.0, 0.0, 1.0)[:, None]
    length = np.linalg.norm(offsets, axis=1, keepdims=True)
    sight = np.divide(offsets, length, out=normals.copy(), where=length > 0)
    sight *= np.where(np.einsum("ij,ij->i", sight, normals) < 0, -1.0, 1.0)[:, None]
    direction = (1.0 - blend) * normals + blend * sight
    return direction / np.linalg.norm(direction, axis=1, keepdims=True)


def surface_spring_system(displacement: np.ndarray, surf: SurfaceNodes, target: TargetSurface, tree: cKDTree,
                          n_nodes: int, spring: np.ndarray | None = None) -> tuple[sp.csr_matrix, np.ndarray]:
    """Point-to-plane springs at the current displacement (n, 3) LPS mm: the quadratic
    sum_s k_s (n_s . (X_s + u_s - q_s))^2 / 2 = u' S u / 2 - r' u + const, with q_s, n_s the nearest
    EI tangent plane. spring: (b,) stiffness per surface node (default: area share A_s / A).
    Returns (S (3n, 3n), r (3n,)) on dofs interleaved per node (x, y, z)."""
    k = surf.areas / surf.areas.sum() if spring is None else spring
    planes = spring_planes(surf.reference + displacement[surf.nodes], surf, target, tree, k)
    reference = np.zeros((n_nodes, 3))
    reference[surf.nodes] = surf.reference
    return planes.hessian(n_nodes), -planes.gradient(reference)


def surface_plane_rms(displacement: np.ndarray, surf: SurfaceNodes, target: TargetSurface, tree: cKDTree) -> float:
    """Area-weighted RMS distance (mm) from the displaced surface nodes (displacement (n, 3) LPS
    mm) to the tangent plane of their nearest EI vertex: the forward direction only."""
    x = surf.reference + displacement[surf.nodes]
    return float(np.sqrt(np.average(np.sum((_closest_on_planes(x, target, tree)[0] - x) ** 2, axis=1),
                                    weights=surf.areas)))


def fine_springs(matrix, mesh: TetMesh, regions: BoundaryRegions, surf: SurfaceNodes,
                 target: TargetSurface, coarse: FitResult, coarse_load: np.ndarray,
                 stiffness_kpa_per_mm: float, iterations: int = 4, method: str = "auto") -> FitResult:
    """Sliding (point-to-plane) penalty springs: minimise 1/2 u'Ku - f'u + 1/2 alpha sum_s A_s
    (n_s . (x_s - q_s))^2, with f the coarse load, q_s and n_s the nearest EI point and normal;
    re-linearised ``iterations`` times (one factorisation of K + alpha S each). When an update
    would invert elements, alpha is halved (up to four times, the softer alpha kept for the later
    updates); when every try folds, the last unfolded state is returned. ``info["spring_kPa_per_mm"]``
    is the alpha of the last accepted update."""
    tree = target.tree
    fixed_dofs = mechanics.node_dofs(regions.fixed_nodes)
    u = coarse.displacement.copy()
    hilum = coarse.displacement.ravel()  # the fixed dofs keep the coarse values: 0 unless shifted
    history = [surface_plane_rms(u, surf, target, tree)]
    stiffness = stiffness_kpa_per_mm
    for _ in range(iterations):
        trial_stiffness = stiffness
        for attempt in range(5):  # softer springs while the correspondence would fold the mesh
            penalty, pull = surface_spring_system(u, surf, target, tree, mesh.n_nodes,
                                                  spring=trial_stiffness * surf.areas)
            solver = mechanics.make_solver(matrix + penalty, fixed_dofs, method=method, points=mesh.points)
            trial = solver.solve(coarse_load + pull, prescribed=hilum).reshape(-1, 3)
            folded = inverted_elements(mesh, trial) > 0
            if not folded or attempt == 4:
                break
            log.info("springs: inverted elements at %.3g kPa/mm, halving the spring stiffness", trial_stiffness)
            trial_stiffness *= 0.5
        if folded:
            log.info("springs: the update folds the mesh even with softer springs; keeping the last unfolded state")
            break
        u, stiffness = trial, trial_stiffness
        history.append(surface_plane_rms(u, surf, target, tree))
    return FitResult(u, {}, len(history) - 1, history[-1], history, {"spring_kPa_per_mm": stiffness})


def fine_hyperelastic(mesh: TetMesh, regions: BoundaryRegions, surf: SurfaceNodes, target: TargetSurface,
                      coarse: FitResult, coarse_load: np.ndarray, E: float | np.ndarray, nu: float,
                      stiffness_kpa_per_mm: float, iterations: int = HYPERELASTIC_ITERATIONS,
                      forward_iterations: int = HYPERELASTIC_FORWARD,
                      method: str = "auto", progress: Progress | None = None,
                      release_hilum: bool = False, far_power: float = 0.0,
                      line_of_sight: bool = True, tolerance: float = HYPERELASTIC_TOLERANCE,
                      patience: int = HYPERELASTIC_PATIENCE) -> FitResult:
    """Sliding springs on the compressible neo-Hookean model: minimise

        Pi(u) = W(u) - f'u + sum_c k_c / 2 (n_c . (X_c + u_c) - d_c)^2

    with W the neo-Hookean stored energy (``mechanics.neo_hookean_energy``; E kPa, scalar or per
    tet, nu), f the coarse load (3n,) mN and the springs of ``spring_planes`` (k = stiffness *
    vertex area): forward only for the first ``forward_iterations``, then both ways, so that the
    surface first settles along the EI surface and then reaches into the EI parts no EE node is near
    (the tips of the costophrenic recesses), where the forward springs leave the Hausdorff distance.

    Each iteration re-finds the correspondences and takes one Newton step: the tangent projected
    element by element onto its positive semi-definite part (``neo_hookean_tangent(project=True)``)
    plus the spring Hessian, then a backtracking line search on Pi. W is infinite for an inverted
    element, so every accepted state has all J > 0: unlike the linear springs, which fold the
    mesh where the surface moves far, this step cannot invert an element. The fixed nodes keep the
    coarse displacement (0 unless shifted); EI vertices that a fixed node matches within the median
    boundary edge length pull nothing (``spring_planes``). Displacements (n, 3) LPS mm. A coarse
    fit that inverts elements (the linear model can, on fine surfaces) is first relaxed around the
    folded tets toward each lung's rigid motion until none is (``admissible_start``;
    ``info["start_scale"]``, ``info["start_radius_mm"]``).

    release_hilum: the fixed nodes anchor only the coarse fit. Here they join the sliding surface:
    the force the anchor exerted on them in the coarse state (their neo-Hookean internal force
    minus the coarse load there) stays on them as a load, so the coarse state is still balanced
    there, and tether springs of ``HILUM_TETHER`` times the spring stiffness hold them, in all
    three directions, to their coarse positions, so the lung keeps no rigid-body freedom. For
    scans whose hilum is not a rigidly moved copy of the EE one.

    far_power: the backward springs of EI vertices farther than the median boundary edge from the
    surface are stiffened by (distance / edge)^far_power (``spring_planes``), so that the fit
    chases its worst points (the Hausdorff distance); 0 (default): all alike.

    Stopping: re-found correspondences need not converge; they can cycle between a few states
    (on the real lungs, a handful of nodes pulled into a thin EI recess jump between its sides), so
    the state after a fixed count is a sample of that cycle and moves with round-off. Each two-way
    iteration's energy Pi, with the correspondences re-found at its start state, is compared: the
    fit stops once ``patience`` two-way iterations in a row have not lowered it by ``tolerance``
    times its size below where it last fell that far (``info["stopped"]`` "energy settled"; a
    cumulative test: small gains that add up to it count), else after ``iterations``
    Newton steps ("iterations") or when the line search finds no descent ("no descent"), and
    returns the two-way state of least energy it visited (``info["returned_iteration"]``: how many
    Newton steps led to it; ``info["energy_uJ"]``: Pi of each state with its own correspondences,
    uJ, forward springs only in the first ``forward_iterations``).

    line_of_sight: a spring whose node lies more than one median boundary edge from its vertex
    along the vertex's tangent plane (past a rim: an EI fin or recess tip the predicted surface does
    not cover) turns toward the line from node to vertex (``spring_planes(plane_reach_mm)``); False:
    plane springs only (the behaviour before 2026-12-21). On COPD 1 (graded, 2.3 mm surface, far
    power 4, hilum deform) it lowers the Hausdorff distance from 8.1 to 6.3 mm (2.51 -> 1.95 %).
    """
    mechanics.check_material(E, nu, mesh.n_tets)
    if not (tolerance >= 0 and patience >= 1):
        raise ValueError(f"the stopping rule needs tolerance >= 0 and patience >= 1, got {tolerance} and {patience}")
    u, start_scale, start_radius = admissible_start(mesh, regions, coarse.displacement)
    lam, mu = (np.broadcast_to(value, (mesh.n_tets,)).astype(float) for value in mechanics.lame_parameters(E, nu))
    volumes = tet_signed_volumes(mesh.points, mesh.tets)
    gradients = mechanics.element_gradient_operators(mesh)
    pattern = mechanics.tet_block_pattern(mesh.tets, mesh.n_nodes)  # one per mesh: every tangent fills it
    tree = target.tree
    load = np.asarray(coarse_load, dtype=float).ravel()
    edges = regions.facets[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2)
    spacing = float(np.median(np.linalg.norm(mesh.points[edges[:, 0]] - mesh.points[edges[:, 1]], axis=1)))
    history = [surface_plane_rms(u, surf, target, tree)]
    steps: list[float] = []
    energies: list[float] = []
    solver = None

    def deformation(v: np.ndarray) -> np.ndarray:
        return mechanics.displacement_gradient(mesh, v, gradients) + np.eye(3)

    anchored = regions.fixed_nodes
    tethers = SpringPlanes(np.zeros(0, int), np.zeros((0, 3)), np.zeros(0), np.zeros(0))
    if release_hilum:
        anchored = np.zeros(0, dtype=regions.fixed_nodes.dtype)
        surf = surface_nodes(mesh, replace(regions, fixed_nodes=anchored))
        load, tethers = _released_hilum(mesh, regions, u, load, deformation(u), gradients, lam, mu, volumes,
                                        HILUM_TETHER * stiffness_kpa_per_mm)
    fixed_dofs = mechanics.node_dofs(anchored)

    def total_energy(v: np.ndarray, F: np.ndarray, planes: SpringPlanes) -> float:
        x = mesh.points + v
        return (mechanics.neo_hookean_energy(F, lam, mu, volumes) - load @ v.ravel() + planes.energy(x)
                + tethers.energy(x))

    def springs_at(v: np.ndarray, two_way: bool) -> SpringPlanes:
        x = mesh.points + v
        return spring_planes(x[surf.nodes], surf, target, tree, stiffness_kpa_per_mm * surf.areas,
                             stiffness_kpa_per_mm * target.areas if two_way else None,
                             fixed_positions=x[anchored], fixed_reach_mm=spacing, far_power=far_power,
                             far_scale_mm=spacing, plane_reach_mm=spacing if line_of_sight else None)

    best: tuple[float, int, np.ndarray] | None = None  # the two-way state of least energy: (Pi, iteration, u)
    reference, stalled, stopped = np.inf, 0, "iterations"  # the energy of the last gain of ``tolerance``

    def compare(energy: float, iteration: int, v: np.ndarray) -> None:
        """Keep the least-energy state; count the iterations since the energy last fell by tolerance."""
        nonlocal best, reference, stalled
        if best is None or energy < best[0]:
            best = (energy, iteration, v)
        if not np.isfinite(reference) or energy < reference - tolerance * abs(reference):
            reference, stalled = energy, 0
        else:
            stalled += 1

    for iteration in range(iterations):
        two_way = iteration >= forward_iterations
        planes, F = springs_at(u, two_way), deformation(u)
        current, step = total_energy(u, F, planes), 1.0
        energies.append(current)
        if two_way:
            compare(current, iteration, u)
            if stalled >= patience:
                stopped = "energy settled"
                break
        x = mesh.points + u
        F_inv, ln_J = mechanics.inverse(F), np.log(mechanics.determinant(F))
        gradient = (mechanics.neo_hookean_forces(mesh, gradients, F, F_inv, ln_J, lam, mu, volumes) - load
                    + planes.gradient(x) + tethers.gradient(x))
        hessian = (mechanics.neo_hookean_tangent(mesh, gradients, F_inv, ln_J, lam, mu, project=True,
                                                  pattern=pattern)
                   + planes.hessian(mesh.n_nodes) + tethers.hessian(mesh.n_nodes))
        solver = mechanics.newton_step_solver(solver, hessian, fixed_dofs, method=method, points=mesh.points)
        du = solver.solve(-gradient, prescribed=np.zeros(3 * mesh.n_nodes)).reshape(-1, 3)
        while total_energy(u + step * du, deformation(u + step * du), planes) > current:  # inf: an inverted element
            step *= 0.5
            if step < 1e-3:
                step = 0.0
                break
        u = u + step * du
        steps.append(step)
        history.append(surface_plane_rms(u, surf, target, tree))
        if progress is not None:
            progress((iteration + 1) / iterations, f"hyperelastic iteration {iteration + 1} (at most {iterations}; "
                     f"it stops once the energy settles): rms {history[-1]:.3f} mm")
        log.info("hyperelastic iteration %d (%s springs): step %.3g, rms %.3f mm", iteration + 1,
                 "two-way" if two_way else "forward", step, history[-1])
        if step == 0.0 and two_way:
            stopped = "no descent"
            break  # no descent along the Newton direction: the correspondences no longer change
    else:
        if iterations > forward_iterations:  # the last state's energy, with its own correspondences
            energies.append(total_energy(u, deformation(u), springs_at(u, True)))
            compare(energies[-1], iterations, u)
    final = len(steps)
    if best is not None:
        final, u = best[1], best[2]
    info = {"spring_kPa_per_mm": stiffness_kpa_per_mm, "forward_iterations": forward_iterations,
            "line_search_steps": steps, "energy_uJ": energies, "stopped": stopped, "returned_iteration": final,
            "hilum_released": bool(release_hilum), "far_power": float(far_power),
            "line_of_sight": bool(line_of_sight), "start_scale": start_scale, "start_radius_mm": start_radius}
    if release_hilum:  # how far the released hilum left its coarse position
        moved = np.linalg.norm(u[regions.fixed_nodes] - coarse.displacement[regions.fixed_nodes], axis=1)
        info["hilum_motion_mm"] = {"mean": float(moved.mean()), "max": float(moved.max())}
    return FitResult(u, {}, len(steps), history[final], history, info)


def admissible_start(mesh: TetMesh, regions: BoundaryRegions, displacement: np.ndarray,
                     min_jacobian: float = 0.05) -> tuple[np.ndarray, float, float | None]:
    """A start for the hyperelastic step where the neo-Hookean energy is defined: the coarse
    displacement u (n, 3) mm itself if it inverts no element, else u relaxed toward r, each lung's
    rigid part (the mean displacement of its fixed nodes: 0, or its hilum shift), only around the
    folded tets: r + (1 - (1 - a) w) (u - r), w = exp(-d^2 / 2R^2) with d a node's distance from
    the nearest folded tet (mm, EE frame) and R = 2, 4, 8, 16 median edges, then everywhere (w = 1),
    the first R whose fully relaxed fold is admissible, with the largest a (bisection, to 1/1024)
    at which every tet keeps J >= ``min_jacobian``. The fixed nodes keep their displacement when
    the hilum moved rigidly. Returns (start, a, R mm or None for everywhere); a = 1: u itself."""
    u = np.asarray(displacement, dtype=float).reshape(-1, 3)
    folded = np.nonzero(tet_signed_volumes(mesh.points + u, mesh.tets) <= 0)[0]
    if not len(folded):
        return u.copy(), 1.0, None
    reference = tet_signed_volumes(mesh.points, mesh.tets)
    _, lung = node_components(mesh.n_nodes, mesh.tets)
    fixed = regions.fixed_nodes
    counts = np.maximum(np.bincount(lung[fixed], minlength=lung.max() + 1), 1)[:, None]
    rigid = (_sum_by_node(lung[fixed], u[fixed], lung.max() + 1) / counts)[lung]
    edges = mesh.tets[:, [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]].reshape(-1, 2)
    edge = float(np.median(np.linalg.norm(mesh.points[edges[:, 0]] - mesh.points[edges[:, 1]], axis=1)))
    to_fold, _ = cKDTree(mesh.points[mesh.tets[folded]].mean(axis=1)).query(mesh.points)

    def blend(scale: float, weight: np.ndarray) -> np.ndarray:
        return rigid + (1.0 - (1.0 - scale) * weight)[:, None] * (u - rigid)

    def admissible(start: np.ndarray) -> bool:
        return bool(np.min(tet_signed_volumes(mesh.points + start, mesh.tets) / reference) >= min_jacobian)

    for radius in (2 * edge, 4 * edge, 8 * edge, 16 * edge, None):
        weight = np.ones(mesh.n_nodes) if radius is None else np.exp(-0.5 * (to_fold / radius) ** 2)
        if radius is None or admissible(blend(0.0, weight)):
            break
    low, high = 0.0, 1.0
    for _ in range(10):
        middle = 0.5 * (low + high)
        low, high = (middle, high) if admissible(blend(middle, weight)) else (low, middle)
    log.warning("the coarse fit inverts %d elements, where the neo-Hookean model is undefined: the hyperelastic "
                "step starts from it relaxed to %.3f %s (toward each lung's rigid hilum motion)", len(folded), low,
                "everywhere" if radius is None else f"within about {radius:.0f} mm of the folded tets")
    return blend(low, weight), low, radius


def _released_hilum(mesh: TetMesh, regions: BoundaryRegions, displacement: np.ndarray, load: np.ndarray,
                    F: np.ndarray, gradients: np.ndarray, lam: np.ndarray, mu: np.ndarray, volumes: np.ndarray,
                    tether_kpa_per_mm: float) -> tuple[np.ndarray, SpringPlanes]:
    """For ``fine_hyperelastic(release_hilum=True)``: the load (3n,) mN with the anchor's reaction
    on the fixed nodes (their neo-Hookean internal force at ``displacement`` (n, 3) mm, F (m, 3, 3)
    its deformation gradients, in place of the coarse load there), and the tethers: three axis
    springs per fixed node to its position there (LPS mm), of stiffness tether * vertex area."""
    fixed = regions.fixed_nodes
    forces = mechanics.neo_hookean_forces(mesh, gradients, F, mechanics.inverse(F), np.log(mechanics.determinant(F)),
                                          lam, mu, volumes)
    dofs = mechanics.node_dofs(fixed)
    load = load.copy()
    load[dofs] = forces[dofs]
    areas = vertex_areas(mesh.points, regions.facets)[fixed]
    normals = np.tile(np.eye(3), (len(fixed), 1))
    positions = np.repeat(mesh.points[fixed] + displacement[fixed], 3, axis=0)
    return load, SpringPlanes(np.repeat(fixed, 3), normals, np.einsum("ij,ij->i", normals, positions),
                              np.repeat(tether_kpa_per_mm * areas, 3))
