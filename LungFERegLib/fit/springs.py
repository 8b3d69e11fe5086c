"""The springs fine step: sliding (point-to-plane) penalty springs to the EI surface on the
linear-elastic model, on top of the coarse fit.

Positions LPS mm; spring stiffness kPa/mm (per unit area: a node's spring is that times its
vertex area, mN/mm); loads mN.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from ..fem import make_solver, node_dofs
from ..progress import Progress
from .problem import FitProblem, FitResult, inverted_elements
from .terms import (
    extra_gradient,
    extra_low_rank,
    surface_plane_rms,
    surface_spring_system,
)

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SpringsOptions:
    """stiffness_kpa_per_mm: the springs' stiffness per area (None: the mean modulus over the mesh
    size, E / h); iterations: correspondence updates (one factorisation of K + springs each)."""

    stiffness_kpa_per_mm: float | None = None
    iterations: int = 4


def fine_springs(problem: FitProblem, previous: FitResult, options: SpringsOptions = SpringsOptions(),
                 progress: Progress = None) -> FitResult:
    """Minimise 1/2 u'Ku - f'u + 1/2 alpha sum_s A_s (n_s . (x_s - q_s))^2 (+ the problem's further
    terms), with f the previous state's load, q_s and n_s the nearest EI point and normal;
    re-linearised ``options.iterations`` times (one factorisation of K + alpha S each). When an
    update would invert elements, alpha is halved (up to four times, the softer alpha kept for the
    later updates); when every try folds, the last unfolded state is returned.
    ``info["spring_kPa_per_mm"]`` is the alpha of the last accepted update. The fixed dofs keep the
    previous displacement (0 unless the hilum shifted)."""
    if previous.load is None:
        raise ValueError("the springs step balances the previous state's load: start it from a load fit "
                         "(the coarse fit), not from a state that prescribes the motion")
    mesh, surf, target = problem.mesh, problem.surface, problem.target
    tree = target.tree
    fixed_dofs = node_dofs(problem.regions.fixed_nodes)
    u = previous.displacement.copy()
    hilum = previous.displacement.ravel()  # the fixed dofs keep the previous values: 0 unless shifted
    history = [surface_plane_rms(u, surf, target, tree)]
    stiffness = (problem.mean_modulus_kpa / problem.mesh_size_mm if options.stiffness_kpa_per_mm is None
                 else options.stiffness_kpa_per_mm)
    matrix, low_rank = problem.stiffness, extra_low_rank(problem.terms)
    load = previous.load - extra_gradient(problem.terms, np.zeros_like(u))  # the terms' pull at u = 0
    for update in range(options.iterations):
        trial_stiffness = stiffness
        for attempt in range(5):  # softer springs while the correspondence would fold the mesh
            penalty, pull = surface_spring_system(u, surf, target, tree, mesh.n_nodes,
                                                  spring=trial_stiffness * surf.areas)
            solver = make_solver(matrix + penalty, fixed_dofs, method=problem.solver_method, points=mesh.points,
                                 low_rank=low_rank)
            trial = solver.solve(load + pull, prescribed=hilum).reshape(-1, 3)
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
        if progress is not None:
            progress((update + 1) / options.iterations, f"springs update {update + 1}: rms {history[-1]:.3f} mm")
    return FitResult(u, {}, len(history) - 1, history[-1], history, {"spring_kPa_per_mm": stiffness},
                     load=previous.load)
