"""The one place that knows the order of the stages: ``register()``.

The CLI (``lungfereg run``) and the Slicer logic both call ``register``; neither repeats any
stage. ``register`` reads as the method: working masks, mesh, EI surface, boundary regions, the
fit problem (stiffness and its factor), the coarse fit, one fine step (``fit.FIT_STEPS``), strain,
stress, surface error and resampling onto the output grid. Inputs and outputs are plain data:
boolean masks (k, j, i) with their LPS ``ImageGeometry``, a ``TetMesh``, numpy arrays in LPS
millimetres.
"""

from __future__ import annotations

import functools
import logging
import re
import threading
import time
from dataclasses import dataclass, field, replace

import numpy as np

from . import distance, fem, masks, meshing, regions, resample, surfaces
from . import field_of_view as fov
from . import frames as frames_
from .fem import pardiso
from .fit import (CoarseOptions, DisplacementOptions, DistanceHyperelasticOptions, FitProblem, FitResult,
                  HyperelasticOptions, ImageOptions,
                  ImagePair, PressureFieldOptions, SpringsOptions, build_problem, field_spacing, run_step,
                  target_surface)
from .fit.hyperelastic import AFTER_DISTANCE, HYPERELASTIC_FORWARD, HYPERELASTIC_ITERATIONS
from .fit.steps import NoOptions
from .geometry import TENSOR_COMPONENTS, ImageGeometry
from .io import InputError, holds_integers
from .landmarks import (DEFAULT_LANDMARK_WEIGHT, LANDMARK_RADIUS_FRACTION, LandmarkPairs, PlacedLandmarks, landmark_residuals,
                        landmark_summary, landmark_term, place_landmarks)
from .mesh import TetMesh, boundary_facets, tet_signed_volumes
from .progress import Cancelled, ProgressCallback
from .strain import strain_measures
from .threads import thread_budget

log = logging.getLogger(__name__)
__all__ = ["Cancelled", "ProgressCallback", "FINE_METHODS", "HILUM_MODES", "MATERIALS", "RegistrationOptions",
           "RegistrationResult", "parse_regional_moduli", "register", "STAGES"]

#: "auto" is "image" when both CT images are given, else "hyperelastic" with landmarks (its sliding
#: boundary follows them, the pressure field's smooth normal tractions cannot, and unlike the
#: linear springs it cannot fold under their pull: README *Landmarks*), else ``MASKS_ONLY_FINE``.
#: "pressure-field" (the masks-only default until 2026-12-24): a smooth normal traction field,
#: which never inverts an element and is the fastest of the surface-driven steps.
#: "hyperelastic": two-way sliding springs on the neo-Hookean model (fit.hyperelastic),
#: which follow the EI surface into recesses without inverting an element; its interior is that
#: model's equilibrium, so it always reports the neo-Hookean stress (--material is not read).
#: "distance": the image step on the masks' own signed distances (``distance_images``): masks only,
#: it asks each EE point to keep its depth below the pleura in proportion to the lung's size,
#: regularised by the FE model as the image step is; with --hilum translate the lowest landmark
#: error of any masks-only fit or registration measured on COPD 1 and 3, and on the phantoms the
#: closest masks-only strain (README *Real lungs, masks only*). "distance-hyperelastic": the distance
#: step, then the hyperelastic step from its state (``fit.steps.distance_then_hyperelastic``): its
#: interior and the hyperelastic step's surface.
FINE_METHODS = ("auto", "none", "displacement", "springs", "hyperelastic", "pressure-field", "image", "distance",
                "distance-hyperelastic")
#: "auto"'s fine step from the masks alone (no landmarks): the distance step's interior and the
#: hyperelastic step's surface, with the hilum deformed (``AUTO_HILUM``) and far power 4. On the
#: default lattice (benchmarks/README.md, *Real lungs*) it beats the pressure field on every real
#: case in both the landmark error (COPD 1-3: 8.53 / 12.47 / 3.78 against 10.65 / 13.74 / 4.49 mm)
#: and the surface (Hausdorff 3.2-4.1 % against 7-9 %), and on the phantoms (r(e_zz) 0.74 against
#: 0.51, RMS(J) 0.18 against 0.20), in 37-49 s a case on 2 cores.
MASKS_ONLY_FINE = "distance-hyperelastic"
#: the fine steps that end with the hyperelastic step (its options, the neo-Hookean material)
HYPERELASTIC_STEPS = ("hyperelastic", "distance-hyperelastic")
#: the fine steps that run on the masks' signed distances (``distance_images``)
DISTANCE_STEPS = ("distance", "distance-hyperelastic")
#: the distance step's weight of the elastic regulariser (``ImageOptions.alpha``; the image step's is
#: 0.3), chosen on COPD 1 and 2 (0.03 / 0.1 / 0.3 / 1: mean TRE 10.72 / 10.75 / 10.91 / 11.23 mm; of the
#: two that tie, the one that leans more on the model), COPD 3 held out
DISTANCE_ALPHA = 0.1
#: "fixed": the airways/hilum region has u = 0 (the paper's). "translate": each lung, its hilum
#: with it, may also translate rigidly, fitted with the loads (fit.coarse.translation_modes) and
#: refitted by the pressure field and the image step (with u, from the CTs); for scans whose
#: airways are not at the same place, e.g. per-phase pre-aligned data sets. "deform": as translate
#: in the coarse fit (and the distance step), then the fine step releases the hilum: in the
#: hyperelastic step it follows the surface springs like the rest of the boundary (fit.hyperelastic,
#: release_hilum), in the image step the CTs like the rest of the lung (fit.image, release_hilum);
#: for scans whose hilum is not a rigidly moved copy of the EE one; needs one of
#: ``HILUM_RELEASING_STEPS``. "auto" (default): ``AUTO_HILUM``.
HILUM_MODES = ("auto", "fixed", "translate", "deform")
#: the fine steps that can release the hilum (``--hilum deform``)
HILUM_RELEASING_STEPS = (*HYPERELASTIC_STEPS, "image")
#: "auto"'s hilum per fine step, "fixed" for the others. The image step releases it: the CTs show
#: where it went and how it stretched (on the four real-CT maps, where the airways move and stretch
#: with the tissue, r(e_zz) 0.980 / 0.919 / 0.966 / 0.975 translated -> 0.991 / 0.930 / 0.980 / 0.986
#: released, displacement 0.135 / 0.122 / 0.208 / 0.119 -> 0.110 / 0.102 / 0.184 / 0.105 mm; on
#: the five phantoms, whose hilum is still, r(e_zz) 0.990 -> 0.989 and RMS(J) 0.041 -> 0.043 on the
#: mean). distance-hyperelastic deforms it: on the real masks the hilum moved (COPD 1-3 TRE 8.52 / 12.46 / 3.77 mm deformed, 10.95 /
#: 13.47 / 4.19 held, on the lattice), though on the phantoms, whose hilum is still, holding it is
#: closer (r(e_zz) 0.89 against 0.74). The other masks-only steps hold it: masks alone cannot tell
#: a moved hilum from a deformation, and their measurements were made so.
AUTO_HILUM = {"image": "deform", "distance-hyperelastic": "deform"}
#: the hyperelastic steps' far power when none is given (``RegistrationOptions.hyperelastic_far_power``):
#: on the real masks it lowers the Hausdorff distance (distance-hyperelastic on the lattice, N25 5.36 ->
#: 4.41 %, COPD 1 3.49 -> 3.13 %, the TRE within 0.01 mm); on the phantoms it changes nothing (no EI
#: point lies far from the fitted surface)
HYPERELASTIC_FAR_POWER = 4.0
#: the tets the mesher aims at when no mesh size is given (``meshing.default_mesh_size``). The
#: surface-driven steps cost what their mesh costs; on a clinical CT (millions of lung voxels,
#: sampled to ``ImageOptions.max_voxels``) the image step costs what its voxels cost, so it takes a
#: finer mesh, which follows the strain near the lung wall that the coarser one smooths over (on
#: the small phantom, 26 k lung voxels, it costs: ``lungfereg demo`` takes 17 s against 10 s, for
#: RMS(J) 0.043 against 0.046 and r(e_xz) 0.83 against 0.77). On the four real-CT pairs (benchmarks/real_ct.py,
#: 2026-12-25) 110 k tets against 60 k: r(e_zz) 0.976 / 0.916 / 0.958 / 0.968 against 0.967 /
#: 0.914 / 0.940 / 0.960, displacement RMS 0.13-0.23 mm against 0.18-0.30, the same run time; the
#: diaphragm pair's weak components get a little noisier (r(e_xx) 0.87 against 0.90), and 160 k tets
#: add nothing there (r(e_zz) 0.976, r(e_xx) 0.84) at 1.6 times the time.
MESH_TARGET_TETS = 60_000
IMAGE_MESH_TARGET_TETS = 110_000
#: "linear": the fit's linear-elastic solution and its stress (the paper's). "neo-hookean": the
#: compressible neo-Hookean Cauchy stress, for large strains; after a surface-driven fine step the
#: interior is first re-solved with that model from the fitted boundary displacement (Newton from
#: the linear solution), after the image step the fitted displacement is kept as it is (its
#: interior comes from the CTs, which a re-solve would discard).
MATERIALS = ("linear", "neo-hookean")
#: How the strain and stress volumes on the grid are made from the per-tet values: "nodal" averages
#: them at the nodes (volume weighted, ``resample.nodal_average``) and interpolates linearly, a
#: smooth recovered field closer to a smooth truth; "element" gives each voxel its tet's constant
#: value. The mesh files keep the per-tet values either way.
STRAIN_VOLUMES = ("nodal", "element")


@dataclass(frozen=True)
class RegistrationOptions:
    """Parameters of one registration. Lengths in mm, stiffness in kPa."""

    mesh_size_mm: float | None = None  # target tet edge length; None: chosen from the lung size
    youngs_modulus_kpa: float = 1.0  # E; pressures are reported in kPa and in units of E
    poisson_ratio: float = 0.3  # nu, must be in (-1, 0.5)
    fine: str = "auto"  # one of FINE_METHODS
    solver: str = "auto"  # "auto", "direct" or "amg"
    green_lagrange: bool = True  # also output Green-Lagrange strain
    load_basis: str = "regional"  # coarse patterns: "regional" or the paper's two ("paper")
    # level-set smoothing of the masks; None: half the mesh size (gmsh: the surface size)
    smoothing_mm: float | None = None
    allow_inverted: bool = False  # keep a result with inverted elements instead of failing
    hilum: str = "auto"  # one of HILUM_MODES: the fixed region stays put, each lung may shift, or also deform
    # image step: also fit one HU offset of the EI CT (scans not calibrated alike); on calibrated pairs
    # it finds well under 1 HU and changes nothing measurable, on an offset pair it removes the J bias
    fit_hu_offset: bool = True
    # regional stiffness: ((label, E kPa), ...) for the labels of the stiffness label map given to
    # register(); tets elsewhere keep youngs_modulus_kpa
    regional_moduli_kpa: tuple[tuple[int, float], ...] = ()
    # pressure-field step: spacing of its Gaussian traction basis; None: max(2.5 h, 0.12 lung height).
    # Finer fits the surface closer (more load patterns, slower) but lets the loads vary faster.
    field_spacing_mm: float | None = None
    material: str = "linear"  # one of MATERIALS: the interior and the stress reported
    strain_volumes: str = "nodal"  # one of STRAIN_VOLUMES: the gridded strain (and stress) volumes
    # one of meshing.MESHERS: "stuffing" (uniform BCC lattice of mesh_size_mm) or "gmsh" (graded:
    # boundary triangles of surface_mesh_size_mm, None: a third of mesh_size_mm; optional package)
    mesher: str = "stuffing"
    surface_mesh_size_mm: float | None = None
    # hyperelastic step: most Newton iterations (the first four with forward springs only; it stops
    # earlier once its energy settles); None: fit.hyperelastic.HYPERELASTIC_ITERATIONS (40)
    hyperelastic_iterations: int | None = None
    # hyperelastic step: backward springs of EI points d > one boundary edge e from the surface pull
    # (d / e)^p times harder, so the fit chases its worst points (Hausdorff); 0: all alike; None:
    # HYPERELASTIC_FAR_POWER with the hyperelastic steps
    hyperelastic_far_power: float | None = None
    # matched landmarks (register(landmarks=...)): each pulls with a spring of this many E h (mN/mm
    # per kPa mm), times its file weight; landmarks.DEFAULT_LANDMARK_WEIGHT, chosen on held-out pairs
    landmark_weight: float = DEFAULT_LANDMARK_WEIGHT
    # landmarks: the radius (mm) of the tissue each one moves (Gaussian weights); 0: the point itself;
    # None: landmarks.LANDMARK_RADIUS_FRACTION of the EE lung's height
    landmark_radius_mm: float | None = None
    # frames between EE and EI (frames.py): N at volume fractions k/N, or at these lung volumes (mL)
    frames: int = 0
    frame_volumes_ml: tuple[float, ...] = ()

    def validated(self) -> "RegistrationOptions":
        """Self, after checking every value; raises InputError naming the bad one."""
        from .io import InputError

        if self.fine not in FINE_METHODS:
            raise InputError(f"unknown fine method {self.fine!r}; choose one of {', '.join(FINE_METHODS)}")
        if self.solver not in ("auto", "direct", "amg"):
            raise InputError(f"unknown solver {self.solver!r}; choose auto, direct or amg")
        if self.hilum not in HILUM_MODES:
            raise InputError(f"unknown hilum mode {self.hilum!r}; choose {', '.join(HILUM_MODES)}")
        if self.material not in MATERIALS:
            raise InputError(f"unknown material {self.material!r}; choose {' or '.join(MATERIALS)}")
        if self.strain_volumes not in STRAIN_VOLUMES:
            raise InputError(f"unknown strain volumes {self.strain_volumes!r}; choose {' or '.join(STRAIN_VOLUMES)}")
        if self.load_basis not in ("regional", "paper"):
            raise InputError(f"unknown load basis {self.load_basis!r}; choose regional or paper")
        if self.mesh_size_mm is not None and self.mesh_size_mm <= 0:
            raise InputError(f"mesh size must be positive (got {self.mesh_size_mm} mm)")
        meshing.check_mesher(self.mesher, self.surface_mesh_size_mm)
        if self.surface_mesh_size_mm is not None and not (np.isfinite(self.surface_mesh_size_mm)
                                                          and self.surface_mesh_size_mm > 0):
            raise InputError(f"surface mesh size must be a positive length (got {self.surface_mesh_size_mm} mm)")
        if self.field_spacing_mm is not None and not (np.isfinite(self.field_spacing_mm) and self.field_spacing_mm > 0):
            raise InputError(f"pressure-field spacing must be a positive length (got {self.field_spacing_mm} mm)")
        _check_hyperelastic_iterations(self.hyperelastic_iterations, self.fine)
        if self.hyperelastic_far_power is not None and not (np.isfinite(self.hyperelastic_far_power)
                                                            and 0 <= self.hyperelastic_far_power <= 8):
            raise InputError(f"--hyperelastic-far-power must be a number from 0 (off) to 8, got "
                             f"{self.hyperelastic_far_power}")
        if not (np.isfinite(self.landmark_weight) and self.landmark_weight > 0):
            raise InputError(f"--landmark-weight must be a positive number (the landmark springs' stiffness in units "
                             f"of E times the mesh size), got {self.landmark_weight}")
        if self.landmark_radius_mm is not None and not (np.isfinite(self.landmark_radius_mm)
                                                        and self.landmark_radius_mm >= 0):
            raise InputError(f"--landmark-radius must be a length of at least 0 mm, got {self.landmark_radius_mm}")
        fem.check_material(self.youngs_modulus_kpa, self.poisson_ratio)
        frames_.check_request(self.frames, self.frame_volumes_ml)
        labels = [label for label, _ in self.regional_moduli_kpa]
        if len(set(labels)) != len(labels):
            raise InputError(f"a label is given two regional moduli ({labels}); give each label once")
        if any(not float(label).is_integer() or label < 0 for label in labels):
            raise InputError(f"regional-modulus labels must be non-negative integers, the values of a label map "
                             f"(got {labels})")
        if self.regional_moduli_kpa:
            fem.check_material(np.array([E for _, E in self.regional_moduli_kpa], dtype=float), self.poisson_ratio)
        return self


def parse_regional_moduli(text: str) -> tuple[tuple[int, float], ...]:
    """``"1=0.5, 2=3"`` (items LABEL=KPA, separated by commas, semicolons or spaces) ->
    ((1, 0.5), (2, 3.0)), the form of ``RegistrationOptions.regional_moduli_kpa``. "" gives ().
    Raises InputError naming the item that is not LABEL=KPA."""
    items = []
    for item in re.split(r"[,;\s]+", re.sub(r"\s*=\s*", "=", text.strip())):  # "1 = 0.5" is one item
        if not item:
            continue
        label, equals, value = item.partition("=")
        try:
            if not equals:
                raise ValueError
            items.append((int(label), float(value)))
        except ValueError:
            raise InputError(f"{item!r} is not LABEL=KPA (e.g. 2=0.5: label 2 of the stiffness map at "
                             "0.5 kPa)") from None
    return tuple(items)


@dataclass
class RegistrationResult:
    """Everything one run produces, in LPS mm.

    ee_mesh: the reference (EE) mesh. displacement: (n, 3) node displacement u, x_EI = X + u.
    facets: (f, 3) boundary triangles of ee_mesh; facet_regions: (f,) region codes (regions.py).
    element_strain: name -> (m,) per-tet values (xx..yz, J, e1..e3, E_xx..E_yz, and the stress
    ``fem.STRESS_NAMES`` in kPa).
    reference_geometry: output grid. grid_displacement: (k, j, i, 3) float32 on it, outside the
    mesh the value of the nearest inside voxel (edge values beyond FILL_MARGIN_MM around the
    lung's box); grid_strain: mapping name -> (k, j, i) float32, 0 outside the lung, each volume
    built when looked up (``resample.GriddedNodeFields``, the nodal average interpolated, or with
    ``strain_volumes="element"`` ``resample.GriddedCellFields``: look a volume up once and keep it);
    grid_lung_mask: (k, j, i) bool. grid_strain also holds ``GRID_STRESS`` (kPa).
    ei_surface_points (p, 3) / ei_surface_triangles (t, 3): the true EI surface.
    surface_distance_mm: (n_boundary_nodes,) predicted-EI boundary node -> true EI surface.
    surface_node_real (n_boundary_nodes,) / ei_surface_real (p,) bool: the boundary nodes and EI
    vertices of the real lung surface, which the headline surface error covers (False on the caps
    of a lung cut by its grid, ``field_of_view.real_surface``; all True for uncut lungs).
    summary: the JSON-ready summary (CLI contract). timings_s: stage -> seconds.
    element_youngs_modulus_kpa: (m,) Young's modulus of each tet (kPa; uniform unless regional).
    landmarks: the landmark pairs located in the EE mesh (None without landmarks);
    landmark_residuals: per landmark the predicted EI point (l, 3) LPS mm and the residuals (l,) mm
    before and after the fit (``landmarks.landmark_residuals``).
    """

    ee_mesh: TetMesh
    displacement: np.ndarray
    facets: np.ndarray
    facet_regions: np.ndarray
    element_strain: dict[str, np.ndarray]
    reference_geometry: ImageGeometry
    grid_displacement: np.ndarray
    grid_strain: resample.GriddedCellFields  # or its subclass GriddedNodeFields
    grid_lung_mask: np.ndarray
    ei_surface_points: np.ndarray
    ei_surface_triangles: np.ndarray
    boundary_nodes: np.ndarray
    surface_distance_mm: np.ndarray
    summary: dict
    timings_s: dict[str, float] = field(default_factory=dict)
    element_youngs_modulus_kpa: np.ndarray | None = None
    landmarks: PlacedLandmarks | None = None
    landmark_residuals: dict | None = None
    #: the frames between EE and EI that options.frames / frame_volumes_ml asked for (frames.Frame)
    frames: list = field(default_factory=list)
    surface_node_real: np.ndarray | None = None
    ei_surface_real: np.ndarray | None = None


class _Stages:
    """Times the stages and forwards progress: stage k of n maps to [k/n, (k+1)/n]."""

    def __init__(self, names: list[str], progress: ProgressCallback | None):
        self.names, self.progress, self.timings = names, progress, {}
        self.current, self.started = None, time.perf_counter()

    def start(self, name: str) -> None:
        self._close()
        self.current, self.t0 = name, time.perf_counter()
        self.report(0.0, name.replace("_", " "))

    def report(self, fraction: float, message: str) -> None:
        if self.progress is not None:
            k = self.names.index(self.current)
            self.progress((k + min(max(fraction, 0.0), 1.0)) / len(self.names), message)

    def sub(self, fraction: float, message: str) -> None:
        self.report(fraction, f"{self.current.replace('_', ' ')}: {message}")

    def _close(self) -> None:
        if self.current is not None:
            self.timings[self.current] = round(time.perf_counter() - self.t0, 3)

    def finish(self) -> dict[str, float]:
        self._close()
        self.timings["total"] = round(time.perf_counter() - self.started, 3)
        if self.progress is not None:
            self.progress(1.0, "done")
        return self.timings


STAGES = ["masks", "meshing", "surfaces", "regions", "assembly", "coarse_fit", "fine_fit", "strain",
          "stress", "surface_error", "resampling", "frames"]


#: The fit solves one load case per pattern (about ten for the coarse step, a few hundred for the
#: pressure field), so a reused SuperLU factor beats AMG-CG (one CG run, ~3 s at 200 k tets, per
#: load case) up to these sizes. Measured on the 2-core machine, 200 k tets / 119 k dofs: factor 55 s,
#: 2.9 GB, 0.1 s per load case, against 1059 s of AMG-CG for the pressure field's 256 cases.
FIT_DIRECT_MAX_DOFS = 60_000
PRESSURE_FIELD_DIRECT_MAX_DOFS = 150_000
#: With PARDISO's Cholesky (pardiso.py) the factor is 4-15x cheaper: it serves every fit up to
#: 300 k dofs (about 600 k tets). On the 1 mm box (benchmarks/solver_benchmark.py, Intel Xeon)
#: 104 k free dofs factor in 3.6 s, 305 k in 24 s at 4.7 GB peak, 517 k in 71 s at 9.2 GB, above
#: the 8 GB bar (AMD EPYC: 7.4 / 55 / 167 s, the same memory).
PARDISO_FIT_DIRECT_MAX_DOFS = 300_000

#: The geometry stages (mask cleaning, level set, meshing, EI surface) run on voxels no finer than
#: needed: masks whose voxels are smaller than this fraction of the mesh size are coarsened by
#: integer blocks (masks.coarsened). The level set is smoothed over half a mesh size anyway.
WORKING_SPACING_FRACTION = 0.25
#: The displacement outside the mesh is the nearest inside value up to this far beyond the lung's
#: bounding box, and constant along the grid axes further out (resample.fill_outside_nearest).
FILL_MARGIN_MM = 10.0
#: stress fields that are also resampled onto the output grid (all eight stay on the meshes)
GRID_STRESS = ("stress_mean", "von_mises")


def _forward_iterations(fine: str) -> int:
    """The forward-only iterations the hyperelastic part of fine step ``fine`` starts with (for
    "auto", which may resolve to either hyperelastic step, the fewer)."""
    after_distance = AFTER_DISTANCE["forward_iterations"]
    return {"hyperelastic": HYPERELASTIC_FORWARD, "distance-hyperelastic": after_distance}.get(
        fine, min(HYPERELASTIC_FORWARD, after_distance))


def _check_hyperelastic_iterations(iterations: int | None, fine: str) -> None:
    """InputError unless ``iterations`` (None: the default) leaves at least one two-way iteration
    after the forward-only ones of fine step ``fine``."""
    forward = _forward_iterations(fine)
    if iterations is not None and not (float(iterations).is_integer() and iterations > forward):
        step = f"the {fine} step" if fine in HYPERELASTIC_STEPS else "the hyperelastic steps"
        raise InputError(f"--hyperelastic-iterations must be a whole number above {forward} (the forward-only "
                         f"iterations {step} starts with), got {iterations}")


def _fit_solver_method(requested: str, mesh: TetMesh, fine: str) -> str:
    if requested != "auto":
        return requested
    if pardiso.available():
        limit = PARDISO_FIT_DIRECT_MAX_DOFS
    else:
        limit = PRESSURE_FIELD_DIRECT_MAX_DOFS if fine == "pressure-field" else FIT_DIRECT_MAX_DOFS
    return "direct" if 3 * mesh.n_nodes <= limit else "amg"


def _check_reference_covers_lung(reference: ImageGeometry, ee_mask: np.ndarray, ee_geometry: ImageGeometry) -> None:
    """Fail before any work when the output grid misses the EE lung (checked on up to 5000 voxels)."""
    voxels = np.argwhere(ee_mask)[:: max(1, int(ee_mask.sum()) // 5000)]
    ijk = reference.lps_to_index(ee_geometry.index_to_lps(voxels[:, ::-1].astype(float)))
    inside = np.all((ijk > -0.5) & (ijk < np.asarray(reference.size) - 0.5), axis=1)
    if inside.mean() < 0.5:
        raise InputError(f"the reference grid (--ct) holds only {100 * inside.mean():.0f} % of the EE lung: give "
                         "a reference image that covers the EE mask (same patient frame)")


def _fine_options(options: RegistrationOptions):
    """The options dataclass of the fine step ``options.fine`` (resolved, not "auto"), from the
    registration's options; the steps take their mesh-size defaults (spring stiffness E / h,
    smoothing 2 h, the pressure field's spacing) from the problem."""
    fine = options.fine
    if fine == "pressure-field":
        return PressureFieldOptions(spacing_mm=options.field_spacing_mm, shifts=options.hilum != "fixed")
    if fine == "springs":
        return SpringsOptions()
    # the distance step translates the hilum unless it is held (deform: the hyperelastic step then releases it)
    distance = ImageOptions(alpha=DISTANCE_ALPHA, mass_preserving=False, hilum_translation=options.hilum != "fixed",
                            match_resolution=False, boundary_margin_voxels=0.0)  # signed distances are no voxel averages
    if fine in HYPERELASTIC_STEPS:
        surface = HyperelasticOptions(iterations=options.hyperelastic_iterations or HYPERELASTIC_ITERATIONS,
                                      release_hilum=options.hilum == "deform", far_power=options.hyperelastic_far_power,
                                      **(AFTER_DISTANCE if fine == "distance-hyperelastic" else {}))
        return surface if fine == "hyperelastic" else DistanceHyperelasticOptions(distance, surface)
    if fine == "displacement":
        return DisplacementOptions()
    if fine == "image":
        return ImageOptions(fit_offset=options.fit_hu_offset, hilum_translation=options.hilum == "translate",
                            release_hilum=options.hilum == "deform")
    if fine == "distance":  # signed distances are no densities, and no scanner calibrates them
        return distance
    return NoOptions()


def _fine_step(problem: FitProblem, coarse: FitResult, options: RegistrationOptions,
               progress: ProgressCallback | None) -> FitResult:
    """Run ``options.fine`` (resolved, not "auto") on top of the coarse fit; returns its FitResult
    (the coarse result itself for "none")."""
    return run_step(options.fine, problem, coarse, _fine_options(options), progress)


def _neo_hookean_interior(mesh: TetMesh, u: np.ndarray, facets: np.ndarray, E, nu: float,
                          options: RegistrationOptions, progress) -> tuple[np.ndarray, np.ndarray, dict, dict]:
    """Keep the fitted boundary displacement u (n, 3) mm and re-solve the interior with the
    compressible neo-Hookean model, by Newton from the linear solution (no body forces).
    Returns (u, its displacement gradients, strain measures, record for the summary)."""
    boundary = np.unique(facets)
    try:
        relaxed = fem.solve_neo_hookean(mesh, E, nu, fem.node_dofs(boundary), np.zeros(u.size),
                                              prescribed=u.ravel(), n_steps=1, initial=u.ravel(),
                                              method=options.solver, progress=progress).reshape(-1, 3)
    except RuntimeError as exc:
        raise InputError(f"the neo-Hookean interior did not converge by Newton from the linear solution ({exc}); "
                         "use --material linear") from exc
    change = np.linalg.norm(relaxed - u, axis=1)
    gradient = fem.displacement_gradient(mesh, relaxed)
    strain = strain_measures(gradient, green_lagrange=options.green_lagrange)
    log.info("neo-Hookean interior: displacement changed by at most %.3f mm (mean %.3f mm)", change.max(), change.mean())
    return relaxed, gradient, strain, {"interior": "re-solved from the fitted boundary displacement",
                                       "max_interior_change_mm": float(change.max()),
                                       "mean_interior_change_mm": float(change.mean())}


def _element_moduli(mesh: TetMesh, options: RegistrationOptions, labels: np.ndarray | None,
                    geometry: ImageGeometry) -> tuple[float | np.ndarray, dict]:
    """Young's modulus: options.youngs_modulus_kpa, or per tet from the stiffness label map.
    Returns (E, summary record {label: {"E_kPa", "tets": tets reaching into it,
    "volume_fraction": its share of the lung volume}}). InputError when no listed label reaches a
    tet (a map on another patient frame, or the wrong labels)."""
    E = options.youngs_modulus_kpa
    if labels is None:
        return E, {}
    moduli = {int(label): float(value) for label, value in options.regional_moduli_kpa}
    regional = fem.regional_moduli(mesh, labels, geometry, moduli, E)
    if not any(fraction.any() for fraction in regional.fractions.values()):
        raise InputError(f"no tet of the EE lung lies in a voxel labelled {sorted(moduli)} of the stiffness map "
                         f"(labels at the tets' centroids: {regional.labels_found.tolist()}, -1 = off the map); check "
                         "the labels and that the map is in the EE scan's frame")
    volumes = tet_signed_volumes(mesh.points, mesh.tets)
    record = {str(label): {"E_kPa": moduli[label], "tets": int(np.count_nonzero(fraction)),
                           "volume_fraction": float(volumes @ fraction / volumes.sum())}
              for label, fraction in regional.fractions.items()}
    log.info("regional stiffness: %s", ", ".join(f"label {k}: {v['tets']} tets at {v['E_kPa']:g} kPa"
                                                    for k, v in record.items()))
    unused = [label for label, r in record.items() if r["tets"] == 0]
    if unused:
        log.warning("regional stiffness: no tet lies in label(s) %s of the stiffness map; their moduli are unused",
                    ", ".join(unused))
    return regional.youngs_modulus_kpa, record


def _working_masks(ee_mask, ee_geometry: ImageGeometry, ei_mask, ei_geometry: ImageGeometry,
                   options: RegistrationOptions):
    """The EE and EI masks on the grids the geometry stages work on: each as given, or, when its
    voxels are much finer than the mesh needs (a clinical CT grid: 0.7 mm voxels for 9 mm tets),
    coarsened by integer blocks to at most ``WORKING_SPACING_FRACTION`` of the mesh size. Cleaning,
    level set, meshing and the EI surface then cost what they cost on a 2 mm grid; the outputs
    still use the reference grid. Grids that are fine enough (the phantom, the COPD masks) are
    used unchanged. With the graded mesher its boundary size stands for the mesh size.
    Returns (ee_mask, ee_geometry, ei_mask, ei_geometry), masks boolean (k, j, i)."""
    ee_mask = masks.checked_mask(ee_mask, ee_geometry, "EE mask")
    ei_mask = masks.checked_mask(ei_mask, ei_geometry, "EI mask")
    size = mesh_size(ee_mask, ee_geometry, options)
    size = meshing.mesher_sizes(options.mesher, size, options.surface_mesh_size_mm)[0] or size
    out = []
    for name, mask, geometry in (("EE", ee_mask, ee_geometry), ("EI", ei_mask, ei_geometry)):
        factors = masks.block_factors(geometry, WORKING_SPACING_FRACTION * size)
        if factors != (1, 1, 1):
            mask, geometry = masks.coarsened(mask, geometry, factors)
            log.info("%s mask coarsened by %s to %s mm voxels for meshing and surfaces", name, factors,
                     tuple(round(x, 3) for x in geometry.spacing))
        out += [mask, geometry]
    return tuple(out)


def _unfolding_fine_steps(fine: str) -> str:
    """The fine steps to suggest after ``fine`` folded the mesh: the hyperelastic step, which
    cannot invert an element, and the pressure field, which guards against folds; not the one
    that just folded it."""
    steps = [f"--fine {name}{note}, " for name, note in (("hyperelastic", " (it cannot invert an element)"),
                                                         ("pressure-field", "")) if name != fine]
    return "".join(steps)


def _element_statistics(fields: dict[str, np.ndarray], volumes: np.ndarray,
                        names: tuple[str, ...] = (*TENSOR_COMPONENTS, "J")) -> dict:
    """Volume-weighted mean and SD over the tets of each named per-tet field (default: the strain
    components and J), and its smallest and largest tet value (a few extreme tets, e.g. the
    recess tips a surface fit stretches, show there and not in the SD)."""
    out = {}
    for name in names:
        mean = float(np.average(fields[name], weights=volumes))
        out[name] = {"mean": mean, "std": float(np.sqrt(np.average((fields[name] - mean) ** 2, weights=volumes))),
                     "min": float(np.min(fields[name])), "max": float(np.max(fields[name]))}
    return out


def _grid_statistics(grid_strain: resample.GriddedCellFields) -> dict:
    """Mean, SD, smallest and largest value over the voxels inside the mesh of each strain
    component and J."""
    values = {name: grid_strain.inside_values(name).astype(float) for name in (*TENSOR_COMPONENTS, "J")}
    return {name: {"mean": float(v.mean()), "std": float(v.std()), "min": float(v.min()), "max": float(v.max())}
            for name, v in values.items()}


class _OneOpenBLASThread:
    """OpenBLAS (numpy's and scipy's BLAS) on one thread while any ``register`` call runs, and
    the setting from before the first call given back when the last one ends. Our dense algebra
    is batched 3x3 work that gains nothing from threads, while idle OpenBLAS threads spin and
    take cores from MKL PARDISO's factorisations and the writer threads (measured: Jacobi-CG on
    100 k tets 14-20 s with two OpenBLAS threads, 1.1-1.6 s with one). MKL and OpenMP keep theirs.

    OpenBLAS has one process-wide pool, and threadpoolctl (>= 3.8) lets only one Python thread
    at a time change it. Calls overlapping in threads therefore share one limit: a count under a
    lock makes the first set it and the last restore it, each after taking control of the pool
    (otherwise a call that ends first restores the caller's setting under the others, and the last
    one to end restores "one thread" for good)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._users = 0
        self._limit = None

    def __enter__(self) -> None:
        from threadpoolctl import OpenBLASController, ThreadpoolController

        with self._lock:
            if self._users == 0:
                OpenBLASController.clear_controlling_thread(force=True)
                self._limit = ThreadpoolController().select(internal_api="openblas").limit(limits=1)
            self._users += 1

    def __exit__(self, *exc) -> None:
        from threadpoolctl import OpenBLASController

        with self._lock:
            self._users -= 1
            if self._users == 0:
                OpenBLASController.clear_controlling_thread(force=True)
                self._limit.restore_original_limits()
                OpenBLASController.clear_controlling_thread(force=True)
                self._limit = None


#: the one guard of this process's OpenBLAS pool (a process-wide resource needs a process-wide count)
_ONE_OPENBLAS_THREAD = _OneOpenBLASThread()


def _openblas_on_one_thread(function):
    """Run ``function`` inside ``_ONE_OPENBLAS_THREAD``, also when it raises."""
    @functools.wraps(function)
    def limited(*args, **kwargs):
        with _ONE_OPENBLAS_THREAD:
            return function(*args, **kwargs)

    return limited


@_openblas_on_one_thread
def register(
    ee_mask: np.ndarray,
    ee_geometry: ImageGeometry,
    ei_mask: np.ndarray,
    ei_geometry: ImageGeometry,
    options: RegistrationOptions = RegistrationOptions(),
    fixed_mask: np.ndarray | None = None,
    fixed_geometry: ImageGeometry | None = None,
    reference_geometry: ImageGeometry | None = None,
    progress: ProgressCallback | None = None,
    diaphragm_mask: np.ndarray | None = None,
    diaphragm_geometry: ImageGeometry | None = None,
    ee_ct: np.ndarray | None = None,
    ei_ct: np.ndarray | None = None,
    ei_ct_geometry: ImageGeometry | None = None,
    stiffness_labels: np.ndarray | None = None,
    stiffness_geometry: ImageGeometry | None = None,
    landmarks: LandmarkPairs | None = None,
    _match_cut: bool = False,
) -> RegistrationResult:
    """Fit the FE model so the deformed EE lung matches the EI lung.

    ee_mask, ei_mask: boolean (k, j, i) arrays on their own LPS grids (the grids may differ).
    fixed_mask / diaphragm_mask: optional region overrides on their own grids (default: ee_geometry).
    reference_geometry: output grid (default: ee_geometry).
    ee_ct, ei_ct: HU images (k, j, i) for ``fine="image"``; ee_ct lies on reference_geometry,
    ei_ct on ei_ct_geometry (default: ei_geometry).
    stiffness_labels: integer label image (k, j, i) on stiffness_geometry (default: ee_geometry)
    whose labels ``options.regional_moduli_kpa`` gives moduli (``fem.regional_moduli``).
    landmarks: matched EE -> EI points (LPS mm, ``landmarks.read_landmark_pairs``): each EE landmark
    inside the EE mesh pulls the fit toward its EI partner in every step (``landmarks`` module);
    those outside are reported and left out.
    progress: called as progress(fraction, message) between and inside stages; it may raise
    ``Cancelled`` to stop the run.
    A lung mask that touches a face of its grid is cut by the field of view: the run warns, reports
    it (``summary["field_of_view"]``), leaves the cap that closes the lung there out of every
    surface term of the fit and reports the surface error over the real surface (and, as
    ``whole_surface``, over all of it). ``_match_cut`` (private, for tests and benchmarks): True
    matches the caps as lung surface, as before issue 31; the reports stay the same.
    Raises InputError for bad input (empty masks, unanchored lungs, nu >= 0.5, inverted elements
    after the fit unless ``options.allow_inverted``).
    """
    options = _resolved_options(options, ee_ct, ei_ct, stiffness_labels, stiffness_geometry or ee_geometry,
                                landmarks is not None)
    thread_budget(1)  # a bad LUNGFEREG_THREADS fails here, not after the meshing
    reference_geometry = reference_geometry or ee_geometry
    stages = _Stages(STAGES, progress)

    stages.start("masks")
    lungs = _prepare_lungs(ee_mask, ee_geometry, ei_mask, ei_geometry, reference_geometry, options)
    frames_.check_volumes_in_range(options.frame_volumes_ml, lungs.ee_volume_mm3 / 1000, lungs.ei_volume_mm3 / 1000,
                                   "the masks")
    stages.start("meshing")
    meshed = _mesh_ee_lung(lungs, options, stages.sub)
    mesh = meshed.mesh
    stages.start("surfaces")
    ei_surface_size = min(lungs.ei_geometry.spacing)
    ei_points, ei_triangles = surfaces.mask_surface(lungs.ei_mask, lungs.ei_geometry, size_mm=ei_surface_size)
    facets, _ = boundary_facets(mesh.tets)
    boundary_nodes = np.unique(facets)
    ee_view, ei_view = _fields_of_view(ee_mask, ee_geometry, ei_mask, ei_geometry, lungs, meshed, ei_surface_size)
    cuts = {"ee": fov.cut_record(ee_view, mesh.points, facets), "ei": fov.cut_record(ei_view, ei_points, ei_triangles)}
    for name, record in cuts.items():
        fov.warn_if_cut(name.upper(), record)
    fit_ee_view, fit_ei_view = (fov.UNCUT, fov.UNCUT) if _match_cut else (ee_view, ei_view)
    stages.start("regions")
    # the region masks' default grid is the EE mask's as given, not the working grid made from it
    boundary = regions.label_boundary(mesh, facets, meshed.size_mm, fixed_mask=fixed_mask,
                                      fixed_geometry=fixed_geometry or ee_geometry, diaphragm_mask=diaphragm_mask,
                                      diaphragm_geometry=diaphragm_geometry or ee_geometry)
    fem.check_anchored(mesh, boundary.fixed_nodes)
    placed = None if landmarks is None else place_landmarks(mesh, landmarks, mesh.points[boundary_nodes], ei_points)
    stages.start("assembly")
    element_E, regional = _element_moduli(mesh, options, stiffness_labels, stiffness_geometry or ee_geometry)
    if options.fine in DISTANCE_STEPS:
        images = distance_images(lungs.ee_mask, lungs.ee_geometry, lungs.ei_mask, lungs.ei_geometry,
                                 lungs.ei_volume_mm3 / lungs.ee_volume_mm3)
        located = None
    elif ee_ct is None or ei_ct is None:
        images, located = None, None
    else:  # the image step's CT voxels in the mesh, located once for it and the output volumes
        located = resample.locate_inside(mesh, reference_geometry) if options.fine == "image" else None
        images = ImagePair(ee_ct, reference_geometry, ei_ct, ei_ct_geometry or ei_geometry, lungs.ee_mask,
                           lungs.ee_geometry, ee_voxels_in_mesh=located)
    problem = build_problem(mesh, boundary, target_surface(ei_points, ei_triangles, view=fit_ei_view), element_E,
                            options.poisson_ratio, meshed.size_mm, lung_height_mm=lungs.height_mm,
                            solver_method=options.solver,
                            factor_method=_fit_solver_method(options.solver, mesh, options.fine), images=images,
                            ee_view=fit_ee_view)
    radius = (LANDMARK_RADIUS_FRACTION * lungs.height_mm if options.landmark_radius_mm is None
              else options.landmark_radius_mm)  # of the tissue each landmark moves, mm
    if placed is not None and placed.used.any():
        spring = options.landmark_weight * problem.mean_modulus_kpa * meshed.size_mm  # mN/mm per unit weight
        problem = replace(problem, terms=(landmark_term(mesh, placed, spring, radius),))
        if options.material == "neo-hookean" and options.fine not in ("image", "distance", *HYPERELASTIC_STEPS):
            log.warning("--material neo-hookean re-solves the interior from the fitted boundary, so the landmarks "
                        "act only through the boundary there; --fine hyperelastic keeps them in the interior")
    stages.start("coarse_fit")
    coarse = run_step("coarse", problem, None, CoarseOptions(options.load_basis, shifts=options.hilum != "fixed"),
                      stages.sub)
    stages.start("fine_fit")
    fine = _fine_step(problem, coarse, options, stages.sub)
    problem, images = replace(problem, images=None), None  # not read again; `located` goes after the resampling
    stages.start("strain")
    u = fine.displacement
    gradient, element_strain, n_inverted = _strain(mesh, u, options)
    stages.start("stress")  # with --material neo-hookean, also the interior re-solve
    u, gradient, element_strain, element_stress, material_info = _stress(
        mesh, u, gradient, element_strain, n_inverted, facets, element_E, options, stages.sub)
    residuals = None if placed is None else landmark_residuals(mesh, placed, u)
    stages.start("surface_error")
    predicted = (mesh.points + u)[boundary_nodes]
    node_real, ei_real = fov.real_surface(mesh.points[boundary_nodes], predicted, ei_points, ee_view, ei_view)
    errors = distance.surface_errors(predicted, ei_points, ei_triangles,
                                     pred_triangles=np.searchsorted(boundary_nodes, facets),
                                     characteristic_length_mm=lungs.height_mm, pred_kept=node_real, true_kept=ei_real)
    node_distance = errors.pop("per_node_mm")
    stages.start("resampling")
    inside, point_grid, grid_strain = _gridded(mesh, u, element_strain, element_stress, reference_geometry,
                                               options.strain_volumes, located)
    del located  # the gridded fields keep what they need of it
    grid_u = _filled_displacement(point_grid, inside, reference_geometry)
    mask_errors = moved_mask_surface_error(lungs.ee_mask, lungs.ee_geometry, grid_u, reference_geometry, ei_points,
                                           ei_triangles, ee_view, ei_view, lungs.height_mm, ei_surface_size)
    stages.start("frames")
    frames = _frames(mesh, u, boundary, element_E, options, stages.sub)
    timings = stages.finish()

    summary = _summary(options, lungs, meshed, problem, boundary, coarse, fine, element_strain, element_stress,
                       n_inverted, material_info, regional, errors, grid_strain, timings)
    if placed is not None:
        summary["landmarks"] = {**landmark_summary(placed, residuals, options.landmark_weight), "radius_mm": radius}
    summary["frames"] = frames_.frame_table(frames, mesh)
    summary["field_of_view"] = _field_of_view_summary(cuts, problem, not _match_cut)
    summary["mask_surface_error"] = mask_errors
    return RegistrationResult(
        ee_mesh=mesh, displacement=u, facets=facets, facet_regions=boundary.labels,
        element_strain={**element_strain, **element_stress}, reference_geometry=reference_geometry,
        grid_displacement=grid_u, grid_strain=grid_strain, grid_lung_mask=inside,
        ei_surface_points=ei_points, ei_surface_triangles=ei_triangles,
        boundary_nodes=boundary_nodes, surface_distance_mm=node_distance,
        summary=summary, timings_s=timings,
        element_youngs_modulus_kpa=np.broadcast_to(np.asarray(element_E, dtype=float), (mesh.n_tets,)).copy(),
        landmarks=placed, landmark_residuals=residuals,
        frames=frames, surface_node_real=node_real, ei_surface_real=ei_real)


def _field_of_view_summary(cuts: dict, problem: FitProblem, excluded: bool) -> dict:
    """``summary["field_of_view"]``: per lung ("ee", "ei") its ``field_of_view.cut_record`` and
    how many of its surface points the fit does not match (EE: free boundary nodes, EI: vertices),
    and ``excluded_from_fit`` (False only for the private ``register(_match_cut=True)``)."""
    return {"ee": {**cuts["ee"], "unmatched_nodes": int(np.count_nonzero(~problem.surface.matchable))},
            "ei": {**cuts["ei"], "unmatched_vertices": int(np.count_nonzero(~problem.target.matchable))},
            "excluded_from_fit": bool(excluded)}


def _resolved_options(options: RegistrationOptions, ee_ct, ei_ct, stiffness_labels,
                      stiffness_geometry: ImageGeometry, landmarks: bool = False) -> RegistrationOptions:
    """The options validated, with "auto" resolved (the image step when both CTs are given, else
    the hyperelastic step with landmarks, else ``MASKS_ONLY_FINE``; the hilum by ``AUTO_HILUM``) and
    the hyperelastic step's material;
    InputError for a combination the inputs or the fine step cannot honour, before any work."""
    options = options.validated()
    if bool(options.regional_moduli_kpa) != (stiffness_labels is not None):
        raise InputError("regional stiffness needs both a label map (--stiffness-map) and the modulus of at least "
                         "one of its labels (--regional-E LABEL=KPA); give both or neither")
    if stiffness_labels is not None and tuple(np.shape(stiffness_labels)) != tuple(stiffness_geometry.array_shape):
        raise InputError(f"the stiffness label map has shape {np.shape(stiffness_labels)} but its geometry expects "
                         f"(k, j, i) = {stiffness_geometry.array_shape}")
    if stiffness_labels is not None and not holds_integers(stiffness_labels):
        raise InputError("the stiffness map is not a label map (it holds non-integer values); give an integer "
                         "label image, e.g. a segmentation exported as a labelmap")
    if options.fine == "image" and (ee_ct is None or ei_ct is None):
        raise InputError("the image fine step needs both CT images: give --ct EE_CT and --ct-ei EI_CT")
    if options.fine == "auto":
        masks_only = "hyperelastic" if landmarks else MASKS_ONLY_FINE
        options = replace(options, fine="image" if ee_ct is not None and ei_ct is not None else masks_only)
    if options.hilum == "auto":
        options = replace(options, hilum=AUTO_HILUM.get(options.fine, "fixed"))
    if options.fine in HYPERELASTIC_STEPS and options.material != "neo-hookean":
        log.info("the hyperelastic fine step fits the neo-Hookean model, so its stress is reported")
        options = replace(options, material="neo-hookean")
    if options.field_spacing_mm is not None and options.fine != "pressure-field":
        raise InputError(f"--field-spacing sets the pressure-field step's basis, but the fine step is "
                         f"'{options.fine}'; drop --field-spacing or use --fine pressure-field")
    if options.hyperelastic_far_power is None:
        options = replace(options, hyperelastic_far_power=HYPERELASTIC_FAR_POWER if options.fine in HYPERELASTIC_STEPS
                          else 0.0)
    elif options.hyperelastic_far_power and options.fine not in HYPERELASTIC_STEPS:
        raise InputError(f"--hyperelastic-far-power weights the hyperelastic step's springs, but the fine step is "
                         f"'{options.fine}'; drop it or use --fine hyperelastic")
    if options.hilum == "deform" and options.fine not in HILUM_RELEASING_STEPS:
        raise InputError(f"--hilum deform lets the hilum follow the surface in the hyperelastic step or the CTs in "
                         f"the image step, but the fine step is '{options.fine}': use --fine hyperelastic, "
                         "--fine distance-hyperelastic or (with both CTs) --fine image, or --hilum translate")
    if options.hyperelastic_iterations is not None and options.fine not in HYPERELASTIC_STEPS:
        raise InputError(f"--hyperelastic-iterations sets the hyperelastic step's iterations, but the fine step is "
                         f"'{options.fine}'; drop it or use --fine hyperelastic")
    _check_hyperelastic_iterations(options.hyperelastic_iterations, options.fine)  # auto resolved: its own count
    return options


def distance_images(ee_mask: np.ndarray, ee_geometry: ImageGeometry, ei_mask: np.ndarray,
                    ei_geometry: ImageGeometry, volume_ratio: float) -> ImagePair:
    """The images of the distance step: the cleaned EE and EI lung masks (k, j, i) bool on their
    LPS grids as their signed distances (``masks.signed_distance_image``), the EI one divided by
    the cube root of ``volume_ratio`` (EI / EE lung volume), so that the step asks each EE point to keep its
    relative depth below the pleura: where a uniform expansion would put it. The EE mask picks the
    voxels of the term."""
    return ImagePair(masks.signed_distance_image(ee_mask, ee_geometry), ee_geometry,
                     masks.signed_distance_image(ei_mask, ei_geometry, volume_ratio ** (1 / 3)), ei_geometry,
                     ee_mask, ee_geometry)


@dataclass(frozen=True)
class _Lungs:
    """The cleaned EE and EI lung masks (k, j, i) bool on their working grids (LPS), their lung
    component counts and volumes (mm^3), the EE lung's superior-inferior extent (mm) and the share
    of the EE lung inside the EI lung."""

    ee_mask: np.ndarray
    ee_geometry: ImageGeometry
    ei_mask: np.ndarray
    ei_geometry: ImageGeometry
    ee_parts: int
    ei_parts: int
    ee_volume_mm3: float
    ei_volume_mm3: float
    height_mm: float
    ee_inside_ei: float


def _prepare_lungs(ee_mask, ee_geometry: ImageGeometry, ei_mask, ei_geometry: ImageGeometry,
                   reference_geometry: ImageGeometry, options: RegistrationOptions) -> _Lungs:
    """Masks stage: the working grids, the overlap check, the cleaned lungs and their measures;
    InputError when the reference grid misses the EE lung."""
    ee_mask, ee_geometry, ei_mask, ei_geometry = _working_masks(ee_mask, ee_geometry, ei_mask, ei_geometry, options)
    overlap = masks.check_lungs_overlap(ee_mask, ee_geometry, ei_mask, ei_geometry)
    ee_clean, ee_parts = masks.clean_lung_mask(ee_mask, ee_geometry)
    ei_clean, ei_parts = masks.clean_lung_mask(ei_mask, ei_geometry)
    if ee_parts != ei_parts:
        log.warning("EE mask has %d lung component(s), EI mask %d", ee_parts, ei_parts)
    lungs = _Lungs(ee_clean, ee_geometry, ei_clean, ei_geometry, ee_parts, ei_parts,
                   masks.mask_volume_mm3(ee_clean, ee_geometry), masks.mask_volume_mm3(ei_clean, ei_geometry),
                   masks.superior_inferior_extent_mm(ee_clean, ee_geometry), overlap)
    _check_reference_covers_lung(reference_geometry, ee_clean, ee_geometry)
    return lungs


@dataclass(frozen=True)
class _Meshed:
    """The EE mesh, its target edge (mm), boundary triangle size and level-set smoothing (mm, None
    where not used) and its quality record."""

    mesh: TetMesh
    size_mm: float
    surface_size_mm: float | None
    smoothing_mm: float | None
    quality: meshing.MeshQuality


def mesh_size(ee_mask: np.ndarray, ee_geometry: ImageGeometry, options: RegistrationOptions) -> float:
    """The mesh size (mm) of the run: ``options.mesh_size_mm``, or for about ``MESH_TARGET_TETS``
    tets of the EE mask (k, j, i) on its grid, ``IMAGE_MESH_TARGET_TETS`` for the image step
    (``options.fine`` resolved)."""
    if options.fine == "auto":
        raise ValueError("mesh_size needs the resolved options: 'auto' becomes the image step when both CTs are "
                         "given (pipeline._resolved_options)")
    target = IMAGE_MESH_TARGET_TETS if options.fine == "image" else MESH_TARGET_TETS
    return options.mesh_size_mm or meshing.default_mesh_size(ee_mask, ee_geometry, target)


def _mesh_ee_lung(lungs: _Lungs, options: RegistrationOptions, progress) -> _Meshed:
    """Meshing stage: the mesh size (given or from the lung), a pressure-field spacing checked
    before any meshing, and the tets of the cleaned EE lung."""
    size = mesh_size(lungs.ee_mask, lungs.ee_geometry, options)
    if options.fine == "pressure-field":
        field_spacing(options.field_spacing_mm, size, lungs.height_mm)  # refuse a spacing finer than the mesh
    surface_size, smoothing = meshing.mesher_sizes(options.mesher, size, options.surface_mesh_size_mm,
                                                   options.smoothing_mm)
    mesh = meshing.mesh_mask(lungs.ee_mask, lungs.ee_geometry, size_mm=size, smoothing_mm=smoothing,
                             progress=progress, mesher=options.mesher, surface_size_mm=surface_size)
    return _Meshed(mesh, size, surface_size, smoothing, meshing.mesh_quality(mesh))


def _fields_of_view(ee_mask, ee_geometry: ImageGeometry, ei_mask, ei_geometry: ImageGeometry, lungs: _Lungs,
                    meshed: _Meshed, ei_surface_size_mm: float) -> tuple[fov.FieldOfView, fov.FieldOfView]:
    """The EE and EI lungs' fields of view (``field_of_view.FieldOfView``): the faces of the grids
    as given (the scans' fields of view) that each mask touches, with the margin of the surface
    made from it: twice the EE level set's smoothing sigma, twice the EI surface's (its size), plus
    one working voxel (the grids the geometry stages used)."""
    ee_view = fov.field_of_view(ee_mask, ee_geometry, 2.0 * meshed.smoothing_mm, lungs.ee_geometry.spacing)
    ei_view = fov.field_of_view(ei_mask, ei_geometry, ei_surface_size_mm, lungs.ei_geometry.spacing)
    return ee_view, ei_view


def _strain(mesh: TetMesh, u: np.ndarray, options: RegistrationOptions):
    """Strain stage: displacement gradients (m, 3, 3) and strain measures of u (n, 3) mm, and the
    count of inverted tets; InputError for inverted tets unless ``allow_inverted``.
    Returns (gradient, strain measures, n_inverted)."""
    gradient = fem.displacement_gradient(mesh, u)
    element_strain = strain_measures(gradient, green_lagrange=options.green_lagrange)
    n_inverted = int(np.sum(element_strain["J"] <= 0))
    if n_inverted and not options.allow_inverted:
        raise InputError(
            f"{n_inverted} elements are inverted (J <= 0) after the '{options.fine}' fit: the surface "
            f"correspondence folded the mesh; use {_unfolding_fine_steps(options.fine)}a larger --mesh-size, or "
            "--allow-inverted to keep the result anyway")
    return gradient, element_strain, n_inverted


def _stress(mesh: TetMesh, u: np.ndarray, gradient: np.ndarray, element_strain: dict, n_inverted: int,
            facets: np.ndarray, element_E, options: RegistrationOptions, progress):
    """Stress stage: the linear stress, or with ``material="neo-hookean"`` the neo-Hookean Cauchy
    stress, after re-solving the interior from the fitted boundary for the surface-driven steps.
    Returns (u, gradient, strain, stress (kPa per tet), material record for the summary)."""
    nu = options.poisson_ratio
    if options.material != "neo-hookean":
        return u, gradient, element_strain, fem.linear_stress(gradient, element_E, nu), {}
    if n_inverted:
        raise InputError(f"{n_inverted} elements are inverted after the fit, where the neo-Hookean model is "
                         "undefined (J <= 0), so --allow-inverted cannot be combined with --material "
                         "neo-hookean: use --material linear, or --fine pressure-field or a larger --mesh-size")
    if options.fine in ("image", "distance"):
        material_info = {"interior": f"the {options.fine} step's displacement, kept; the stress is evaluated on it"}
    elif options.fine == "hyperelastic":
        material_info = {"interior": "the hyperelastic fit's neo-Hookean equilibrium"}
    elif options.fine == "distance-hyperelastic":
        material_info = {"interior": "the hyperelastic fit's neo-Hookean equilibrium under the load that holds the "
                                     "distance step's state"}
    else:
        u, gradient, element_strain, material_info = _neo_hookean_interior(mesh, u, facets, element_E, nu, options,
                                                                           progress)
    return u, gradient, element_strain, fem.neo_hookean_stress(gradient, element_E, nu), material_info


def _frames(mesh: TetMesh, u: np.ndarray, boundary: regions.BoundaryRegions, element_E,
            options: RegistrationOptions, progress) -> list:
    """Frames stage: the frames asked for, on the path of the model whose stress is reported
    (linear: u scaled, exact; neo-Hookean: its load path by Newton), fixed nodes moving in
    proportion (``frames.compute_frames``)."""
    request = frames_.FrameRequest(options.frames, tuple(options.frame_volumes_ml))
    model = "neo-hookean" if options.material == "neo-hookean" else "linear"
    return frames_.compute_frames(mesh, u, request, model, element_E, options.poisson_ratio, boundary.fixed_nodes,
                                  options.solver, progress)


def moved_mask_surface_error(ee_mask: np.ndarray, ee_geometry: ImageGeometry, grid_u: np.ndarray,
                             reference_geometry: ImageGeometry, ei_points: np.ndarray, ei_triangles: np.ndarray,
                             ee_view: fov.FieldOfView, ei_view: fov.FieldOfView, height_mm: float,
                             size_mm: float) -> dict:
    """The surface error of the EE mask's own surface moved by the output displacement volume
    grid_u (k, j, i, 3) float32 LPS mm on ``reference_geometry``, against the EI mask's surface
    (ei_points (p, 3) LPS mm, ei_triangles (t, 3)): what a user who warps the EE segmentation with
    displacement.nii.gz gets. ``surface_error`` measures the mesh's boundary nodes, which smooth
    over what is narrower than about a mesh size (a notch, the tip of a recess); this measures the
    mask, so the two differ by what the mesh cannot hold. The EE surface is ``surfaces.mask_surface``
    of ee_mask (k, j, i) bool on ee_geometry (the pipeline's cleaned mask on its working grid, so
    what is finer than that grid is gone here too) with triangles of size_mm (the EI surface's);
    the cut by a field of view is left out as for the mesh (``field_of_view.real_surface``, the
    views ee_view and ei_view); percentages of height_mm. Returns the keys of
    ``distance.surface_errors`` without the per-node distances."""
    ee_points, ee_triangles = surfaces.mask_surface(ee_mask, ee_geometry, size_mm=size_mm)
    moved = ee_points + resample.sample_field(grid_u, reference_geometry, ee_points, outside="nearest")
    kept_nodes, kept_vertices = fov.real_surface(ee_points, moved, ei_points, ee_view, ei_view)
    errors = distance.surface_errors(moved, ei_points, ei_triangles, pred_triangles=ee_triangles,
                                     characteristic_length_mm=height_mm, pred_kept=kept_nodes,
                                     true_kept=kept_vertices)
    errors.pop("per_node_mm")
    return errors


def _gridded(mesh: TetMesh, u: np.ndarray, element_strain: dict, element_stress: dict,
             reference_geometry: ImageGeometry, strain_volumes: str = "nodal", located: tuple | None = None):
    """Resampling stage, on the mesh: (voxels inside the mesh (k, j, i) bool, {"displacement":
    (k, j, i, 3) float32 LPS mm, 0 outside the mesh} on the reference grid, the strain and
    ``GRID_STRESS`` volumes built when used, as ``strain_volumes`` (one of ``STRAIN_VOLUMES``)
    says). located: the grid's voxels in the mesh (``resample.locate_inside``) when already found."""
    # float32 on the grid (what the files hold): a clinical CT grid has ~10^8 voxels; the strain
    # volumes stay compact (resample.GriddedCellFields) and are built one at a time when used
    inside, point_grid, grid_strain = resample.mesh_to_grid(
        mesh, reference_geometry, {"displacement": u},
        {**element_strain, **{name: element_stress[name] for name in GRID_STRESS}}, cell_dtype=np.float32,
        point_dtype=np.float32, recover_cell_fields=strain_volumes == "nodal", located=located)
    if not inside.any():
        raise InputError("the reference grid does not overlap the EE lung: give a --ct image that covers "
                         "the EE mask")
    return inside, point_grid, grid_strain


def _filled_displacement(point_grid: dict, inside: np.ndarray, reference_geometry: ImageGeometry) -> np.ndarray:
    """Resampling stage, beyond the mesh: the gridded displacement (k, j, i, 3) float32 LPS mm with
    every outside voxel given the nearest inside value within ``FILL_MARGIN_MM`` of the lung's box
    and edge values beyond (a CT field of view is mostly not lung; the exact transform there would
    cost seconds and GB)."""
    return resample.fill_outside_nearest(point_grid.pop("displacement"), inside, reference_geometry,
                                         box_margin=int(np.ceil(FILL_MARGIN_MM / min(reference_geometry.spacing))))


def _summary(options: RegistrationOptions, lungs: _Lungs, meshed: _Meshed, problem: FitProblem,
             boundary: regions.BoundaryRegions, coarse: FitResult, fine: FitResult, element_strain: dict,
             element_stress: dict, n_inverted: int, material_info: dict, regional: dict, errors: dict,
             grid_strain: resample.GriddedCellFields, timings: dict) -> dict:
    """The JSON-ready summary of one run (the CLI contract; README, *Outputs*)."""
    mesh, E = meshed.mesh, options.youngs_modulus_kpa
    volumes = tet_signed_volumes(mesh.points, mesh.tets)
    return {
        "frame": "LPS",
        "units": {"length": "mm", "stress": "kPa", "strain": "1"},
        "options": {"mesh_size_mm": meshed.size_mm, "E_kPa": E, "nu": options.poisson_ratio, "fine": options.fine,
                    "load_basis": options.load_basis, "solver": problem.solver.method,
                    "solver_backend": problem.solver.backend, "smoothing_mm": meshed.smoothing_mm,
                    "hilum": options.hilum, "fit_hu_offset": options.fit_hu_offset,
                    "regional_E_kPa": regional, "material": options.material, "material_info": material_info,
                    "strain_volumes": options.strain_volumes,
                    "field_spacing_mm": options.field_spacing_mm, "mesher": options.mesher,
                    "surface_mesh_size_mm": meshed.surface_size_mm,
                    "hyperelastic_iterations": options.hyperelastic_iterations,
                    "hyperelastic_far_power": options.hyperelastic_far_power,
                    "landmark_weight": options.landmark_weight, "landmark_radius_mm": options.landmark_radius_mm,
                    "frames": options.frames, "frame_volumes_ml": list(options.frame_volumes_ml)},
        "masks": {"ee_components": lungs.ee_parts, "ei_components": lungs.ei_parts,
                  "ee_volume_mm3": lungs.ee_volume_mm3, "ei_volume_mm3": lungs.ei_volume_mm3,
                  "volume_ratio": lungs.ei_volume_mm3 / lungs.ee_volume_mm3,
                  "ee_inside_ei_fraction": lungs.ee_inside_ei,
                  "working_spacing_mm": {"ee": list(lungs.ee_geometry.spacing), "ei": list(lungs.ei_geometry.spacing)}},
        "mesh": {"nodes": mesh.n_nodes, "tets": mesh.n_tets, **meshed.quality.as_dict(),
                 "inverted_elements": n_inverted, "mesh_inverted_before_fit": meshed.quality.inverted_elements,
                 "predicted_volume_mm3": float(np.sum(element_strain["J"] * volumes))},
        "regions": {**boundary.counts(), "fixed_source": boundary.fixed_source, "notes": list(boundary.notes)},
        "loads": {
            "unit": "kPa (outward normal traction; also in units of E below)",
            "coarse": coarse.magnitudes,
            "coarse_in_units_of_E": {k: v / E for k, v in coarse.magnitudes.items()},
            "coarse_iterations": coarse.iterations,
            "coarse_rms_residual_mm": coarse.rms_residual_mm,
            "fine": fine.magnitudes if fine is not coarse else {},
            "fine_info": fine.info if fine is not coarse else {},
            "fine_rms_residual_mm": fine.rms_residual_mm,
            "hilum_shift_mm": fine.info.get("hilum_shift_mm", coarse.info.get("hilum_shift_mm", {})),
        },
        "surface_error": errors,
        "strain": _grid_statistics(grid_strain),
        "strain_elements": _element_statistics(element_strain, volumes),
        "stress_elements": _element_statistics(element_stress, volumes, fem.STRESS_NAMES),
        "timings_s": timings,
    }
