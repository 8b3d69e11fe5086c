"""Fitting the FE model so that the deformed EE lung matches the EI lung.

- ``problem``: ``FitProblem`` (what every fit reads), ``FitResult`` (one fitted state), the EI
  ``TargetSurface`` and the free ``SurfaceNodes``.
- ``terms``: the data terms the steps share (symmetric plane mismatch, sliding springs,
  ``LinearResiduals`` for further terms such as matched points).
- ``coarse``: uniform region tractions (the coarse fit).
- fine steps, on top of it: ``pressure_field``, ``springs``, ``hyperelastic``, ``displacement``
  (the paper's), ``image`` (with ``image_mismatch``, the CT intensity term).
- ``steps``: the table ``FIT_STEPS`` of every step by name; each is
  ``step(problem, previous, options, progress) -> FitResult``.

All positions LPS mm; tractions kPa; displacements mm; loads mN.
"""

from .coarse import (
                      CoarseOptions,
                      LoadPattern,
                      fit_coarse,
                      fit_loads,
                      fit_magnitudes,
                      region_load_patterns,
)
from .displacement import DisplacementOptions, fine_displacement
from .hyperelastic import HyperelasticOptions, admissible_start, fine_hyperelastic
from .image import ImageOptions, fine_image
from .pressure_field import PressureFieldOptions, field_spacing, fine_pressure_field
from .problem import (
                      FitProblem,
                      FitResult,
                      ImagePair,
                      SurfaceNodes,
                      TargetSurface,
                      build_problem,
                      inverted_elements,
                      rest_state,
                      surface_nodes,
                      target_surface,
)
from .springs import SpringsOptions, fine_springs
from .steps import FIT_STEPS, DistanceHyperelasticOptions, run_step
from .terms import LinearResiduals, SpringPlanes, point_targets, spring_planes

__all__ = [
    "CoarseOptions", "LoadPattern", "fit_coarse", "fit_loads", "fit_magnitudes", "region_load_patterns",
    "DisplacementOptions", "fine_displacement", "HyperelasticOptions", "admissible_start", "fine_hyperelastic",
    "ImageOptions", "fine_image", "PressureFieldOptions", "field_spacing", "fine_pressure_field", "FitProblem",
    "FitResult", "ImagePair", "SurfaceNodes", "TargetSurface", "build_problem", "inverted_elements", "rest_state",
    "surface_nodes", "target_surface", "SpringsOptions", "fine_springs", "FIT_STEPS", "DistanceHyperelasticOptions",
    "run_step",
    "LinearResiduals", "SpringPlanes", "point_targets", "spring_planes",
]
