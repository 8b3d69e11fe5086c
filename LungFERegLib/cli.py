"""The ``lungfereg`` command line: phantom, run, demo, compare, batch.

Exit codes: 0 success, 2 bad input (one line on stderr naming the file and the problem),
1 an unexpected error (with a traceback under --verbose), 130 when interrupted.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

from . import __version__
from .io import InputError

log = logging.getLogger("lungfereg")


class ProgressBar:
    """A text progress bar on stderr (one line per stage when stderr is not a terminal)."""

    def __init__(self, enabled: bool = True):
        self.enabled, self.tty = enabled, sys.stderr.isatty()
        self.last_stage, self.t0 = None, time.perf_counter()

    def __call__(self, fraction: float, message: str) -> None:
        if not self.enabled:
            return
        if self.tty:
            filled = int(30 * fraction)
            sys.stderr.write(f"\r[{'#' * filled}{'.' * (30 - filled)}] {100 * fraction:5.1f}% {message[:60]:<60}")
            if fraction >= 1.0:
                sys.stderr.write("\n")
            sys.stderr.flush()
        else:
            stage = message.split(":")[0]
            if stage != self.last_stage:
                self.last_stage = stage
                sys.stderr.write(f"[{100 * fraction:5.1f}% {time.perf_counter() - self.t0:6.1f} s] {stage}\n")


# --------------------------------------------------------------------------- phantom

def cmd_phantom(args: argparse.Namespace) -> int:
    from . import phantom

    case = phantom.make_phantom(seed=args.seed, spacing=tuple(args.spacing) if args.spacing else None,
                                direction=args.direction)
    files = phantom.write_phantom(case, args.outdir, overwrite=args.overwrite)
    print(f"phantom (seed {args.seed}, {args.direction} grid) written to {args.outdir}: {len(files)} files")
    return 0


# --------------------------------------------------------------------------- run

def _options_from(args: argparse.Namespace):
    from .pipeline import RegistrationOptions

    return RegistrationOptions(mesh_size_mm=args.mesh_size, youngs_modulus_kpa=args.E, poisson_ratio=args.nu,
                               fine=args.fine, solver=args.solver, load_basis=args.load_basis,
                               allow_inverted=args.allow_inverted, hilum=args.hilum,
                               fit_hu_offset=args.fit_hu_offset,
                               regional_moduli_kpa=tuple(getattr(args, "regional_E", None) or ()),
                               field_spacing_mm=args.field_spacing, material=args.material,
                               mesher=args.mesher, surface_mesh_size_mm=args.surface_mesh_size,
                               hyperelastic_iterations=args.hyperelastic_iterations,
                               hyperelastic_far_power=args.hyperelastic_far_power).validated()


def run_case(ee: Path, ei: Path, out: Path, options, ct: Path | None = None, fixed: Path | None = None,
             diaphragm: Path | None = None, ee_label: int | None = None, ei_label: int | None = None,
             fixed_label: int | None = None, overwrite: bool = False, progress=None, figure_extras=None,
             ct_ei: Path | None = None, export_suffixes: tuple[str, ...] = (), stiffness_map: Path | None = None):
    """Read the inputs, run the pipeline, write the output folder atomically. Returns the result.
    stiffness_map: integer label image (any grid in the EE scan's frame) whose labels
    ``options.regional_moduli_kpa`` gives Young's moduli."""
    from . import io, outputs, pipeline

    if options.fine == "image" and (ct is None or ct_ei is None):
        raise InputError("--fine image needs the EE CT (--ct) and the EI CT (--ct-ei)")
    from .mesh_io import export_format

    for suffix in export_suffixes:
        export_format(suffix)
    use_images = options.fine == "image" or (options.fine == "auto" and ct is not None and ct_ei is not None)
    tmp = io.prepare_output_folder(out, overwrite, [ee, ei, ct, fixed, diaphragm, ct_ei, stiffness_map])
    heartbeat = io.owner_heartbeat(tmp)

    def report(fraction: float, message: str) -> None:
        heartbeat()
        if progress is not None:
            progress(fraction, message)

    try:
        ee_mask, ee_geometry = io.read_mask(ee, ee_label)
        ei_mask, ei_geometry = io.read_mask(ei, ei_label)
        fixed_mask = fixed_geometry = diaphragm_mask = diaphragm_geometry = None
        images = {}
        if fixed is not None:
            fixed_mask, fixed_geometry = io.read_mask(fixed, fixed_label)
        if diaphragm is not None:
            diaphragm_mask, diaphragm_geometry = io.read_mask(diaphragm)
        reference = io.geometry_of_file(ct) if ct is not None else ee_geometry
        if stiffness_map is not None:
            images["stiffness_labels"], images["stiffness_geometry"] = io.read_label_image(stiffness_map)
        if use_images:
            images["ee_ct"], _ = io.read_image(ct)
            images["ei_ct"], images["ei_ct_geometry"] = io.read_image(ct_ei)
        result = pipeline.register(ee_mask, ee_geometry, ei_mask, ei_geometry, options,
                                   fixed_mask=fixed_mask, fixed_geometry=fixed_geometry,
                                   reference_geometry=reference, progress=report,
                                   diaphragm_mask=diaphragm_mask, diaphragm_geometry=diaphragm_geometry, **images)
        result.summary["inputs"] = {name: str(path) if path else None for name, path in
                                    (("ee", ee), ("ei", ei), ("ct", ct), ("ct_ei", ct_ei), ("fixed", fixed),
                                     ("diaphragm", diaphragm), ("stiffness_map", stiffness_map))}
        outputs.write_run_outputs(result, tmp, figure_extras=figure_extras(result) if figure_extras else None,
                                  export_suffixes=export_suffixes)
        io.commit_output_folder(tmp, out)
        return result
    finally:
        if tmp.exists():
            import shutil

            shutil.rmtree(tmp, ignore_errors=True)


def print_summary(summary: dict) -> None:
    mesh, err, t = summary["mesh"], summary["surface_error"], summary["timings_s"]
    print(f"mesh: {mesh['nodes']} nodes, {mesh['tets']} tets, min dihedral {mesh['min_dihedral_deg']:.1f} deg, "
          f"{mesh['inverted_elements']} inverted after the fit")
    print(f"surface error: Hausdorff {err['hausdorff_mm']:.2f} mm ({err['hausdorff_percent']:.2f} % of "
          f"{err['characteristic_length_mm']:.1f} mm), HD95 {err['hd95_mm']:.2f} mm, mean {err['mean_mm']:.2f} mm")
    s = summary["strain"]
    print("strain mean±sd: " + ", ".join(f"{c} {s[c]['mean']:+.3f}±{s[c]['std']:.3f}" for c in ("xx", "yy", "zz", "J")))
    fine = summary.get("loads", {}).get("fine_info", {})
    if "stopped" in fine:  # the hyperelastic step: how long it ran and which state it kept
        print(f"hyperelastic fit: {len(fine['line_search_steps'])} Newton steps ({fine['stopped']}), the state after "
              f"{fine['returned_iteration']} kept")
    regional = summary["options"].get("regional_E_kPa") or {}
    if regional:
        print("regional E: " + ", ".join(f"label {label} {r['E_kPa']:g} kPa ({r['tets']} tets, "
                                          f"{100 * r['volume_fraction']:.0f} % of the volume)"
                                          for label, r in regional.items()))
    print("timings (s): " + ", ".join(f"{k} {v:.1f}" for k, v in t.items()))


def cmd_run(args: argparse.Namespace) -> int:
    options = _options_from(args)
    result = run_case(args.ee, args.ei, args.out, options, ct=args.ct, ct_ei=args.ct_ei, fixed=args.fixed,
                      diaphragm=args.diaphragm, ee_label=args.ee_label, ei_label=args.ei_label,
                      fixed_label=args.fixed_label, overwrite=args.overwrite, progress=ProgressBar(not args.quiet),
                      export_suffixes=tuple(args.export_mesh), stiffness_map=args.stiffness_map)
    print_summary(result.summary)
    print(f"results written to {args.out}")
    return 0


# --------------------------------------------------------------------------- demo

def cmd_demo(args: argparse.Namespace) -> int:

    from . import accuracy, phantom

    out = Path(args.out)
    marker = out / ".lungfereg-demo"
    if out.exists() and any(out.iterdir()) and not marker.exists():
        raise InputError(f"{out}: exists, is not empty and is not a demo folder; choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    marker.touch()
    print(f"1/3 making the synthetic phantom (seed {args.seed}) in {out / 'phantom'}")
    case = phantom.make_phantom(seed=args.seed)
    phantom.write_phantom(case, out / "phantom", overwrite=True)
    truth = {**case.truth_strain}

    def extras(result):
        mask = result.grid_lung_mask & case.ee_mask
        return {"truth_strain": truth, "mask": mask, "accuracy": accuracy.strain_accuracy(result.grid_strain, truth, mask)}

    print(f"2/3 lungfereg run --fine {args.fine} (results in {out / 'results'})")
    options = _options_from(args)
    p = out / "phantom"
    result = run_case(p / "ee_mask.nii.gz", p / "ei_mask.nii.gz", out / "results", options,
                      ct=p / "ee_ct.nii.gz", ct_ei=p / "ei_ct.nii.gz", fixed=p / "fixed_mask.nii.gz", overwrite=True,
                      progress=ProgressBar(not args.quiet), figure_extras=extras)
    print("3/3 recovered vs true strain inside the EE lung")
    mask = result.grid_lung_mask & case.ee_mask
    acc = accuracy.strain_accuracy(result.grid_strain, truth, mask)
    disp = accuracy.displacement_accuracy(result.grid_displacement, case.truth_displacement, mask)
    print(accuracy.format_accuracy_table(acc))
    print(f"displacement error: RMS {disp['rms_mm']:.2f} mm, 95th percentile {disp['p95_mm']:.2f} mm")
    print_summary(result.summary)
    (out / "results" / "accuracy_vs_truth.json").write_text(json.dumps({"strain": acc, "displacement": disp}, indent=2))
    print(f"report: {out / 'results' / 'report.png'}")
    return 0


# --------------------------------------------------------------------------- parser

#: ``lungfereg run --help``'s closing advice (the README's *Choosing a fit*, measured there).
RUN_EPILOG = """choosing a fit:
  both CTs given (--ct EE_CT --ct-ei EI_CT): the image step reads the tissue's motion from them
  masks only, a first look: the defaults (about 30 s for a human lung)
  masks only, the closest surface (needs pip install gmsh; minutes):
    --mesher gmsh --surface-mesh-size 2.3 --fine hyperelastic --hyperelastic-far-power 4
  airways not at the same place in both scans (pre-aligned per phase, a patient who moved):
    add --hilum translate, or --hilum deform with --fine hyperelastic
  From masks alone the surface is matched; how the tissue slides along it is the model's estimate."""


def _add_run_options(p: argparse.ArgumentParser) -> None:
    from .meshing import MESHERS
    from .pipeline import FINE_METHODS, HILUM_MODES, MATERIALS

    p.add_argument("--mesh-size", type=float, default=None, metavar="MM",
                   help="target tetrahedron edge length in mm (default: chosen from the lung volume, ~60k tets)")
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
                   help="fine step after the coarse load fit: image (needs --ct and --ct-ei), pressure-field, "
                        "springs, hyperelastic (two-way springs on the neo-Hookean model: the closest surface "
                        "fit, never inverts an element, slower), displacement (the paper's) or none; default "
                        "auto = image when both CTs are given, else pressure-field")
    p.add_argument("--material", choices=MATERIALS, default="linear",
                   help="linear (default): the fit's linear-elastic solution and stress; neo-hookean: keep the "
                        "fitted surface, re-solve the interior with a compressible neo-Hookean model (large "
                        "strain) and report its Cauchy stress (slower: Newton iterations)")
    p.add_argument("--field-spacing", type=float, default=None, metavar="MM",
                   help="pressure-field step: spacing of its traction basis in mm (default: 2.5 mesh sizes or "
                        "12 %% of the lung height, the larger); finer fits the surface closer, slower")
    p.add_argument("--hyperelastic-iterations", type=int, default=None, metavar="N",
                   help="hyperelastic step: most Newton iterations, the first four with forward springs only "
                        "(default 40); it stops earlier once its energy settles and keeps its least-energy "
                        "state. Each costs about one linear solve")
    p.add_argument("--hyperelastic-far-power", type=float, default=0.0, metavar="P",
                   help="hyperelastic step: EI surface points farther than one boundary edge (mm) from the "
                        "predicted surface pull (distance / edge)^P times harder, so the fit chases its worst "
                        "points, the Hausdorff distance (default 0: all alike; 4 on the real scans, see README)")
    p.add_argument("--solver", choices=("auto", "direct", "amg"), default="auto",
                   help="linear solver: sparse direct, AMG-preconditioned CG, or auto by size")
    p.add_argument("--load-basis", choices=("regional", "paper"), default="regional",
                   help="coarse load patterns: per-lung regional pressures (default) or the paper's two")
    p.add_argument("--hilum", choices=HILUM_MODES, default="fixed",
                   help="fixed: the airway/hilum region does not move (default); translate: each lung may "
                        "also shift rigidly, fitted with the loads (scans whose airways are not at the same "
                        "place, e.g. pre-aligned per phase); deform: as translate, then the hyperelastic step "
                        "lets the hilum follow the EI surface too (needs --fine hyperelastic)")
    p.add_argument("--fit-hu-offset", action="store_true",
                   help="image step: also fit one HU offset of the EI CT against the EE CT, for scans from "
                        "different scanners or protocols (mass preservation reads absolute HU; the summary "
                        "reports the offset the fit would take either way)")
    p.add_argument("--allow-inverted", action="store_true",
                   help="keep a result with inverted elements instead of failing")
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
    p.add_argument("--regional-E", nargs="+", type=label_modulus, default=None, metavar="LABEL=KPA",
                   help="Young's modulus (kPa) of these labels of the stiffness map, e.g. 1=0.5 (emphysema "
                        "softer); other labels keep --E, and each tet takes the volume mean over the voxels it covers")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="lungfereg", description="Lung deformation and strain from an "
                                     "end-expiration and an end-inspiration lung mask by finite-element fitting.")
    parser.add_argument("--version", action="version", version=f"lungfereg {__version__}")
    parser.add_argument("--verbose", action="store_true", help="log details and show tracebacks")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("phantom", help="write a synthetic EE/EI case with known truth")
    p.add_argument("outdir", type=Path, help="output folder (must not exist or be empty)")
    p.add_argument("--seed", type=int, default=0, help="random seed of shape, motion and texture (default 0)")
    p.add_argument("--spacing", type=float, nargs=3, metavar=("SX", "SY", "SZ"), default=None,
                   help="voxel spacing in mm along i, j, k (default: the phantom's isotropic default)")
    p.add_argument("--direction", choices=("ras", "lps", "oblique"), default="lps",
                   help="grid direction: identity (lps), diag(-1,-1,1) (ras) or a rotated grid")
    p.add_argument("--overwrite", action="store_true", help="replace a non-empty output folder")
    p.set_defaults(func=cmd_phantom)

    p = sub.add_parser("run", help="fit the FE model to one EE/EI pair", epilog=RUN_EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ee", type=Path, required=True, help="end-expiration lung mask (NIfTI/NRRD/MHA)")
    p.add_argument("--ei", type=Path, required=True, help="end-inspiration lung mask (any grid)")
    p.add_argument("--out", type=Path, required=True, help="output folder (written atomically)")
    p.add_argument("--ct", type=Path, default=None,
                   help="EE CT or any reference image: the outputs use its grid (default: EE mask grid)")
    p.add_argument("--ct-ei", type=Path, default=None, help="EI CT (HU), needed by --fine image")
    p.add_argument("--fixed", type=Path, default=None,
                   help="mask of the airway/hilum region held fixed (default: automatic hilum per lung)")
    p.add_argument("--diaphragm", type=Path, default=None, help="mask marking the diaphragm contact (override)")
    p.add_argument("--ee-label", type=int, default=None, help="label value of the lung in --ee (default: all non-zero)")
    p.add_argument("--ei-label", type=int, default=None, help="label value of the lung in --ei (default: all non-zero)")
    p.add_argument("--fixed-label", type=int, default=None, help="label value in --fixed (default: all non-zero)")
    p.add_argument("--overwrite", action="store_true", help="replace a non-empty output folder")
    p.add_argument("--export-mesh", nargs="+", default=[], metavar="SUFFIX",
                   help="also write mesh_ee in these meshio formats, e.g. .inp (Abaqus) .msh (gmsh) .xdmf")
    p.add_argument("--stiffness-map", type=Path, default=None, metavar="LABELS",
                   help="integer label image in the EE scan's frame (any grid) for --regional-E")
    _add_run_options(p)
    add_regional_stiffness_option(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("demo", help="phantom -> run -> recovered vs true strain")
    p.add_argument("--out", type=Path, default=Path("demo_output"), help="demo folder (default demo_output)")
    p.add_argument("--seed", type=int, default=0, help="phantom seed (default 0)")
    _add_run_options(p)
    p.set_defaults(func=cmd_demo)

    from . import batch, compare

    p = sub.add_parser("compare", help="compare FE strain with strain from registration fields")
    compare.add_compare_arguments(p)
    p.set_defaults(func=compare.compare_command)

    p = sub.add_parser("batch", help="run many cases from a CSV manifest, one failure does not stop the rest")
    batch.add_batch_arguments(p)
    p.set_defaults(func=batch.batch_command)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return args.func(args)
    except InputError as exc:
        print(f"lungfereg {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("lungfereg: interrupted; no output folder was written", file=sys.stderr)
        return 130
    except Exception as exc:  # not the user's input: one line, the traceback under --verbose
        if args.verbose:
            raise
        print(f"lungfereg {args.command}: error: {type(exc).__name__}: {exc} (no output folder was written; "
              "--verbose shows the traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
