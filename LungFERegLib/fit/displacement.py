"""The displacement fine step (the paper's): prescribe every boundary node's displacement toward
its closest EI point, the correction smoothed over the surface, and solve for the interior.

Positions LPS mm; displacements mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..fem import make_solver
from ..mesh import node_components
from ..progress import Progress
from ..regions import surface_smoothing_weights
from .problem import FitProblem, FitResult
from .terms import (
    _closest_on_planes,
    extra_gradient,
    extra_low_rank,
    surface_plane_rms,
)


@dataclass(frozen=True)
class DisplacementOptions:
    """smoothing_mm: Gaussian radius of the correction over the surface (None: two mesh sizes);
    iterations: correspondence updates (one factorisation, reused)."""

    smoothing_mm: float | None = None
    iterations: int = 3


def _smooth_on_surface(values: np.ndarray, positions: np.ndarray, radius_mm: float, lung: np.ndarray,
                       kept: np.ndarray) -> np.ndarray:
    """Gaussian-weighted average of per-node values (b, c) over the ``kept`` (b,) bool nodes of the
    same lung within radius_mm; 0 where no kept node is that near (the mechanics carries them)."""
    weights = surface_smoothing_weights(positions, radius_mm, lung)
    if kept.all():
        return (weights @ values) / np.asarray(weights.sum(axis=1))
    total = np.asarray(weights @ kept.astype(float)).reshape(-1, 1)
    summed = weights @ np.where(kept[:, None], values, 0.0)
    return np.divide(summed, total, out=np.zeros_like(summed), where=total > 0)


def fine_displacement(problem: FitProblem, previous: FitResult,
                      options: DisplacementOptions = DisplacementOptions(), progress: Progress = None) -> FitResult:
    """Prescribe boundary displacements toward the EI surface (closest point-on-plane
    correspondence, correction smoothed over ``options.smoothing_mm`` from the nodes whose
    correspondence counts, ``field_of_view.forward_kept``) and solve the interior with
    every boundary node held (one factorisation of K, plus the problem's further terms, reused
    across iterations). The fixed nodes keep the previous displacement (0 unless shifted)."""
    mesh, surf, target, regions = problem.mesh, problem.surface, problem.target, problem.regions
    smoothing_mm = 2.0 * problem.mesh_size_mm if options.smoothing_mm is None else options.smoothing_mm
    boundary = np.unique(regions.facets)
    dofs = (3 * boundary[:, None] + np.arange(3)).ravel()
    solver = make_solver(problem.stiffness, dofs, method=problem.solver_method, points=mesh.points,
                         low_rank=extra_low_rank(problem.terms))
    pull = -extra_gradient(problem.terms, np.zeros((mesh.n_nodes, 3))) + np.zeros(3 * mesh.n_nodes)
    node_lung = node_components(mesh.n_nodes, mesh.tets)[1]
    tree = target.tree
    u = previous.displacement.copy()
    history = [surface_plane_rms(u, surf, target, tree)]
    for update in range(options.iterations):
        x = surf.reference + u[surf.nodes]
        goal, _, kept = _closest_on_planes(x, surf, target, tree)
        correction = _smooth_on_surface(goal - x, surf.reference, smoothing_mm, node_lung[surf.nodes], kept)
        prescribed = u.copy()
        prescribed[surf.nodes] += correction
        prescribed[regions.fixed_nodes] = previous.displacement[regions.fixed_nodes]  # 0 unless shifted
        u = solver.solve(pull, prescribed=prescribed.ravel()).reshape(-1, 3)
        history.append(surface_plane_rms(u, surf, target, tree))
        if progress is not None:
            progress((update + 1) / options.iterations, f"displacement update {update + 1}: rms {history[-1]:.3f} mm")
    return FitResult(u, {}, options.iterations, history[-1], history, {"smoothing_mm": smoothing_mm})
