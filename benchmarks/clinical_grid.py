"""The same lungs on a clinical CT grid: time and peak memory of ``lungfereg run`` versus voxel size.

Masks from a clinical CT sit on its grid: 0.6-0.8 mm voxels, 10^8 of them. The DIR-Lab COPD
masks of ../shared/data are stored at 1.75 x 1.25 x 1.75 mm; this script resamples one case (nearest
neighbour, same frame, so the same lungs) to finer isotropic spacings and runs ``lungfereg run``
(masks only, default mesh size, ``--fine`` as given) on each, one subprocess per run, recording the
wall time, the peak resident memory of that subprocess and the stage timings of its summary.

The image step reads CTs, and a clinical CT's field of view is far larger than the lung: the
phantom's CT pair (``lungfereg phantom``, 67 x 49 x 94 voxels) padded with soft tissue to
``--fov`` voxels is run with ``--ct``/``--ct-ei`` (the image step) the same way.

Usage: ``.venv/bin/python benchmarks/clinical_grid.py [--case 1] [--spacings native,1.0,0.7] [--fine
pressure-field] [--fov 367,349,294] [--work DIR] [--reuse]``. Writes
benchmarks/results/clinical_grid.md and .json.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import shlex
import subprocess
import sys
from pathlib import Path

import SimpleITK as sitk

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
import machine_info  # noqa: E402

STAGES = ("masks", "meshing", "surfaces", "regions", "assembly", "coarse_fit", "fine_fit", "strain",
          "stress", "surface_error", "resampling")


def resampled_mask(source: Path, spacing_mm: float | None, target: Path) -> tuple[int, ...]:
    """Write ``source`` resampled by nearest neighbour to isotropic ``spacing_mm`` (None: a copy)
    on the same origin and direction; returns the new size (i, j, k)."""
    image = sitk.ReadImage(str(source))
    if spacing_mm is not None:
        spacing = (spacing_mm,) * 3
        size = [int(round(n * s / spacing_mm)) for n, s in zip(image.GetSize(), image.GetSpacing())]
        image = sitk.Resample(image, size, sitk.Transform(), sitk.sitkNearestNeighbor, image.GetOrigin(), spacing,
                              image.GetDirection(), 0, sitk.sitkUInt8)
    sitk.WriteImage(image, str(target))
    return tuple(image.GetSize())


def timed_run(command: list[str]) -> tuple[float, float]:
    """(wall s, peak RSS GB) of one subprocess, its own peak (machine_info.timed_subprocess)."""
    return machine_info.timed_subprocess(command)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data",
                        help="folder with copd/ (default ../shared/data from the project root)")
    parser.add_argument("--case", type=int, default=1, help="DIR-Lab COPD case number (1-3)")
    parser.add_argument("--spacings", default="native,1.0,0.7",
                        help="comma-separated isotropic voxel sizes in mm, 'native' for the stored grid; "
                             "run from the coarsest so that each peak memory is its own")
    parser.add_argument("--fine", default="pressure-field", help="--fine of lungfereg run")
    parser.add_argument("--fov", default="367,349,294",
                        help="i,j,k size to pad the phantom CT pair to for the image-step run ('' to skip)")
    parser.add_argument("--work", type=Path, default=Path("/tmp/lungfereg-clinical-grid"), help="working folder")
    parser.add_argument("--reuse", action="store_true", help="reuse resampled masks already in --work")
    parser.add_argument("--report", type=Path, default=REPO / "benchmarks" / "results" / "clinical_grid.md")
    args = parser.parse_args(argv)
    source = args.data / "copd"
    if not source.is_dir():
        print(f"SKIP: {source} not found", flush=True)
        return 0
    args.work.mkdir(parents=True, exist_ok=True)
    lungfereg = str(Path(sys.executable).parent / "lungfereg")
    rows, commands = [], []
    for label in [s.strip() for s in args.spacings.split(",") if s.strip()]:
        spacing = None if label == "native" else float(label)
        masks = {}
        for phase, name in (("exp", "ee"), ("insp", "ei")):
            target = args.work / f"{name}_{label}.nii.gz"
            if not (args.reuse and target.exists()):
                resampled_mask(source / f"case_{args.case:02d}_{phase}_mask.nii.gz", spacing, target)
            masks[name] = target
        size = sitk.ReadImage(str(masks["ee"])).GetSize()
        out = args.work / f"run_{label}"
        command = [lungfereg, "run", "--ee", str(masks["ee"]), "--ei", str(masks["ei"]), "--out", str(out),
                   "--fine", args.fine, "--overwrite", "--quiet"]
        commands.append(shlex.join(command))
        print(f"$ {commands[-1]}", flush=True)
        wall, peak = timed_run(command)
        summary = json.loads((out / "summary.json").read_text())
        rows.append({"spacing": label, "size": list(size), "voxels_millions": size[0] * size[1] * size[2] / 1e6,
                     "wall_s": wall, "peak_gb": peak, "timings_s": summary["timings_s"],
                     "tets": summary["mesh"]["tets"], "working_spacing_mm": summary["masks"]["working_spacing_mm"]["ee"],
                     "hausdorff_percent": summary["surface_error"]["hausdorff_percent"],
                     "J_mean": summary["strain"]["J"]["mean"]})
        print(f"{label}: {size}, {wall:.1f} s, {peak:.2f} GB", flush=True)
    fov_rows = []
    if args.fov:
        fov_rows.append(phantom_fov_run(lungfereg, args, commands))
    write_report(args, rows, commands, fov_rows)
    return 0


def phantom_fov_run(lungfereg: str, args, commands: list[str]) -> dict:
    """The phantom's CT pair padded (40 HU) to the --fov size, run with the image step."""
    ph = args.work / "phantom"
    if not (args.reuse and (ph / "ee_ct.nii.gz").exists()):
        subprocess.run([lungfereg, "phantom", str(ph), "--overwrite"], check=True, capture_output=True)
    target = [int(n) for n in args.fov.split(",")]
    cts = {}
    for name in ("ee_ct", "ei_ct"):
        image = sitk.ReadImage(str(ph / f"{name}.nii.gz"))
        lower = [max(0, (t - n) // 2) for t, n in zip(target, image.GetSize())]
        upper = [max(0, t - n - lo) for t, n, lo in zip(target, image.GetSize(), lower)]
        cts[name] = args.work / f"{name}_fov.nii.gz"
        sitk.WriteImage(sitk.ConstantPad(image, lower, upper, 40.0), str(cts[name]))
    out = args.work / "run_phantom_fov"
    command = [lungfereg, "run", "--ee", str(ph / "ee_mask.nii.gz"), "--ei", str(ph / "ei_mask.nii.gz"),
               "--ct", str(cts["ee_ct"]), "--ct-ei", str(cts["ei_ct"]), "--fixed", str(ph / "fixed_mask.nii.gz"),
               "--out", str(out), "--overwrite", "--quiet"]
    commands.append(shlex.join(command))
    print(f"$ {commands[-1]}", flush=True)
    wall, peak = timed_run(command)
    summary = json.loads((out / "summary.json").read_text())
    size = sitk.ReadImage(str(cts["ee_ct"])).GetSize()
    print(f"phantom in {size}: {wall:.1f} s, {peak:.2f} GB", flush=True)
    return {"size": list(size), "voxels_millions": size[0] * size[1] * size[2] / 1e6, "wall_s": wall,
            "peak_gb": peak, "timings_s": summary["timings_s"], "tets": summary["mesh"]["tets"],
            "crop": summary["loads"]["fine_info"].get("ee_ct_crop_size"),
            "hausdorff_percent": summary["surface_error"]["hausdorff_percent"]}


def write_report(args, rows: list[dict], commands: list[str], fov_rows: list[dict]) -> None:
    m = machine_info.machine()
    lines = [f"# COPD {args.case} masks on finer grids: `lungfereg run` time and memory", "",
             f"Date: {datetime.datetime.now().isoformat(timespec='seconds')}. Machine: {m['platform']}, {m['cpu']}, "
             f"{m['cpu_count']} logical cores, {m['memory_gb']} GB, Python {m['python']}.",
             f"Command: `.venv/bin/python benchmarks/clinical_grid.py --case {args.case} --spacings {args.spacings} "
             f"--fine {args.fine} --fov {args.fov}`. One subprocess per run; peak = its maximum resident memory.", "",
             "| grid (mm) | voxels | M voxels | working grid (mm) | tets | wall s | peak GB | HD % | J mean | "
             + " | ".join(STAGES) + " | total |",
             "|" + "---|" * (10 + len(STAGES))]
    for r in rows:
        t = r["timings_s"]
        lines.append(f"| {r['spacing']} | {' × '.join(map(str, r['size']))} | {r['voxels_millions']:.1f} | "
                     f"{' × '.join(f'{s:.2f}' for s in r['working_spacing_mm'])} | {r['tets']} | {r['wall_s']:.1f} | "
                     f"{r['peak_gb']:.2f} | {r['hausdorff_percent']:.2f} | {r['J_mean']:.3f} | "
                     + " | ".join(f"{t.get(s, 0):.1f}" for s in STAGES) + f" | {t['total']:.1f} |")
    lines += ["", "`wall s` includes Python start-up and writing the output folder (17 strain and 2 stress volumes, the "
              "displacement field and meshes on the input grid), which `total` (the library call) does not."]
    if fov_rows:
        lines += ["", "The phantom's CT pair in a clinical field of view (padded with 40 HU), `--fine image`:", "",
                  "| CT grid | M voxels | EE CT crop read by the fit | tets | wall s | peak GB | HD % | fine_fit | "
                  "resampling | total |", "|---|---|---|---|---|---|---|---|---|---|"]
        for r in fov_rows:
            t = r["timings_s"]
            lines.append(f"| {' × '.join(map(str, r['size']))} | {r['voxels_millions']:.1f} | "
                         f"{' × '.join(map(str, r['crop'] or []))} | {r['tets']} | {r['wall_s']:.1f} | {r['peak_gb']:.2f} | "
                         f"{r['hausdorff_percent']:.2f} | {t['fine_fit']:.1f} | {t['resampling']:.1f} | {t['total']:.1f} |")
    lines += ["", "```", *commands, "```", ""]
    args.report.parent.mkdir(parents=True, exist_ok=True)
    args.report.write_text("\n".join(lines))
    args.report.with_suffix(".json").write_text(json.dumps({"machine": m, "rows": rows, "commands": commands},
                                                           indent=1))
    print(f"report: {args.report}", flush=True)


if __name__ == "__main__":
    sys.exit(main())
