"""The coarse fit: uniform outward tractions per region and lung, their magnitudes fitted so that
the deformed EE boundary matches the EI surface.

Linear elasticity is linear in the loads. With K assembled and factorised once, each load pattern
f_k costs one solve, U_k = K^-1 f_k, and any combination u = u0 + sum_k a_k U_k is free. The
mismatch is the symmetric point-to-plane one (``terms.linearised_mismatch``); for fixed
correspondences it is linear in a, so Gauss-Newton is a bounded linear least-squares solve (scipy
``lsq_linear``), correspondences re-found every iteration (``fit_magnitudes``, which the pressure
field reuses).

Patterns: the paper's diaphragm and rib-cage pressures, or per lung the diaphragm, the rib cage
split into lateral/anterior/posterior thirds and the mediastinal surface, which together span
whole-surface pleural inflation; optionally each lung's rigid translation (``translation_modes``).

All positions LPS mm; tractions kPa (positive pulls outward); displacements mm; loads mN.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.optimize import lsq_linear

from ..fem import normal_traction_operator
from ..mesh import TetMesh, node_components
from ..progress import Progress
from ..regions import DIAPHRAGM, MEDIASTINAL, RIB_CAGE, BoundaryRegions
from .problem import FitProblem, FitResult, SurfaceNodes, TargetSurface
from .terms import linearised_mismatch

log = logging.getLogger(__name__)

@dataclass(frozen=True)
class LoadPattern:
    """One load pattern: ``load`` (3n,) is the consistent nodal force (mN) of a unit (1 kPa)
    outward traction; the fitted magnitude is bounded to [lower, upper] kPa."""

    name: str
    load: np.ndarray
    lower: float = 0.0
    upper: float = np.inf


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
        operator = normal_traction_operator(points, facets[selected])
        patterns.append(LoadPattern(name, operator @ np.ones(mesh.n_nodes), lower=lower))
    return patterns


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
    terms: tuple = (),
    term_scale: float = 1.0,
) -> FitResult:
    """Gauss–Newton on the symmetric point-to-plane mismatch for u = u0 + U a.

    base_displacement: (n, 3) LPS mm. unit_displacements: (n, 3, k) LPS mm per kPa. Bounds (k,) in kPa.
    regularisation: Tikhonov weight on a, relative to the mean diagonal of J^T J, on the columns
    where ``regularised`` (k,) bool is True (default: all).
    terms: further data terms (``terms.LinearResiduals``) whose rows (``rows(..., term_scale)``)
    join the mismatch's; the history and rms_residual_mm stay the surface mismatch alone.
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
        for term in terms:
            term_jac, term_res = term.rows(base_displacement, unit_displacements, a, term_scale)
            jac, res = np.vstack([jac, term_jac]), np.concatenate([res, term_res])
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
    by_lung: dict[str, np.ndarray] = {}
    for name in shift_names:
        lung, axis = name.split("/shift_")
        by_lung.setdefault(lung, np.zeros(3))["xyz".index(axis)] += result.magnitudes.pop(name)
    result.info["hilum_shift_mm"] = added_shifts(earlier, by_lung)
    return result


def added_shifts(earlier: dict | None, shifts: dict[str, np.ndarray]) -> dict[str, list[float]]:
    """``hilum_shift_mm`` {lung: [x, y, z]} (LPS mm): the ``earlier`` shifts plus ``shifts``
    {lung: (3,)}, a lung in either."""
    total = {lung: list(values) for lung, values in (earlier or {}).items()}
    for lung, shift in shifts.items():
        total[lung] = (np.asarray(total.get(lung, np.zeros(3)), dtype=float) + shift).tolist()
    return total


def unit_solutions(solver, patterns: list[LoadPattern], n_nodes: int) -> np.ndarray:
    """Displacements (n, 3, k) of each pattern at unit magnitude (one multi-RHS solve)."""
    loads = np.stack([p.load for p in patterns], axis=1)
    return solver.solve(loads).reshape(n_nodes, 3, len(patterns))


def fit_loads(solver, mesh: TetMesh, patterns: list[LoadPattern], surf: SurfaceNodes,
              target: TargetSurface, shifts: bool = False, progress: Progress | None = None,
              base_displacement: np.ndarray | None = None, **kwargs) -> FitResult:
    """Solve each pattern once, then fit the magnitudes on top of base_displacement (n, 3) mm
    (default zero) (see ``fit_magnitudes``, which takes ``kwargs``).
    shifts: also fit a rigid translation of each lung (``translation_modes``), reported in
    ``info["hilum_shift_mm"]``; otherwise the fixed region stays where it is in the EE scan."""
    columns = _fit_columns(mesh, patterns, unit_solutions(solver, patterns, mesh.n_nodes), shifts)
    units, names, lower, upper, regularised, shift_names = columns
    base = np.zeros((mesh.n_nodes, 3)) if base_displacement is None else base_displacement
    result = fit_magnitudes(base, units, names, lower, upper, surf, target,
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


@dataclass(frozen=True)
class CoarseOptions:
    """The coarse fit's choices. load_basis: "regional" (per lung and region) or "paper" (one
    diaphragm and one rib-cage pressure); shifts: also fit each lung's rigid translation (the
    hilum modes "translate" and "deform"); max_iterations and tolerance_mm: ``fit_magnitudes``'s."""

    load_basis: str = "regional"
    shifts: bool = False
    max_iterations: int = 30
    tolerance_mm: float = 1e-3


def fit_coarse(problem: FitProblem, previous: FitResult | None = None, options: CoarseOptions = CoarseOptions(),
               progress: Progress = None) -> FitResult:
    """Fit the uniform region tractions (``region_load_patterns``) on top of ``previous`` (None: the
    undeformed state). The result's ``load`` (3n,) mN is the previous load plus the fitted
    tractions' consistent nodal forces; ``info["patterns"]`` names the patterns in order."""
    mesh = problem.mesh
    patterns = region_load_patterns(mesh, problem.regions, options.load_basis)
    base = np.zeros((mesh.n_nodes, 3)) if previous is None else previous.displacement
    result = fit_loads(problem.solver, mesh, patterns, problem.surface, problem.target, shifts=options.shifts,
                       progress=progress, base_displacement=base, terms=problem.terms,
                       term_scale=least_squares_term_scale(problem), max_iterations=options.max_iterations,
                       tolerance_mm=options.tolerance_mm)
    load = sum(result.magnitudes[p.name] * p.load for p in patterns)
    if previous is not None and previous.load is not None:
        load = previous.load + load
    result.load = load
    return result


def least_squares_term_scale(problem: FitProblem) -> float:
    """The factor that turns a data term's energy weights (mN/mm) into the load fits' rows
    (``LinearResiduals.rows``): 1 / (2 k A) with k = E / h the springs' stiffness per area and A the
    free surface's area, so that a term weighted like the surface springs of the other steps
    counts as much here as there (A: the matchable area, that of the real lung surface)."""
    stiffness = problem.mean_modulus_kpa / problem.mesh_size_mm
    return 1.0 / (2.0 * stiffness * problem.surface.matchable_area_mm2)
