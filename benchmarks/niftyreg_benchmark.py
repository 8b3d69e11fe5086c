"""NiftyReg versus LungFEReg on the synthetic phantom, both against the known truth.

What it does (the design notes, ../shared/DESIGN.md §6-7; issue 5):
1. finds NiftyReg (reg_f3d, reg_transform), or builds it into its own virtualenv
   (``CMAKE_POLICY_VERSION_MINIMUM=3.5 pip install niftyreg==1.5.70rc1``, never into the project's
   environment); skips with a message when that is impossible;
2. makes the phantom with ``lungfereg phantom``;
3. runs ``reg_f3d -ref ee_ct -flo ei_ct`` with the tuned options of ../shared/DESIGN.md §7
   (``-sx 3 -ln 4 -be 0.001 --ssd``) and with NiftyReg's defaults;
4. reads each control-point grid with LungFEReg's reader (checked against ``reg_transform -disp``),
   computes strain by finite differences, and compares with the truth inside ``ee_mask``:
   Pearson r of every strain component, RMS error of J, displacement RMS error;
5. runs ``lungfereg run`` on the phantom masks (FE vs truth) and ``lungfereg compare`` logic
   (FE vs NiftyReg), with run times;
6. prints the machine and the commands, and writes ``benchmarks/results/niftyreg.md``.

Usage: ``.venv/bin/python benchmarks/niftyreg_benchmark.py [--work DIR] [--threads 2] [--skip-fe]
[--lncc] [--spacing MM] [--repeat N] [--reuse] [--report FILE]``
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from LungFERegLib.compare import agreement_statistics, run_compare  # noqa: E402
from LungFERegLib.geometry import TENSOR_COMPONENTS  # noqa: E402
from LungFERegLib.io import read_image, read_mask, write_image  # noqa: E402
import machine_info  # noqa: E402
from LungFERegLib.registration_fields import field_strain, read_displacement_field  # noqa: E402

COMPONENTS = (*TENSOR_COMPONENTS, "J")
NIFTYREG_SPEC = "niftyreg==1.5.70rc1"
COMMANDS: list[str] = []


def log(message: str) -> None:
    print(message, flush=True)


def run(cmd: list[str], env: dict | None = None, timeout: float = 3600) -> float:
    """Run a command, record it, return wall time in s; raises CalledProcessError with output."""
    COMMANDS.append(" ".join(shlex.quote(str(c)) for c in cmd))
    log(f"$ {COMMANDS[-1]}")
    t0 = time.perf_counter()
    proc = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, env=env, timeout=timeout)
    elapsed = time.perf_counter() - t0
    if proc.returncode != 0:
        raise subprocess.CalledProcessError(proc.returncode, cmd, proc.stdout, proc.stderr)
    return elapsed


def find_niftyreg(venv: Path) -> Path | None:
    candidates = []
    if os.environ.get("NIFTYREG_BIN"):
        candidates.append(Path(os.environ["NIFTYREG_BIN"]))
    if shutil.which("reg_f3d"):
        candidates.append(Path(shutil.which("reg_f3d")).parent)
    # where pip puts the tools: the package's bin/ in some builds, the environment's bin/ in others
    candidates += [Path(p) for p in glob.glob(str(venv / "lib/python*/site-packages/niftyreg/bin"))]
    candidates.append(venv / "bin")
    for c in candidates:
        if (c / "reg_f3d").exists() and (c / "reg_transform").exists():
            return c
    return None


def build_niftyreg(venv: Path) -> Path | None:
    log(f"NiftyReg not found; building {NIFTYREG_SPEC} into its own environment {venv} (1.5-3 min)")
    try:
        if not (venv / "bin" / "pip").exists():
            run([sys.executable, "-m", "venv", str(venv)])
        env = dict(os.environ, CMAKE_POLICY_VERSION_MINIMUM="3.5")
        run([str(venv / "bin" / "pip"), "install", NIFTYREG_SPEC], env=env, timeout=1800)
    except (subprocess.CalledProcessError, OSError, subprocess.TimeoutExpired) as exc:
        tail = getattr(exc, "stderr", "") or str(exc)
        log(f"SKIP: building NiftyReg failed:\n{tail[-2000:]}")
        return None
    return find_niftyreg(venv)


def machine() -> str:
    m = machine_info.machine()
    return f"{m['platform']}, {m['cpu']}, {m['cpu_count']} logical cores, Python {m['python']}"


def versus_truth(strain: dict, truth: dict, mask: np.ndarray) -> dict:
    """Pearson r per component, RMS error of each component and of J, inside mask."""
    out = {}
    for c in COMPONENTS:
        s = agreement_statistics(truth[c][mask], strain[c][mask])
        rms = float(np.sqrt(np.mean((strain[c][mask] - truth[c][mask]) ** 2)))
        out[c] = {"pearson_r": s["pearson_r"], "rms_error": rms, "mean": s["reg_mean"], "truth_mean": s["fe_mean"]}
    return out


def write_strain_maps(strain: dict, geometry, folder: Path) -> None:
    """The registration's strain components and J as float32 NIfTI volumes (as ``lungfereg run``
    writes its own), so that both sides of the timing end with strain maps on disk."""
    folder.mkdir(parents=True, exist_ok=True)
    for name, values in strain.items():
        write_image(folder / f"{name}.nii.gz", np.asarray(values, dtype=np.float32), geometry)


def displacement_rms(u: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((u[mask] - truth[mask]) ** 2, axis=-1))))


def strain_maps_of(bindir: Path, ph: Path, cpp: Path, disp: Path, mask: np.ndarray, folder: Path) -> float:
    """What a reg_f3d user adds to get strain maps (``reg_transform -disp``, then the strain of that
    field written as volumes); returns its wall time in s."""
    t_disp = run([bindir / "reg_transform", "-ref", ph / "ee_ct.nii.gz", "-disp", cpp, disp])
    t_maps = time.perf_counter()
    u_nr, g_nr = read_displacement_field(disp)
    write_strain_maps(field_strain(u_nr, g_nr, mask), g_nr, folder)
    return t_disp + time.perf_counter() - t_maps


def interleaved_timings(repeat: int, reg_command: list, cpp: Path, fe_command: list, bindir: Path, ph: Path,
                        work: Path, mask: np.ndarray) -> dict:
    """``repeat`` pairs of runs, alternating reg_f3d (to strain maps) and ``lungfereg run`` with the
    image step, so that both see the same state of a noisy shared machine; the ratio of each pair
    is steadier than either time."""
    pairs = []
    for k in range(repeat):
        t_reg = run(reg_command)
        t_reg += strain_maps_of(bindir, ph, cpp, work / "disp_repeat.nii.gz", mask, work / "strain_repeat")
        t_fe = run(fe_command)
        pairs.append((t_reg, t_fe))
        log(f"pair {k + 1}/{repeat}: reg_f3d to strain maps {t_reg:.1f} s, lungfereg run {t_fe:.1f} s, "
            f"ratio {t_fe / t_reg:.2f}")
    reg, fe = np.array(pairs).T
    return {"pairs": pairs, "median_reg_s": float(np.median(reg)), "median_fe_s": float(np.median(fe)),
            "median_ratio": float(np.median(fe / reg)), "ratio_range": [float((fe / reg).min()), float((fe / reg).max())]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path,
                        default=Path(tempfile.gettempdir()) / "lungfereg-niftyreg-benchmark",
                        help="working folder for the phantom, fields and FE output (outside the repo)")
    parser.add_argument("--niftyreg-venv", type=Path, default=REPO.parent / "niftyreg-venv",
                        help="NiftyReg's own virtualenv (built there if missing)")
    parser.add_argument("--threads", type=int, default=2, help="OpenMP threads for reg_f3d (-omp)")
    parser.add_argument("--seed", type=int, default=0, help="phantom seed")
    parser.add_argument("--spacing", type=float, default=None, metavar="MM",
                        help="phantom voxel size in mm (default: the shipped phantom's 0.6 mm); reg_f3d's "
                             "work grows with the voxel count, LungFEReg's with the mesh")
    parser.add_argument("--skip-fe", action="store_true", help="do not run lungfereg run")
    parser.add_argument("--skip-defaults", action="store_true", help="do not run reg_f3d with defaults")
    parser.add_argument("--lncc", action="store_true",
                        help="also run reg_f3d -sx 3 -ln 4 -be 0.001 --lncc 3 (../shared/DESIGN.md §7: ~100 s)")
    parser.add_argument("--reuse", action="store_true",
                        help="reuse control-point grids and the FE folder already in --work")
    parser.add_argument("--repeat", type=int, default=0, metavar="N",
                        help="also time N interleaved pairs of reg_f3d --ssd (to strain maps) and lungfereg run "
                             "with the image step, and report the median ratio (default 0: none)")
    parser.add_argument("--report", type=Path, default=REPO / "benchmarks" / "results" / "niftyreg.md")
    args = parser.parse_args(argv)
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

    log(f"machine: {machine()}")
    bindir = find_niftyreg(args.niftyreg_venv) or build_niftyreg(args.niftyreg_venv)
    if bindir is None:
        log("SKIP: NiftyReg is not available; nothing to benchmark")
        return 0
    log(f"NiftyReg binaries: {bindir}")

    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    lungfereg = Path(sys.executable).parent / "lungfereg"
    ph = work / "phantom"
    times_file = work / "times.json"
    times = json.loads(times_file.read_text()) if args.reuse and times_file.exists() else {}
    if args.reuse and (ph / "truth.json").exists() and "phantom" in times:
        t_phantom = times["phantom"]
    else:
        spacing = [] if args.spacing is None else ["--spacing", *[str(args.spacing)] * 3]
        t_phantom = times["phantom"] = run([lungfereg, "phantom", ph, "--seed", str(args.seed), *spacing,
                                            "--overwrite"])

    ee_mask, g = read_mask(ph / "ee_mask.nii.gz")
    truth = {c: read_image(ph / f"truth_strain_{c}.nii.gz")[0].astype(float) for c in TENSOR_COMPONENTS}
    truth["J"] = read_image(ph / "truth_jacobian.nii.gz")[0].astype(float)
    truth_u, _ = read_image(ph / "truth_displacement.nii.gz")
    rows: dict[str, dict] = {}

    # finite-difference floor: the true displacement field through the same strain code
    u_true, g_true = read_displacement_field(ph / "truth_displacement.nii.gz", field_format="itk")
    rows["truth field, finite differences (floor)"] = {
        "vs_truth": versus_truth(field_strain(u_true, g_true, ee_mask), truth, ee_mask),
        "disp_rms_mm": 0.0, "time_s": None}

    runs = {"reg_f3d -sx 3 -ln 4 -be 0.001 --ssd": ["-sx", "3", "-ln", "4", "-be", "0.001", "--ssd"]}
    if args.lncc:
        runs["reg_f3d -sx 3 -ln 4 -be 0.001 --lncc 3"] = ["-sx", "3", "-ln", "4", "-be", "0.001", "--lncc", "3"]
    if not args.skip_defaults:
        runs["reg_f3d (defaults)"] = []
    cpps, reg_commands, fe_commands = {}, {}, {}
    for n, (label, options) in enumerate(runs.items()):
        cpp = work / f"cpp_{n}.nii.gz"
        command = [bindir / "reg_f3d", "-ref", ph / "ee_ct.nii.gz", "-flo", ph / "ei_ct.nii.gz", "-cpp", cpp,
                   "-res", work / f"res_{n}.nii.gz", "-omp", str(args.threads), *options]
        reg_commands[label] = command
        if args.reuse and cpp.exists() and label in times:
            t = times[label]
            COMMANDS.append(" ".join(shlex.quote(str(c)) for c in command) + "   # reused")
        else:
            t = times[label] = run(command)
        times_file.write_text(json.dumps(times))
        t_read = time.perf_counter()
        u, gu = read_displacement_field(cpp, reference_geometry=g)
        t_read = time.perf_counter() - t_read
        disp = work / f"disp_{n}.nii.gz"
        t_after = strain_maps_of(bindir, ph, cpp, disp, ee_mask, work / f"strain_{n}")
        u_nr, _ = read_displacement_field(disp)
        rows[label] = {"vs_truth": versus_truth(field_strain(u, gu, ee_mask), truth, ee_mask),
                       "disp_rms_mm": displacement_rms(u, truth_u, ee_mask), "time_s": t,
                       "to_strain_maps_s": t + t_after, "cpp_eval_s": t_read,
                       "max_diff_vs_reg_transform_mm": float(np.abs(u - u_nr).max())}
        cpps[label] = cpp
        log(f"{label}: {t:.1f} s, r(zz) {rows[label]['vs_truth']['zz']['pearson_r']:.3f}, "
            f"RMS(J) {rows[label]['vs_truth']['J']['rms_error']:.3f}, |ours - reg_transform| "
            f"{rows[label]['max_diff_vs_reg_transform_mm']:.2e} mm")

    fe_note, fe_vs_nr = None, {}
    fe_variants = (("fe", "LungFEReg FE, masks only (lungfereg run, fine auto = pressure-field)", []),
                   ("fe_image", "LungFEReg FE + CT pair (lungfereg run --ct-ei, fine auto = image)",
                    ["--ct-ei", ph / "ei_ct.nii.gz"]))
    for key, fe_label, extra in ([] if args.skip_fe else fe_variants):
        fe_out = work / key
        command = [lungfereg, "run", "--ee", ph / "ee_mask.nii.gz", "--ei", ph / "ei_mask.nii.gz",
                   "--ct", ph / "ee_ct.nii.gz", *extra, "--fixed", ph / "fixed_mask.nii.gz", "--out", fe_out,
                   "--overwrite", "--quiet"]
        fe_commands[key] = command
        complete = all((fe_out / n).exists() for n in ("strain_zz.nii.gz", "jacobian.nii.gz", "lung_mask.nii.gz"))
        try:
            if args.reuse and complete and key in times:
                t_fe = times[key]
                COMMANDS.append(" ".join(shlex.quote(str(c)) for c in command) + "   # reused")
            else:
                t0 = time.perf_counter()
                run(command)
                t_fe = times[key] = time.perf_counter() - t0
                times_file.write_text(json.dumps(times))
            fe = {c: read_image(fe_out / f"strain_{c}.nii.gz")[0].astype(float) for c in TENSOR_COMPONENTS}
            fe["J"] = read_image(fe_out / "jacobian.nii.gz")[0].astype(float)
            fe_mask, _ = read_mask(fe_out / "lung_mask.nii.gz")
            both = fe_mask & ee_mask
            fe_u, _ = read_image(fe_out / "displacement.nii.gz")
            rows[fe_label] = {"vs_truth": versus_truth(fe, truth, both),
                              "disp_rms_mm": displacement_rms(fe_u, truth_u, both), "time_s": t_fe,
                              "to_strain_maps_s": t_fe}
            if key == "fe_image":  # the paper's comparison table, for the best FE variant
                for n, (label, cpp) in enumerate(cpps.items()):
                    t0 = time.perf_counter()
                    comparison = run_compare(fe_out, [cpp], work / f"compare_{n}", overwrite=True)
                    COMMANDS.append(f"lungfereg compare --fe {fe_out} --field {cpp} --out {work / f'compare_{n}'}")
                    fe_vs_nr[label] = {"comparison": comparison, "time_s": time.perf_counter() - t0}
        except subprocess.CalledProcessError as exc:
            fe_note = f"`lungfereg run` failed (exit {exc.returncode}): {(exc.stderr or '')[-600:].strip()}"
            log(fe_note)

    interleaved = None
    ssd = "reg_f3d -sx 3 -ln 4 -be 0.001 --ssd"
    if args.repeat > 0 and "fe_image" in fe_commands and fe_note is None:
        interleaved = interleaved_timings(args.repeat, reg_commands[ssd], cpps[ssd], fe_commands["fe_image"],
                                          bindir, ph, work, ee_mask)
    write_report(args.report, rows, fe_vs_nr, fe_note, bindir, g, ee_mask, t_phantom, args.threads, args.seed,
                 interleaved)
    (args.report.with_suffix(".json")).write_text(json.dumps(
        {"machine": machine(), "rows": rows, "fe_vs_niftyreg": {k: v["comparison"]["whole_lung"]
                                                                  for k, v in fe_vs_nr.items()},
         "interleaved_timings": interleaved, "commands": COMMANDS}, indent=1))
    log(f"report written to {args.report}")
    return 0


def _fmt(value, digits=3) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def write_report(path: Path, rows: dict, fe_vs_nr: dict, fe_note: str | None, bindir: Path, g, mask,
                 t_phantom: float, threads: int, seed: int, interleaved: dict | None = None) -> None:
    lines = ["# NiftyReg vs LungFEReg on the synthetic phantom", "",
             f"Machine: {machine()}. NiftyReg 1.5.70rc1 (PyPI build, {bindir}), reg_f3d -omp {threads}.",
             f"Phantom: `lungfereg phantom` seed {seed}, grid {g.size} voxels of {tuple(round(s, 3) for s in g.spacing)} mm, "
             f"{int(mask.sum())} EE lung voxels ({t_phantom:.1f} s to make). Statistics inside `ee_mask`, LPS axes.",
             "Registration strain: the `-cpp` grid evaluated by `LungFERegLib.registration_fields` on the EE grid, "
             "central differences. The first row is the floor: the true displacement through the same "
             "finite-difference strain code.",
             "Times: `time` is the registration alone (reg_f3d) or the whole `lungfereg run` (mesh, fits, "
             "17 strain volumes, meshes, report); `to strain maps` adds, for reg_f3d, `reg_transform -disp` "
             "and the strain of that field written as volumes, the least a user needs to compare strain maps.", "",
             "| method | time (s) | to strain maps (s) | r(ε_xx) | r(ε_yy) | r(ε_zz) | r(ε_xy) | r(ε_xz) | r(ε_yz) | r(J) | RMS(J − J_true) | RMS(ε_zz err) | displacement RMS (mm) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for label, row in rows.items():
        v = row["vs_truth"]
        lines.append(f"| {label} | {_fmt(row['time_s'], 1)} | {_fmt(row.get('to_strain_maps_s'), 1)} | " + " | ".join(_fmt(v[c]["pearson_r"]) for c in COMPONENTS)
                     + f" | {_fmt(v['J']['rms_error'])} | {_fmt(v['zz']['rms_error'])} | {_fmt(row['disp_rms_mm'])} |")
    if interleaved:
        pairs = interleaved["pairs"]
        lines += ["", f"Interleaved timing ({len(pairs)} pairs, each reg_f3d -sx 3 -ln 4 -be 0.001 --ssd to strain "
                      "maps followed by `lungfereg run` with the image step, so that both see the same machine "
                      "state):", "",
                  "| pair | reg_f3d to strain maps (s) | lungfereg run, image (s) | ratio |", "|---|---|---|---|"]
        lines += [f"| {k + 1} | {a:.1f} | {b:.1f} | {b / a:.2f} |" for k, (a, b) in enumerate(pairs)]
        lo, hi = interleaved["ratio_range"]
        lines += [f"| median | {interleaved['median_reg_s']:.1f} | {interleaved['median_fe_s']:.1f} | "
                  f"**{interleaved['median_ratio']:.2f}** (range {lo:.2f}-{hi:.2f}) |"]
    lines += ["", "Mean strain inside the EE lung (truth → method):", ""]
    lines += ["| method | ε_xx | ε_yy | ε_zz | J |", "|---|---|---|---|---|"]
    for label, row in rows.items():
        v = row["vs_truth"]
        lines.append(f"| {label} | " + " | ".join(f"{v[c]['truth_mean']:.3f} → {v[c]['mean']:.3f}" for c in ("xx", "yy", "zz", "J")) + " |")
    checks = [f"- {label}: |LungFEReg B-spline evaluation − `reg_transform -disp`| max {row['max_diff_vs_reg_transform_mm']:.1e} mm, "
              f"evaluation {row['cpp_eval_s']:.1f} s" for label, row in rows.items() if "max_diff_vs_reg_transform_mm" in row]
    lines += ["", "Control-point grid reader check:", "", *checks]
    if fe_note:
        lines += ["", f"FE: {fe_note}"]
    for label, entry in fe_vs_nr.items():
        wl = entry["comparison"]["whole_lung"]
        pl = entry["comparison"]["plane"]
        lines += ["", f"FE vs {label} (`lungfereg compare`, {entry['time_s']:.1f} s), whole lung and the plane "
                      f"z = {pl['z_mm']:.1f} mm (the paper's table layout):", "",
                  "| C | FE mean ± SD | NiftyReg mean ± SD | r | bias | LoA | plane FE | plane NiftyReg |",
                  "|---|---|---|---|---|---|---|---|"]
        for c in COMPONENTS:
            s, p = wl[c], pl[c]
            lines.append(f"| {c} | {s['fe_mean']:.3f} ± {s['fe_std']:.3f} | {s['reg_mean']:.3f} ± {s['reg_std']:.3f} | "
                         f"{_fmt(s['pearson_r'])} | {s['bias']:.3f} | [{s['loa_low']:.3f}, {s['loa_high']:.3f}] | "
                         f"{p['fe_mean']:.3f} ± {p['fe_std']:.3f} | {p['reg_mean']:.3f} ± {p['reg_std']:.3f} |")
    lines += ["", "Commands (`# reused`: result and time taken from an earlier run in the same --work folder, "
              "times.json):", "", "```", *COMMANDS, "```", ""]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines))


if __name__ == "__main__":
    sys.exit(main())
