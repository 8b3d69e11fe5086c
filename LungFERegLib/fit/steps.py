"""The fit steps by name: every step is ``step(problem, previous, options, progress) -> FitResult``
with its own options dataclass, so the pipeline chooses one from this table.

Positions LPS mm throughout (``problem``).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Callable

from ..progress import Progress
from .coarse import CoarseOptions, fit_coarse
from .displacement import DisplacementOptions, fine_displacement
from .hyperelastic import AFTER_DISTANCE, HyperelasticOptions, balanced_state, fine_hyperelastic
from .image import ImageOptions, fine_image
from .pressure_field import PressureFieldOptions, fine_pressure_field
from .problem import FitProblem, FitResult
from .springs import SpringsOptions, fine_springs


@dataclass(frozen=True)
class NoOptions:
    """The options of a step that has none (``keep``)."""


def keep(problem: FitProblem, previous: FitResult, options: NoOptions = NoOptions(),
         progress: Progress = None) -> FitResult:
    """The "none" fine step: the previous state, unchanged (the same object)."""
    return previous


@dataclass(frozen=True)
class DistanceHyperelasticOptions:
    """``distance-hyperelastic``: the distance step's options (the image step's, on the masks' signed
    distances: no density 1/J), then the hyperelastic step's (by default ``AFTER_DISTANCE``: the
    distance step has brought the surface close)."""

    distance: ImageOptions = field(default_factory=lambda: ImageOptions(mass_preserving=False,
                                                                        boundary_margin_voxels=0.0))
    hyperelastic: HyperelasticOptions = field(default_factory=lambda: HyperelasticOptions(**AFTER_DISTANCE))


def distance_then_hyperelastic(problem: FitProblem, previous: FitResult,
                               options: DistanceHyperelasticOptions = DistanceHyperelasticOptions(),
                               progress: Progress = None) -> FitResult:
    """The distance step for the interior (``fine_image`` on ``problem.images``, the masks' signed
    distances), then the hyperelastic step from its state for the surface, with the load that holds
    that state in equilibrium (``balanced_state``): the springs bring the surface close and the
    interior follows elastically from where the distance step put it. The result is the
    hyperelastic step's, its ``info["distance"]`` the distance step's info."""
    first = fine_image(problem, previous, options.distance,
                       None if progress is None else lambda f, m: progress(0.4 * f, m))
    result = fine_hyperelastic(problem, balanced_state(problem, first), options.hyperelastic,
                               None if progress is None else lambda f, m: progress(0.4 + 0.6 * f, m))
    return replace(result, info={**result.info, "distance": first.info})


@dataclass(frozen=True)
class FitStep:
    """A fit step: its function and the dataclass of its options."""

    run: Callable[[FitProblem, FitResult | None, Any, Progress], FitResult]
    options: type


#: name -> step: the coarse fit and the fine steps (``--fine``'s values but "auto")
FIT_STEPS: dict[str, FitStep] = {
    "coarse": FitStep(fit_coarse, CoarseOptions),
    "none": FitStep(keep, NoOptions),
    "displacement": FitStep(fine_displacement, DisplacementOptions),
    "springs": FitStep(fine_springs, SpringsOptions),
    "hyperelastic": FitStep(fine_hyperelastic, HyperelasticOptions),
    "pressure-field": FitStep(fine_pressure_field, PressureFieldOptions),
    "image": FitStep(fine_image, ImageOptions),
    "distance": FitStep(fine_image, ImageOptions),  # the image step on the masks' signed distances
    "distance-hyperelastic": FitStep(distance_then_hyperelastic, DistanceHyperelasticOptions),
}


def run_step(name: str, problem: FitProblem, previous: FitResult | None, options=None,
             progress: Progress = None) -> FitResult:
    """Run the step ``name`` of ``FIT_STEPS`` (options: its options dataclass; None: the defaults).
    ValueError for an unknown name or options of another step."""
    if name not in FIT_STEPS:
        raise ValueError(f"unknown fit step {name!r}; choose one of {', '.join(FIT_STEPS)}")
    step = FIT_STEPS[name]
    options = step.options() if options is None else options
    if not isinstance(options, step.options):
        raise ValueError(f"the {name!r} step takes {step.options.__name__}, not {type(options).__name__}")
    return step.run(problem, previous, options, progress)
