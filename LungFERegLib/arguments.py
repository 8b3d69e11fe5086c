"""The command-line options that ``lungfereg run``, ``demo`` and ``batch`` share, and the
``RegistrationOptions`` they make. Lengths mm, moduli kPa.
"""

from __future__ import annotations

import argparse

from .io import InputError
from .landmarks import DEFAULT_LANDMARK_WEIGHT, LANDMARK_FRAMES, LANDMARK_RADIUS_FRACTION


def options_from_args(args: argparse.Namespace):
    """The validated ``pipeline.RegistrationOptions`` of parsed run options."""
    from .pipeline import RegistrationOptions

    return RegistrationOptions(mesh_size_mm=args.mesh_size, youngs_modulus_kpa=args.E, poisson_ratio=args.nu,
                               fine=args.fine, solver=args.solver, load_basis=args.load_basis,
                               allow_inverted=args.allow_inverted, hilum=args.hilum,
                               fit_hu_offset=args.fit_hu_offset,
                               regional_moduli_kpa=tuple(getattr(args, "regional_E", None) or ()),
                               field_spacing_mm=args.field_spacing, material=args.material,
                               strain_volumes=args.strain_volumes,
                               mesher=args.mesher, surface_mesh_size_mm=args.surface_mesh_size,
                               hyperelastic_iterations=args.hyperelastic_iterations,
                               hyperelastic_far_power=args.hyperelastic_far_power,
                               landmark_weight=args.landmark_weight,
                               landmark_radius_mm=args.landmark_radius,
                               frames=getattr(args, "frames", None) or 0,
                               frame_volumes_ml=tuple(getattr(args, "frame_volumes", None) or ())).validated()


#: ``lungfereg run --help``'s closing advice (the README's *Choosing a fit*, measured there).
RUN_EPILOG = """choosing a fit:
  both CTs given (--ct EE_CT --ct-ei EI_CT): the image step reads the tissue's motion from them
  masks only: the defaults (distance-hyperelastic, under a minute for a human lung);
    the fastest: --fine pressure-field; a closer surface (needs pip install gmsh): add --mesher gmsh
  masks only, the closest surface (needs pip install gmsh; minutes):
    --mesher gmsh --surface-mesh-size 2.3 --fine hyperelastic --hyperelastic-far-power 4
  airways not at the same place in both scans (pre-aligned per phase, a patient who moved):
    nothing with both CTs or the masks-only default (they release the hilum); with the other
    masks-only steps add --hilum translate, or --hilum deform with --fine hyperelastic
  From masks alone the surface is matched; how the tissue slides along it is the model's estimate."""


def add_run_options(p: argparse.ArgumentParser) -> None:
    """Add the fit options (``--mesh-size`` ... ``--quiet``) of run, demo and batch."""
    from .meshing import MESHERS
    from .pipeline import FINE_METHODS, HILUM_MODES, MATERIALS, STRAIN_VOLUMES

    p.add_argument("--mesh-size", type=float, default=None, metavar="MM",
                   help="target tetrahedron edge length in mm (default: chosen from the lung volume, ~60k tets; ~110k for the image step)")
    p.add_argument("--mesher", choices=MESHERS, default="stuffing",
                   help="stuffing (default): isosurface stuffing on a uniform lattice of --mesh-size; gmsh: a "
                        "graded mesh, --surface-mesh-size at the boundary growing to --mesh-size inside, which "
                        "holds thin parts of the lung (needs the optional gmsh package, GPL: pip install gmsh)")
    p.add_argument("--surface-mesh-size", type=float, default=None, metavar="MM",
                   help="with --mesher gmsh: boundary triangle size in mm (default: a third of --mesh-size)")
    p.add_argument("--E", type=float, default=1.0, metavar="KPA",
                   help="Young's modulus in kPa (default 1.0; fitted loads scale with it, displacements do not)")
    p.add_argument("--nu", type=float, default=0.3, metavar="NU",
                   help="Poisson's ratio, < 0.5 (default 0.3: compressible parenchyma)")
    p.add_argument("--fine", choices=FINE_METHODS, default="auto",
                   help="fine step after the coarse load fit: image (needs --ct and --ct-ei), distance (the "
                        "image step on the masks' signed distances: masks only, the closest interior of the "
                        "masks-only steps), distance-hyperelastic (the distance step, then hyperelastic from it: "
                        "its interior and the closest surface), pressure-field, springs, hyperelastic (two-way springs on the "
                        "neo-Hookean model: the closest surface fit, never inverts an element, slower), "
                        "displacement (the paper's) or none; default auto = image when both CTs are given, else "
                        "hyperelastic with landmarks, else distance-hyperelastic (pressure-field: the fastest)")
    p.add_argument("--material", choices=MATERIALS, default="linear",
                   help="linear (default): the fit's linear-elastic solution and stress; neo-hookean: keep the "
                        "fitted surface, re-solve the interior with a compressible neo-Hookean model (large "
                        "strain) and report its Cauchy stress (slower: Newton iterations)")
    p.add_argument("--strain-volumes", choices=STRAIN_VOLUMES, default="nodal",
                   help="strain, J and stress volumes on the CT grid: nodal (default): each tet's value averaged "
                        "at its nodes (volume weighted) and interpolated linearly, a smooth field; element: each "
                        "voxel takes its tet's constant value. The mesh files keep the per-tet values either way")
    p.add_argument("--field-spacing", type=float, default=None, metavar="MM",
                   help="pressure-field step: spacing of its traction basis in mm (default: 2.5 mesh sizes or "
                        "12 %% of the lung height, the larger); finer fits the surface closer, slower")
    p.add_argument("--hyperelastic-iterations", type=int, default=None, metavar="N",
                   help="hyperelastic step: most Newton iterations, the first four with forward springs only "
                        "(one after the distance step; default 40); it stops earlier once its energy settles "
                        "and keeps its least-energy state. Each costs about one linear solve")
    p.add_argument("--hyperelastic-far-power", type=float, default=None, metavar="P",
                   help="hyperelastic step: EI surface points farther than one boundary edge (mm) from the "
                        "predicted surface pull (distance / edge)^P times harder, so the fit chases its worst "
                        "points, the Hausdorff distance (default 4; 0: all alike)")
    p.add_argument("--solver", choices=("auto", "direct", "amg"), default="auto",
                   help="linear solver: sparse direct, AMG-preconditioned CG, or auto by size")
    p.add_argument("--load-basis", choices=("regional", "paper"), default="regional",
                   help="coarse load patterns: per-lung regional pressures (default) or the paper's two")
    p.add_argument("--hilum", choices=HILUM_MODES, default="auto",
                   help="fixed: the airway/hilum region does not move; translate: each lung may also shift "
                        "rigidly, fitted with the loads and by the image step (scans whose airways are not at "
                        "the same place, e.g. pre-aligned per phase or a patient who moved); deform: as "
                        "translate, then the fine step lets the hilum move too: with the EI surface in the hyperelastic "
                        "step, with the CTs in the image step (needs --fine hyperelastic or image); auto "
                        "(default): deform with the image step (both CTs) and with distance-hyperelastic (the "
                        "masks-only default), else fixed")
    p.add_argument("--fit-hu-offset", action=argparse.BooleanOptionalAction, default=True,
                   help="image step: also fit one HU offset of the EI CT against the EE CT (default on), for "
                        "scans from different scanners or protocols: mass preservation reads absolute HU, so an "
                        "offset would pass for volume change. --no-fit-hu-offset holds the CTs' own HU (the "
                        "summary reports the offset the fit would take either way)")
    p.add_argument("--landmark-weight", type=float, default=DEFAULT_LANDMARK_WEIGHT, metavar="W",
                   help="matched landmarks (--landmarks-ee/--landmarks-ei, or the manifest's columns): each pulls "
                        "with a spring of W times E times the mesh size (a boundary node's surface spring is about "
                        f"1; default {DEFAULT_LANDMARK_WEIGHT:g}, chosen on held-out landmark pairs)")
    p.add_argument("--landmark-radius", type=float, default=None, metavar="MM",
                   help="matched landmarks: each moves the tissue around it, Gaussian-weighted with this radius "
                        f"(mm; default {100 * LANDMARK_RADIUS_FRACTION:g} %% of the EE lung's height; 0: the point alone)")
    p.add_argument("--landmarks-frame", choices=LANDMARK_FRAMES, default="lps",
                   help="frame of landmark CSV files (default lps, the library's; ras: Slicer's); .mrk.json and "
                        ".fcsv files say their own")
    p.add_argument("--allow-inverted", action="store_true",
                   help="keep a result with inverted elements instead of failing")
    p.add_argument("--frames", type=int, default=None, metavar="N",
                   help="also write N frames of the model between EE and EI, at lung volume fractions k/N "
                        "(k = 1..N; the last is the main result) into OUT/frames/")
    p.add_argument("--frame-volumes", type=float, nargs="+", default=None, metavar="ML",
                   help="frames at these lung volumes in mL (between the EE and the EI volume; not with --frames)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def label_modulus(text: str) -> tuple[int, float]:
    """Parse one ``--regional-E`` item, LABEL=KPA (e.g. ``2=0.5``)."""
    from .pipeline import parse_regional_moduli

    try:
        parsed = parse_regional_moduli(text)
    except InputError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    if len(parsed) != 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not one LABEL=KPA item (e.g. 2=0.5)")
    return parsed[0]


def add_regional_stiffness_option(p: argparse.ArgumentParser) -> None:
    """Add ``--regional-E LABEL=KPA ...`` (with a stiffness map: ``--stiffness-map`` or the manifest's column)."""
    p.add_argument("--regional-E", nargs="+", type=label_modulus, default=None, metavar="LABEL=KPA",
                   help="Young's modulus (kPa) of these labels of the stiffness map, e.g. 1=0.5 (emphysema "
                        "softer); other labels keep --E, and each tet takes the volume mean over the voxels it covers")
