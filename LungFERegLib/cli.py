"""The ``lungfereg`` command line: phantom, run, demo, compare, batch.

Exit codes: 0 success, 2 bad input (one line on stderr naming the file and the problem),
1 an unexpected error (with a traceback under --verbose), 130 when interrupted.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from . import __version__, runner
from .arguments import (
    RUN_EPILOG,
    add_regional_stiffness_option,
    add_run_options,
    options_from_args,
)
from .field_of_view import cut_description
from .io import InputError
from .runner import CaseInputs, ProgressBar

__all__ = ["main", "build_parser", "ProgressBar", "run_case", "print_summary"]

log = logging.getLogger("lungfereg")


# --------------------------------------------------------------------------- phantom

def cmd_phantom(args: argparse.Namespace) -> int:
    from . import phantom

    case = phantom.make_phantom(seed=args.seed, spacing=tuple(args.spacing) if args.spacing else None,
                                direction=args.direction, phases=tuple(args.phases or ()))
    files = phantom.write_phantom(case, args.outdir, overwrite=args.overwrite)
    print(f"phantom (seed {args.seed}, {args.direction} grid) written to {args.outdir}: {len(files)} files")
    return 0


# --------------------------------------------------------------------------- run

def run_case(ee: Path, ei: Path, out: Path, options, ct: Path | None = None, fixed: Path | None = None,
             diaphragm: Path | None = None, ee_label: int | None = None, ei_label: int | None = None,
             fixed_label: int | None = None, overwrite: bool = False, progress=None, figure_extras=None,
             ct_ei: Path | None = None, export_suffixes: tuple[str, ...] = (), stiffness_map: Path | None = None):
    """Deprecated: ``runner.run_case(runner.CaseInputs(ee, ei, ...), out, options, ...)``, which
    this calls."""
    import warnings

    warnings.warn("LungFERegLib.cli.run_case moved to LungFERegLib.runner.run_case, which takes the input files "
                  "as one runner.CaseInputs", DeprecationWarning, stacklevel=2)
    inputs = CaseInputs(ee, ei, ct=ct, ct_ei=ct_ei, fixed=fixed, diaphragm=diaphragm, stiffness_map=stiffness_map,
                        ee_label=ee_label, ei_label=ei_label, fixed_label=fixed_label)
    return runner.run_case(inputs, out, options, overwrite=overwrite, progress=progress, figure_extras=figure_extras,
                           export_suffixes=export_suffixes)


def print_summary(summary: dict) -> None:
    mesh, err, t = summary["mesh"], summary["surface_error"], summary["timings_s"]
    print(f"mesh: {mesh['nodes']} nodes, {mesh['tets']} tets, min dihedral {mesh['min_dihedral_deg']:.1f} deg, "
          f"{mesh['inverted_elements']} inverted after the fit")
    cut = cut_description(summary)
    print(f"surface error{' (real surface)' if cut else ''}: Hausdorff {err['hausdorff_mm']:.2f} mm "
          f"({err['hausdorff_percent']:.2f} % of {err['characteristic_length_mm']:.1f} mm), "
          f"HD95 {err['hd95_mm']:.2f} mm, mean {err['mean_mm']:.2f} mm")
    if cut:  # a lung touches its grid's border: the headline leaves the cut out, here is the whole
        whole = err["whole_surface"]
        print(f"field of view: cut ({cut}); whole surface "
              f"with the cut: Hausdorff {whole['hausdorff_mm']:.2f} mm ({whole['hausdorff_percent']:.2f} %), "
              f"mean {whole['mean_mm']:.2f} mm")
    moved = summary.get("mask_surface_error")
    if moved:  # the mesh smooths over what is narrower than a mesh size; the mask moved by the volume does not
        print(f"EE mask moved by the displacement volume{' (real surface)' if cut else ''}: Hausdorff "
              f"{moved['hausdorff_mm']:.2f} mm ({moved['hausdorff_percent']:.2f} %), HD95 {moved['hd95_mm']:.2f} mm, "
              f"mean {moved['mean_mm']:.2f} mm")
    s = summary["strain"]
    print("strain mean±sd: " + ", ".join(f"{c} {s[c]['mean']:+.3f}±{s[c]['std']:.3f}" for c in ("xx", "yy", "zz", "J")))
    fine = summary.get("loads", {}).get("fine_info", {})
    if "stopped" in fine:  # the hyperelastic step: how long it ran and which state it kept
        print(f"hyperelastic fit: {len(fine['line_search_steps'])} Newton steps ({fine['stopped']}), the state after "
              f"{fine['returned_iteration']} kept")
    landmarks = summary.get("landmarks")
    if landmarks:
        before, after = landmarks["residual_before_mm"], landmarks["residual_after_mm"]
        print(f"landmarks: {landmarks['used']} used, {landmarks['skipped']} outside the EE mesh skipped; residual "
              f"mean {before.get('mean', float('nan')):.2f} -> {after.get('mean', float('nan')):.2f} mm, max "
              f"{before.get('max', float('nan')):.2f} -> {after.get('max', float('nan')):.2f} mm")
    regional = summary["options"].get("regional_E_kPa") or {}
    if regional:
        print("regional E: " + ", ".join(f"label {label} {r['E_kPa']:g} kPa ({r['tets']} tets, "
                                          f"{100 * r['volume_fraction']:.0f} % of the volume)"
                                          for label, r in regional.items()))
    print("timings (s): " + ", ".join(f"{k} {v:.1f}" for k, v in t.items()))


def cmd_run(args: argparse.Namespace) -> int:
    options = options_from_args(args)
    inputs = CaseInputs(args.ee, args.ei, ct=args.ct, ct_ei=args.ct_ei, fixed=args.fixed, diaphragm=args.diaphragm,
                        stiffness_map=args.stiffness_map, ee_label=args.ee_label, ei_label=args.ei_label,
                        fixed_label=args.fixed_label, landmarks_ee=args.landmarks_ee, landmarks_ei=args.landmarks_ei,
                        landmarks_frame=args.landmarks_frame)
    result = runner.run_case(inputs, args.out, options, overwrite=args.overwrite, progress=ProgressBar(not args.quiet),
                             export_suffixes=tuple(args.export_mesh))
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
    options = options_from_args(args)
    p = out / "phantom"
    inputs = CaseInputs(p / "ee_mask.nii.gz", p / "ei_mask.nii.gz", ct=p / "ee_ct.nii.gz", ct_ei=p / "ei_ct.nii.gz",
                        fixed=p / "fixed_mask.nii.gz")
    result = runner.run_case(inputs, out / "results", options, overwrite=True, progress=ProgressBar(not args.quiet),
                             figure_extras=extras)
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
    p.add_argument("--phases", type=float, nargs="+", default=None, metavar="F",
                   help="also write intermediate states at these volume fractions in (0, 1] (phase_NN/: mask, CT "
                        "and truth), on a breathing path that is not a scaling of the EE -> EI map")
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
                   help="mask of the airway/hilum region, held, shifted or released as --hilum says "
                        "(default: automatic hilum per lung)")
    p.add_argument("--diaphragm", type=Path, default=None, help="mask marking the diaphragm contact (override)")
    p.add_argument("--ee-label", type=int, default=None, help="label value of the lung in --ee (default: all non-zero)")
    p.add_argument("--ei-label", type=int, default=None, help="label value of the lung in --ei (default: all non-zero)")
    p.add_argument("--fixed-label", type=int, default=None, help="label value in --fixed (default: all non-zero)")
    p.add_argument("--overwrite", action="store_true", help="replace a non-empty output folder")
    p.add_argument("--export-mesh", nargs="+", default=[], metavar="SUFFIX",
                   help="also write mesh_ee in these meshio formats, e.g. .inp (Abaqus) .msh (gmsh) .xdmf")
    p.add_argument("--stiffness-map", type=Path, default=None, metavar="LABELS",
                   help="integer label image in the EE scan's frame (any grid) for --regional-E")
    p.add_argument("--landmarks-ee", type=Path, default=None, metavar="POINTS",
                   help="EE landmarks (CSV x,y,z[,label][,weight], Slicer .mrk.json or .fcsv), matched row by row "
                        "with --landmarks-ei; each pulls the fit toward its EI partner")
    p.add_argument("--landmarks-ei", type=Path, default=None, metavar="POINTS", help="the EI positions of the landmarks")
    add_run_options(p)
    add_regional_stiffness_option(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("demo", help="phantom -> run -> recovered vs true strain")
    p.add_argument("--out", type=Path, default=Path("demo_output"), help="demo folder (default demo_output)")
    p.add_argument("--seed", type=int, default=0, help="phantom seed (default 0)")
    add_run_options(p)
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
