"""The hyperelastic fine step: sliding springs, forward then both ways, on the compressible
neo-Hookean model, by projected Newton with a line search that admits no inverted element; it
stops once its energy settles and keeps its least-energy state.

Positions LPS mm; E kPa; spring stiffness kPa/mm per area (mN/mm per node: times its vertex
area); loads mN; energies uJ.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from ..fem import (
    check_material,
    determinant,
    displacement_gradient,
    element_gradient_operators,
    inverse,
    lame_parameters,
    neo_hookean_energy,
    neo_hookean_forces,
    neo_hookean_tangent,
    newton_step_solver,
    node_dofs,
    tet_block_pattern,
)
from ..mesh import TetMesh, node_components, tet_signed_volumes
from ..progress import Progress
from ..regions import BoundaryRegions
from .problem import (
    FitProblem,
    FitResult,
    SurfaceNodes,
    TargetSurface,
    surface_nodes,
    vertex_areas,
)
from .terms import (
    SpringPlanes,
    _sum_by_node,
    extra_energy,
    extra_gradient,
    extra_low_rank,
    spring_planes,
    surface_plane_rms,
)

log = logging.getLogger(__name__)

#: the most Newton iterations by default (it stops earlier once its energy settles: after 9 on the
#: phantoms, 18-27 on the real lungs; benchmarks/README.md, *When the hyperelastic fit stops*), and
#: how many of them use forward springs only.
HYPERELASTIC_ITERATIONS = 40
HYPERELASTIC_FORWARD = 4
#: the hyperelastic step's options after the distance step (``distance-hyperelastic``), whose
#: surface starts close; each chosen on COPD 1 / 2 (graded mesh, far power 4, hilum deform;
#: benchmarks/README.md, *The masks-only default*):
#: - forward_iterations 1 instead of 4: HD 2.70 / 1.54 % and TRE 8.74 / 12.21 mm against 2.85 / 1.45 %
#:   and 8.71 / 12.21 mm, three Newton steps fewer;
#: - refresh 2, the Newton matrix formed every second iteration: HD 2.45 / 1.47 %, TRE 8.72 / 12.23 mm,
#:   6-7 matrices for 10-11 steps instead of 9-10 for 9-10; every third: HD 2.86 / 1.54 %;
#: - far_forward stays off: the far power on the forward springs too gave COPD 1 / 2 / 3 HD 1.57 /
#:   1.49 / 1.54 % (from 2.45 / 1.47 / 1.56: COPD 1's worst point, a strip beside the hilum left 5-8
#:   mm inside the EI lung, then pulls) at the same TRE, but N25 2.34 % (from 2.04) and 91-108 s a
#:   case instead of 62-81 (its steep springs cut most Newton steps to 1/8-1/4 in the line search).
AFTER_DISTANCE = {"forward_iterations": 1, "refresh": 2}
#: the stopping rule: a relative fall of the energy that counts as progress, and how many two-way
#: iterations in a row without it end the fit (3e-3 and 3 since 2026-12-24, 1e-3 and 4 before: the
#: real masks' fits stop 1-7 Newton steps earlier with the same surface and TRE; benchmarks/README.md,
#: *When the hyperelastic fit stops*)
HYPERELASTIC_TOLERANCE = 3e-3
HYPERELASTIC_PATIENCE = 3
#: with a released hilum, the stiffness of the tethers holding the hilum nodes near their coarse
#: positions, relative to the surface springs' (0.1 and 0.01 fitted COPD 1 alike: the springs lead)
HILUM_TETHER = 0.1


@dataclass(frozen=True)
class HyperelasticOptions:
    """stiffness_kpa_per_mm: the springs' stiffness per area (None: mean modulus / mesh size);
    iterations: the most Newton steps, the first ``forward_iterations`` with forward springs only;
    release_hilum: the hilum follows the springs too (``--hilum deform``); far_power: stiffen the
    backward springs of far EI points by (distance / edge)^p; line_of_sight: springs past a rim
    pull along the line of sight; tolerance, patience: the stopping rule (``fine_hyperelastic``);
    refresh: the Newton matrix is formed and factored anew every ``refresh`` iterations (and when
    the backward springs join), the steps between reuse the last factor (``fine_hyperelastic``);
    far_forward: the far power stiffens the forward springs of far nodes too."""

    stiffness_kpa_per_mm: float | None = None
    iterations: int = HYPERELASTIC_ITERATIONS
    forward_iterations: int = HYPERELASTIC_FORWARD
    release_hilum: bool = False
    far_power: float = 0.0
    line_of_sight: bool = True
    tolerance: float = HYPERELASTIC_TOLERANCE
    patience: int = HYPERELASTIC_PATIENCE
    refresh: int = 1
    far_forward: bool = False


@dataclass(frozen=True)
class _Energy:
    """Pi(u) = W(u) - f'u + springs + tethers + further terms, for fixed spring correspondences:
    W the neo-Hookean stored energy (Lamé lam, mu (m,) kPa, reference volumes (m,) mm^3), f the
    load (3n,) mN. Displacements v (n, 3) mm; F (m, 3, 3) their deformation gradients."""

    mesh: TetMesh
    gradients: np.ndarray
    lam: np.ndarray
    mu: np.ndarray
    volumes: np.ndarray
    load: np.ndarray
    tethers: SpringPlanes
    terms: tuple

    def deformation(self, v: np.ndarray) -> np.ndarray:
        return displacement_gradient(self.mesh, v, self.gradients) + np.eye(3)

    def value(self, v: np.ndarray, F: np.ndarray, planes: SpringPlanes) -> float:
        """Pi (uJ); infinite when an element is inverted."""
        x = self.mesh.points + v
        return (neo_hookean_energy(F, self.lam, self.mu, self.volumes) - self.load @ v.ravel() + planes.energy(x)
                + self.tethers.energy(x)) + extra_energy(self.terms, v)

    def gradient(self, v: np.ndarray, F: np.ndarray, F_inv: np.ndarray, ln_J: np.ndarray,
                 planes: SpringPlanes) -> np.ndarray:
        """d Pi / d u (3n,) mN."""
        x = self.mesh.points + v
        return (neo_hookean_forces(self.mesh, self.gradients, F, F_inv, ln_J, self.lam, self.mu, self.volumes)
                - self.load + planes.gradient(x) + self.tethers.gradient(x)) + extra_gradient(self.terms, v)

    def hessian(self, F_inv: np.ndarray, ln_J: np.ndarray, planes: SpringPlanes, pattern) -> sp.csr_matrix:
        """The projected Newton matrix (3n, 3n) mN/mm: each element's tangent cut to its positive
        semi-definite part, plus the springs' and tethers' Hessians; the terms' (``low_rank``) stay
        beside it for the solver."""
        n = self.mesh.n_nodes
        return (neo_hookean_tangent(self.mesh, self.gradients, F_inv, ln_J, self.lam, self.mu, project=True,
                                    pattern=pattern)
                + planes.hessian(n) + self.tethers.hessian(n))

    @property
    def low_rank(self):
        """The terms' Hessian (``fem.LowRank``, constant: the terms are quadratic), or None."""
        return extra_low_rank(self.terms)


@dataclass(frozen=True)
class _Springs:
    """The surface springs of the current correspondences (``terms.spring_planes``): forward from
    the surface nodes, with ``two_way`` also backward from the EI vertices."""

    surface: SurfaceNodes
    target: TargetSurface
    tree: cKDTree
    stiffness_kpa_per_mm: float
    anchored: np.ndarray
    edge_mm: float
    far_power: float
    line_of_sight: bool
    far_forward: bool = False

    def at(self, points: np.ndarray, v: np.ndarray, two_way: bool) -> SpringPlanes:
        """The springs at displacement v (n, 3) mm of the mesh points (n, 3) LPS mm."""
        x = points + v
        k = self.stiffness_kpa_per_mm
        return spring_planes(x[self.surface.nodes], self.surface, self.target, self.tree, k * self.surface.areas,
                             k * self.target.areas if two_way else None, fixed_positions=x[self.anchored],
                             fixed_reach_mm=self.edge_mm, far_power=self.far_power, far_scale_mm=self.edge_mm,
                             plane_reach_mm=self.edge_mm if self.line_of_sight else None,
                             far_forward=self.far_forward)


class _LeastEnergy:
    """The stopping rule: keeps the two-way state of least energy, and counts the iterations since
    the energy last fell by ``tolerance`` times its size (a cumulative test: small gains that add
    up to it count)."""

    def __init__(self, tolerance: float, patience: int) -> None:
        self.tolerance, self.patience = tolerance, patience
        self.best: tuple[float, int, np.ndarray] | None = None  # (Pi, iteration, u)
        self.reference, self.stalled = np.inf, 0  # the energy of the last gain of ``tolerance``

    def record(self, energy: float, iteration: int, v: np.ndarray) -> None:
        if self.best is None or energy < self.best[0]:
            self.best = (energy, iteration, v)
        if not np.isfinite(self.reference) or energy < self.reference - self.tolerance * abs(self.reference):
            self.reference, self.stalled = energy, 0
        else:
            self.stalled += 1

    @property
    def settled(self) -> bool:
        return self.stalled >= self.patience


def _line_search(energy: _Energy, u: np.ndarray, du: np.ndarray, planes: SpringPlanes, current: float) -> float:
    """The largest step 2^-k (k = 0..9) along du that does not raise Pi (infinite for an inverted
    element), else 0."""
    step = 1.0
    while energy.value(u + step * du, energy.deformation(u + step * du), planes) > current:
        step *= 0.5
        if step < 1e-3:
            return 0.0
    return step


def fine_hyperelastic(problem: FitProblem, previous: FitResult,
                      options: HyperelasticOptions = HyperelasticOptions(), progress: Progress = None) -> FitResult:
    """Sliding springs on the compressible neo-Hookean model: minimise

        Pi(u) = W(u) - f'u + sum_c k_c / 2 (n_c . (X_c + u_c) - d_c)^2  (+ the problem's further terms)

    with W the neo-Hookean stored energy (``fem.neo_hookean_energy``; the problem's E, scalar or per
    tet, and nu), f the previous state's load (3n,) mN and the springs of ``spring_planes``
    (k = stiffness * vertex area): forward only for the first ``forward_iterations``, then both
    ways, so that the surface first settles along the EI surface and then reaches into the EI parts
    no EE node is near (the tips of the costophrenic recesses), where the forward springs leave the
    Hausdorff distance.

    Each iteration re-finds the correspondences and takes one Newton step: the tangent projected
    element by element onto its positive semi-definite part (``neo_hookean_tangent(project=True)``)
    plus the spring Hessian, then a backtracking line search on Pi. W is infinite for an inverted
    element, so every accepted state has all J > 0: unlike the linear springs, which fold the
    mesh where the surface moves far, this step cannot invert an element. With ``refresh`` k > 1
    that matrix is formed and factored only every k-th iteration (and when the backward springs
    join); the iterations between solve with the last one, still a descent direction (it is
    positive definite), which the line search takes or shortens (``info["newton_matrices"]``: how
    many). The fixed nodes keep the previous displacement (0 unless shifted); EI vertices that a
    fixed node matches within the median boundary edge length pull nothing (``spring_planes``).
    Displacements (n, 3) LPS mm. A previous state that inverts elements (the linear model can, on
    fine surfaces) is first relaxed around the folded tets toward each lung's rigid motion until
    none is (``admissible_start``; ``info["start_scale"]``, ``info["start_radius_mm"]``).

    release_hilum: the fixed nodes anchor only the coarse fit. Here they join the sliding surface:
    the force the anchor exerted on them in the previous state (their neo-Hookean internal force
    minus the load there) stays on them as a load, so that state is still balanced there, and
    tether springs of ``HILUM_TETHER`` times the spring stiffness hold them, in all three
    directions, to their previous positions, so the lung keeps no rigid-body freedom. For scans
    whose hilum is not a rigidly moved copy of the EE one.

    far_power: the backward springs of EI vertices farther than the median boundary edge from the
    surface are stiffened by (distance / edge)^far_power (``spring_planes``; with ``far_forward``
    also the forward springs of nodes that far from the EI surface), so that the fit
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
    mesh, regions, target = problem.mesh, problem.regions, problem.target
    E, nu = problem.youngs_modulus_kpa, problem.poisson_ratio
    check_material(E, nu, mesh.n_tets)
    if not (float(options.refresh).is_integer() and options.refresh >= 1):
        raise ValueError(f"the Newton matrix's refresh must be a whole number of iterations >= 1, got {options.refresh}")
    if not (options.tolerance >= 0 and options.patience >= 1):
        raise ValueError(f"the stopping rule needs tolerance >= 0 and patience >= 1, got {options.tolerance} and "
                         f"{options.patience}")
    if previous.load is None:
        raise ValueError("the hyperelastic step balances the previous state's load: start it from a load fit "
                         "(the coarse fit), not from a state that prescribes the motion")
    stiffness = (problem.mean_modulus_kpa / problem.mesh_size_mm if options.stiffness_kpa_per_mm is None
                 else options.stiffness_kpa_per_mm)
    iterations, forward_iterations = options.iterations, options.forward_iterations
    u, start_scale, start_radius = admissible_start(mesh, regions, previous.displacement)
    lam, mu = _lame_per_tet(E, nu, mesh.n_tets)
    volumes = tet_signed_volumes(mesh.points, mesh.tets)
    gradients = element_gradient_operators(mesh)
    pattern = tet_block_pattern(mesh.tets, mesh.n_nodes)  # one per mesh: every tangent fills it
    tree = target.tree
    edges = regions.facets[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2)
    spacing = float(np.median(np.linalg.norm(mesh.points[edges[:, 0]] - mesh.points[edges[:, 1]], axis=1)))
    surf, anchored = problem.surface, regions.fixed_nodes
    history = [surface_plane_rms(u, surf, target, tree)]  # the start, over the fixed hilum's free surface
    load = np.asarray(previous.load, dtype=float).ravel()
    tethers = SpringPlanes(np.zeros(0, int), np.zeros((0, 3)), np.zeros(0), np.zeros(0))
    energy = _Energy(mesh, gradients, lam, mu, volumes, load, tethers, problem.terms)
    if options.release_hilum:
        anchored = np.zeros(0, dtype=regions.fixed_nodes.dtype)
        surf = surface_nodes(mesh, replace(regions, fixed_nodes=anchored), problem.ee_view)
        load, tethers = _released_hilum(mesh, regions, u, load, energy.deformation(u), gradients, lam, mu, volumes,
                                        HILUM_TETHER * stiffness)
        energy = replace(energy, load=load, tethers=tethers)
    springs = _Springs(surf, target, tree, stiffness, anchored, spacing, options.far_power, options.line_of_sight,
                       options.far_forward)
    fixed_dofs = node_dofs(anchored)
    low_rank = energy.low_rank
    steps: list[float] = []
    energies: list[float] = []
    rule = _LeastEnergy(options.tolerance, options.patience)
    solver, stopped, matrices = None, "iterations", 0
    for iteration in range(iterations):
        two_way = iteration >= forward_iterations
        planes, F = springs.at(mesh.points, u, two_way), energy.deformation(u)
        current = energy.value(u, F, planes)
        energies.append(current)
        if two_way:
            rule.record(current, iteration, u)
            if rule.settled:
                stopped = "energy settled"
                break
        F_inv, ln_J = inverse(F), np.log(determinant(F))
        gradient = energy.gradient(u, F, F_inv, ln_J, planes)
        if solver is None or iteration % options.refresh == 0 or iteration == forward_iterations:
            solver = newton_step_solver(solver, energy.hessian(F_inv, ln_J, planes, pattern), fixed_dofs,
                                        method=problem.solver_method, points=mesh.points, low_rank=low_rank)
            matrices += 1
        du = solver.solve(-gradient, prescribed=np.zeros(3 * mesh.n_nodes)).reshape(-1, 3)
        step = _line_search(energy, u, du, planes, current)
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
            energies.append(energy.value(u, energy.deformation(u), springs.at(mesh.points, u, True)))
            rule.record(energies[-1], iterations, u)
    final = len(steps)
    if rule.best is not None:
        final, u = rule.best[1], rule.best[2]
    info = {"spring_kPa_per_mm": stiffness, "forward_iterations": forward_iterations,
            "line_search_steps": steps, "energy_uJ": energies, "stopped": stopped, "returned_iteration": final,
            "hilum_released": bool(options.release_hilum), "far_power": float(options.far_power),
            "far_forward": bool(options.far_forward),
            "line_of_sight": bool(options.line_of_sight), "start_scale": start_scale,
            "start_radius_mm": start_radius, "newton_matrices": matrices}
    if options.release_hilum:  # how far the released hilum left its previous position
        moved = np.linalg.norm(u[regions.fixed_nodes] - previous.displacement[regions.fixed_nodes], axis=1)
        info["hilum_motion_mm"] = {"mean": float(moved.mean()), "max": float(moved.max())}
    return FitResult(u, {}, len(steps), history[final], history, info, load=load)


def balanced_state(problem: FitProblem, state: FitResult) -> FitResult:
    """``state`` with the load (3n,) mN that holds it in equilibrium on the problem's neo-Hookean
    model: the internal force at its displacement. The hyperelastic step started from it then
    moves the lung only where its springs (and further terms) pull, its elastic energy measured
    from that state's stresses: for a state that was fitted to images rather than by loads (the
    distance step), whose interior should stay while the surface is brought closer. ValueError for a
    state with an inverted element (the model is undefined there)."""
    mesh = problem.mesh
    check_material(problem.youngs_modulus_kpa, problem.poisson_ratio, mesh.n_tets)
    gradients = element_gradient_operators(mesh)
    F = displacement_gradient(mesh, state.displacement, gradients) + np.eye(3)
    inverted = int(np.sum(determinant(F) <= 0))
    if inverted:
        raise ValueError(f"{inverted} elements of the state are inverted, where the neo-Hookean model is "
                         "undefined: no load holds it")
    lam, mu = _lame_per_tet(problem.youngs_modulus_kpa, problem.poisson_ratio, mesh.n_tets)
    load = _internal_force(mesh, gradients, F, lam, mu, tet_signed_volumes(mesh.points, mesh.tets))
    return replace(state, load=load)


def _lame_per_tet(E, nu, n_tets: int) -> tuple[np.ndarray, np.ndarray]:
    """The Lamé parameters lam, mu (n_tets,) kPa of E (kPa, scalar or per tet) and nu."""
    lam, mu = (np.broadcast_to(value, (n_tets,)).astype(float) for value in lame_parameters(E, nu))
    return lam, mu


def _internal_force(mesh: TetMesh, gradients: np.ndarray, F: np.ndarray, lam: np.ndarray, mu: np.ndarray,
                    volumes: np.ndarray) -> np.ndarray:
    """The neo-Hookean internal force (3n,) mN at deformation gradients F (m, 3, 3), all J > 0."""
    return neo_hookean_forces(mesh, gradients, F, inverse(F), np.log(determinant(F)), lam, mu, volumes)


def admissible_start(mesh: TetMesh, regions: BoundaryRegions, displacement: np.ndarray,
                     min_jacobian: float = 0.05) -> tuple[np.ndarray, float, float | None]:
    """A start where every tet keeps its orientation, for the hyperelastic step (its neo-Hookean
    energy is undefined otherwise) and the image steps (which accept no update that inverts an
    element): the previous displacement u (n, 3) mm itself if it inverts no element, else u
    relaxed toward r, each lung's rigid part (the mean displacement of its fixed nodes: 0, or its
    hilum shift), only around the folded tets: r + (1 - (1 - a) w) (u - r), w = exp(-d^2 / 2R^2)
    with d a node's distance from the nearest folded tet (mm, EE frame) and R = 2, 4, 8, 16 median
    edges, then everywhere (w = 1), the first R whose fully relaxed fold is admissible, with the
    largest a (bisection, to 1/1024) at which every tet keeps J >= ``min_jacobian``. The fixed nodes keep their displacement when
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
    log.warning("the previous fit inverts %d elements, from which the fine step cannot start: it starts from it "
                "relaxed to %.3f %s (toward each lung's rigid hilum motion)", len(folded), low,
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
    forces = _internal_force(mesh, gradients, F, lam, mu, volumes)
    dofs = node_dofs(fixed)
    load = load.copy()
    load[dofs] = forces[dofs]
    areas = vertex_areas(mesh.points, regions.facets)[fixed]
    normals = np.tile(np.eye(3), (len(fixed), 1))
    positions = np.repeat(mesh.points[fixed] + displacement[fixed], 3, axis=0)
    return load, SpringPlanes(np.repeat(fixed, 3), normals, np.einsum("ij,ij->i", normals, positions),
                              np.repeat(tether_kpa_per_mm * areas, 3))
