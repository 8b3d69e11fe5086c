"""`lungfereg compare` at clinical size: wall time and peak memory against grid size.

The case: the POPI lung mask (../shared/data/popi, 512 x 512 x 141, 0.98 x 0.98 x 2 mm) as the EE
lung of a synthetic `lungfereg run` output folder (strain and J volumes of an analytic displacement
inside the mask, float32, as `run` writes them), and one NiftyReg control-point file laid out as
`reg_f3d -ref EE` makes it (the reference's orientation, control points 5 voxels apart, origin one
control point before the reference's; intent_p1 = 2, NREG_TRANS) holding a smooth displacement of
about 6 mm. Larger grids stretch the same lungs along k (nearest neighbour, the same field of view
at a thinner slice spacing), so the lung's voxel count grows with the slice count: 512 x 512 x 600
is the size of a COPDGene CT.

Each `lungfereg compare --fe FE --field cpp.nii.gz --out OUT --volumes V` runs in its own
subprocess; its peak resident memory is its own (GNU time, machine_info.timed_subprocess), its stage
timings from comparison.json. With ``--baseline COMMIT`` the library of that commit (extracted with
``git archive``, read only) is run the same way on the grids of ``--baseline-slices``.

Usage: ``.venv/bin/python benchmarks/compare_scale.py [--slices 141,300,600] [--volumes all,strain,none]
[--work DIR] [--reuse] [--baseline 48e7f9a --baseline-slices 141]``. Writes
benchmarks/results/compare_scale.md and .json (``--tag`` appends to the name).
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

import nibabel as nib
import numpy as np
import SimpleITK as sitk

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
sys.path.insert(0, str(REPO))
import machine_info  # noqa: E402

from LungFERegLib.geometry import ImageGeometry, ras_matrix_to_geometry  # noqa: E402
from LungFERegLib.registration_fields import (  # noqa: E402
    NIFTI_INTENT_VECTOR,
    NIFTYREG_CUBIC_SPLINE_GRID,
    NIFTYREG_INTENT_NAME,
    nifti_header,
)
from LungFERegLib.io import geometry_of  # noqa: E402

AMPLITUDE_MM = 6.0
WAVELENGTH_MM = 120.0


def displacement(x: np.ndarray) -> np.ndarray:
    """The synthetic registration displacement (LPS mm) at LPS points (..., 3)."""
    X, Y, Z = (x[..., a] / WAVELENGTH_MM for a in range(3))
    return AMPLITUDE_MM * np.stack([0.3 * np.sin(X + 0.5 * Z), 0.4 * np.cos(Y) * np.sin(X),
                                    np.sin(Z + 0.3) + 0.2 * np.cos(Y)], axis=-1)


def fe_strain(x: np.ndarray) -> dict[str, np.ndarray]:
    """'FE' strain: the analytic small strain of ``displacement`` scaled by 0.9 plus a ripple, so
    the comparison has a non-trivial r and bias."""
    X, Y, Z = (x[..., a] / WAVELENGTH_MM for a in range(3))
    a = AMPLITUDE_MM / WAVELENGTH_MM
    g = np.zeros(x.shape[:-1] + (3, 3), np.float32)
    g[..., 0, 0] = a * 0.3 * np.cos(X + 0.5 * Z)
    g[..., 0, 2] = a * 0.15 * np.cos(X + 0.5 * Z)
    g[..., 1, 1] = -a * 0.4 * np.sin(Y) * np.sin(X)
    g[..., 1, 0] = a * 0.4 * np.cos(Y) * np.cos(X)
    g[..., 2, 2] = a * np.cos(Z + 0.3)
    g[..., 2, 1] = -a * 0.2 * np.sin(Y)
    eps = 0.5 * (g + np.swapaxes(g, -1, -2))
    ripple = 0.002 * np.sin(x[..., 0] / 7.0) * np.cos(x[..., 1] / 9.0)
    idx = {"xx": (0, 0), "yy": (1, 1), "zz": (2, 2), "xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}
    out = {c: 0.9 * eps[..., i, j] + ripple for c, (i, j) in idx.items()}
    out["J"] = np.linalg.det(np.eye(3, dtype=np.float32) + 0.9 * g)
    return out


def centres(g: ImageGeometry, k0: int, k1: int) -> np.ndarray:
    a = g.direction_matrix @ np.diag(g.spacing)
    k, j, i = (np.arange(s, dtype=float) for s in ((k1 - k0), g.size[1], g.size[0]))
    k = k + k0
    return (np.asarray(g.origin) + i[None, None, :, None] * a[:, 0] + j[None, :, None, None] * a[:, 1]
            + k[:, None, None, None] * a[:, 2])


def make_case(popi: Path, slices: int, folder: Path) -> tuple[Path, Path, int]:
    """FE folder and cpp file on the POPI grid stretched to ``slices`` slices; returns (fe, cpp,
    lung voxels)."""
    fe, cpp = folder / "fe", folder / "cpp.nii.gz"
    mask_image = sitk.ReadImage(str(popi / "popi_phase00_lung_mask.nii.gz"))
    if slices != mask_image.GetSize()[2]:
        size = list(mask_image.GetSize())
        spacing = list(mask_image.GetSpacing())
        spacing[2] *= size[2] / slices
        size[2] = slices
        mask_image = sitk.Resample(mask_image, size, sitk.Transform(), sitk.sitkNearestNeighbor,
                                   mask_image.GetOrigin(), spacing, mask_image.GetDirection(), 0, sitk.sitkUInt8)
    g = geometry_of(mask_image)
    mask = sitk.GetArrayFromImage(mask_image) != 0
    fe.mkdir(parents=True, exist_ok=True)
    out = sitk.GetImageFromArray(mask.astype(np.uint8))
    out.CopyInformation(mask_image)
    sitk.WriteImage(out, str(fe / "lung_mask.nii.gz"))
    volumes = {c: np.zeros(g.array_shape, np.float32) for c in ("xx", "yy", "zz", "xy", "xz", "yz", "J")}
    for k0 in range(0, g.array_shape[0], 16):
        k1 = min(k0 + 16, g.array_shape[0])
        values = fe_strain(centres(g, k0, k1))
        for c, v in values.items():
            volumes[c][k0:k1] = np.where(mask[k0:k1], v, 0.0)
    for c, v in volumes.items():
        image = sitk.GetImageFromArray(v)
        image.CopyInformation(mask_image)
        sitk.WriteImage(image, str(fe / ("jacobian.nii.gz" if c == "J" else f"strain_{c}.nii.gz")))
    del volumes
    # reg_f3d's control-point grid: reference orientation, 5 voxels apart, origin one point before
    step = 5.0 * np.asarray(g.spacing)
    d = g.direction_matrix
    m = np.eye(4)
    m[:3, :3] = d * step
    m[:3, 3] = np.asarray(g.origin) - d @ step
    dims = tuple(int(n) for n in np.floor(np.asarray(g.size) * np.asarray(g.spacing) / step) + 4)
    ijk = np.stack(np.meshgrid(*(np.arange(n) for n in dims), indexing="ij"), -1).astype(float)
    p_lps = ijk @ m[:3, :3].T + m[:3, 3]
    positions = (p_lps + displacement(p_lps)) * np.array([-1.0, -1.0, 1.0])
    header = nifti_header(ras_matrix_to_geometry(np.diag([-1.0, -1.0, 1.0, 1.0]) @ m, dims), 3,
                          NIFTI_INTENT_VECTOR, NIFTYREG_INTENT_NAME, float(NIFTYREG_CUBIC_SPLINE_GRID))
    nib.save(nib.Nifti1Image(positions[:, :, :, None, :].astype(np.float32), header.get_best_affine(), header),
             str(cpp))
    return fe, cpp, int(mask.sum())


def timed_run(command: list[str], env: dict | None = None) -> tuple[float, float]:
    """(wall s, peak RSS GB) of one subprocess, its own peak (machine_info.timed_subprocess)."""
    return machine_info.timed_subprocess(command, env=env)


def baseline_library(commit: str, work: Path) -> Path:
    """The LungFERegLib of ``commit`` extracted (git archive) under work/baseline-COMMIT."""
    target = work / f"baseline-{commit}"
    if not (target / "LungFERegLib").is_dir():
        target.mkdir(parents=True, exist_ok=True)
        archive = subprocess.run(["git", "-C", str(REPO), "archive", commit, "LungFERegLib"], check=True,
                                 capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", str(target)], input=archive, check=True)
    return target


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--popi", type=Path, default=REPO.parent / "shared" / "data" / "popi")
    parser.add_argument("--slices", default="141,300,600", help="slice counts of the 512 x 512 grids")
    parser.add_argument("--volumes", default="all,strain,none", help="--volumes sets to run on each grid")
    parser.add_argument("--work", type=Path, default=Path("/tmp/lungfereg-compare-scale"))
    parser.add_argument("--reuse", action="store_true", help="reuse cases already in --work")
    parser.add_argument("--baseline", default=None, metavar="COMMIT",
                        help="also run the library of this commit (e.g. 48e7f9a, before streaming)")
    parser.add_argument("--baseline-slices", default="141")
    parser.add_argument("--note", default="", help="a sentence for the report (e.g. that the machine was shared)")
    parser.add_argument("--tag", default="", help="suffix of the results files")
    parser.add_argument("--build-case", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.build_case is not None:  # in its own process, so that the runs fork from a small parent
        fe, cpp, lung = make_case(args.popi, args.build_case, args.work / f"case_{args.build_case}")
        print(lung)
        return 0
    if not (args.popi / "popi_phase00_lung_mask.nii.gz").exists():
        print(f"SKIP: {args.popi} has no popi_phase00_lung_mask.nii.gz", flush=True)
        return 0
    args.work.mkdir(parents=True, exist_ok=True)
    python = sys.executable
    rows, commands = [], []
    plan = [(int(n), v, None) for n in args.slices.split(",") for v in args.volumes.split(",")]
    if args.baseline:
        plan += [(int(n), "all", args.baseline) for n in args.baseline_slices.split(",")]
    cases: dict[int, tuple[Path, Path, int]] = {}
    for slices, volumes, commit in plan:
        if slices not in cases:
            folder = args.work / f"case_{slices}"
            if not (args.reuse and (folder / "lung_voxels.txt").exists()):
                print(f"building the {slices}-slice case", flush=True)
                built = subprocess.run([python, __file__, "--build-case", str(slices), "--work", str(args.work),
                                        "--popi", str(args.popi)], check=True, capture_output=True, text=True)
                (folder / "lung_voxels.txt").write_text(built.stdout.split()[-1])
            cases[slices] = (folder / "fe", folder / "cpp.nii.gz", int((folder / "lung_voxels.txt").read_text()))
        fe, cpp, lung_voxels = cases[slices]
        out = args.work / f"cmp_{slices}_{volumes}{'_' + commit if commit else ''}"
        env = dict(os.environ)
        if commit:
            env["PYTHONPATH"] = str(baseline_library(commit, args.work))
            command = [python, "-c", "import sys; from LungFERegLib.cli import main; sys.exit(main())",
                       "compare", "--fe", str(fe), "--field", str(cpp), "--out", str(out), "--overwrite"]
        else:
            env["PYTHONPATH"] = str(REPO)
            command = [python, "-m", "LungFERegLib.cli", "compare", "--fe", str(fe), "--field", str(cpp),
                       "--out", str(out), "--overwrite", "--quiet", "--volumes", volumes]
        commands.append(shlex.join(command))
        print(f"$ {commands[-1]}", flush=True)
        wall, peak = timed_run(command, env)
        result = json.loads((out / "comparison.json").read_text())
        files = sorted(p.name for p in out.iterdir())
        rows.append({"slices": slices, "size": [512, 512, slices], "voxels_millions": 512 * 512 * slices / 1e6,
                     "lung_voxels_millions": lung_voxels / 1e6, "volumes": volumes, "code": commit or "this",
                     "wall_s": wall, "peak_gb": peak, "timings_s": result.get("timings_s", {}),
                     "lung_box": result.get("lung_box"), "files": len(files),
                     "r_zz": result["whole_lung"]["zz"]["pearson_r"], "bias_zz": result["whole_lung"]["zz"]["bias"],
                     "bias_J": result["whole_lung"]["J"]["bias"]})
        print(f"{slices} slices, --volumes {volumes} ({commit or 'this'}): {wall:.1f} s, {peak:.2f} GB, "
              f"r(zz) {rows[-1]['r_zz']:.6f}", flush=True)
    write_report(args, rows, commands)
    return 0


def write_report(args, rows: list[dict], commands: list[str]) -> None:
    m = machine_info.machine()
    stages = ("read_fe", "read_fields", "fields", "strain", "statistics", "volumes", "plot")
    lines = ["# `lungfereg compare` against grid size (POPI lungs, one NiftyReg cpp)", "",
             f"Date: {datetime.datetime.now().isoformat(timespec='seconds')}.",
             *machine_info.report_lines("compare_scale.py"),
             f"- memory: {m['memory_gb']} GB. One subprocess per run; peak = its maximum resident memory "
             "(GNU time via machine_info.timed_subprocess).", *([f"- note: {args.note}"] if args.note else []), "",
             "| grid | M voxels | M lung voxels | code | --volumes | wall s | peak GB | "
             + " | ".join(stages) + " | total | r(ε_zz) | bias(J) |",
             "|" + "---|" * (11 + len(stages))]
    for r in rows:
        t = r["timings_s"]
        lines.append(f"| 512 × 512 × {r['slices']} | {r['voxels_millions']:.1f} | {r['lung_voxels_millions']:.2f} | "
                     f"{r['code']} | {r['volumes']} | {r['wall_s']:.1f} | {r['peak_gb']:.2f} | "
                     + " | ".join(f"{t[s]:.1f}" if s in t else "–" for s in stages)
                     + f" | {t.get('total', float('nan')):.1f} | {r['r_zz']:.6f} | {r['bias_J']:.3e} |")
    lines += ["", "Stage seconds are from comparison.json (`timings_s`; `fields` = evaluating the control-point "
              "grid, `volumes` = compressing and writing). `wall s` includes Python start-up.", "", "```",
              *commands, "```", ""]
    name = f"compare_scale{'_' + args.tag if args.tag else ''}"
    (REPO / "benchmarks" / "results" / f"{name}.md").write_text("\n".join(lines))
    (REPO / "benchmarks" / "results" / f"{name}.json").write_text(json.dumps(
        {"machine": m, "command": commands, "rows": rows, "note": args.note}, indent=2))
    print("\n".join(lines))


if __name__ == "__main__":
    sys.exit(main())
