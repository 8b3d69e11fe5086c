"""The finite-element model of the EE lung, independent of any fit.

- ``material``: E, nu checks, Lamé parameters, regional moduli from a label map, linear and
  neo-Hookean stress.
- ``kinematics``: P1 shape-function gradients, displacement gradients F - I, closed-form 3 x 3
  determinant / inverse / cofactor, the gradient-jump (discrete H2) penalty.
- ``elasticity``: the linear-elastic stiffness (scikit-fem), consistent traction loads, Dirichlet
  support (``check_anchored``) and the interleaved dof numbering (``node_dofs``).
- ``solvers``: ``LinearSolver`` (condensed Dirichlet dofs; PARDISO or SuperLU factors, AMG-CG; a
  ``LowRank`` term beside the sparse matrix), ``make_solver``, ``newton_step_solver``.
- ``neo_hookean``: compressible neo-Hookean energy, forces, projected tangent, Newton solver.
- ``ordering`` (nested-dissection orders for SuperLU) and ``pardiso`` (MKL PARDISO's Cholesky).

Units: LPS mm, kPa, mN, uJ. The public names of the submodules are importable from here.
"""

from .elasticity import (ASSEMBLY_CHUNK, ASSEMBLY_GROUP_TETS, ASSEMBLY_THREADS, assemble_stiffness,
                         check_anchored, elastic_energy, facet_traction_load, node_dofs,
                         normal_traction_operator, rigid_body_modes)
from .kinematics import (cofactor, determinant, displacement_gradient, element_gradient_operators,
                         gradient_jump_matrix, inverse)
from .material import (STRESS_NAMES, RegionalModuli, check_material, lame_parameters, linear_stress,
                       neo_hookean_stress, regional_moduli, subtet_barycentres)
from .neo_hookean import (CONVEXITY_MARGIN, TetBlockPattern, neo_hookean_energy, neo_hookean_forces,
                          neo_hookean_tangent, solve_neo_hookean, tet_block_pattern)
from .solvers import (AMG_KINDS, DIRECT_MAX_DOFS, PARDISO_DIRECT_MAX_DOFS, LinearSolver, LowRank, amg_preconditioner,
                      make_solver, newton_step_solver, stacked_low_rank)

__all__ = [
    "ASSEMBLY_CHUNK", "ASSEMBLY_GROUP_TETS", "ASSEMBLY_THREADS", "assemble_stiffness", "check_anchored",
    "elastic_energy", "facet_traction_load", "node_dofs", "normal_traction_operator", "rigid_body_modes",
    "cofactor", "determinant", "displacement_gradient", "element_gradient_operators", "gradient_jump_matrix",
    "inverse", "STRESS_NAMES", "RegionalModuli", "check_material", "lame_parameters", "linear_stress",
    "neo_hookean_stress", "regional_moduli", "subtet_barycentres", "CONVEXITY_MARGIN", "TetBlockPattern",
    "neo_hookean_energy", "neo_hookean_forces", "neo_hookean_tangent", "solve_neo_hookean", "tet_block_pattern",
    "AMG_KINDS", "DIRECT_MAX_DOFS", "PARDISO_DIRECT_MAX_DOFS", "LinearSolver", "LowRank", "amg_preconditioner",
    "make_solver", "newton_step_solver", "stacked_low_rank",
]
