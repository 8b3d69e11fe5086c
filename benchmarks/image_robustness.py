"""How the image fine step copes with CT pairs less ideal than the phantom's: noise, an HU
calibration difference between the scans, and a smoother EI reconstruction.

For each phantom seed the EE/EI CTs are perturbed (fixed random seeds), ``pipeline.register`` runs
with ``--fine image`` as ``benchmarks/fine_methods.py`` does, without and with ``--fit-hu-offset``
(``RegistrationOptions.fit_hu_offset``), and the interior is measured against the phantom's truth (r(eps_zz), RMS(J - J_true), mean J
error, displacement RMS) with HD and inverted elements.

Perturbations (the phantom's own CTs carry 10 HU of noise):

- ``noise +25`` / ``noise +50``: extra Gaussian noise of that SD (HU) on both CTs;
- ``EI +30 HU`` / ``EI -30 HU``: the EI CT shifted (a calibration offset between the scans);
- ``EI x1.05`` / ``EI x0.95``: the EI CT's HU + 1000 scaled (a calibration slope);
- ``EI blurred``: the EI CT smoothed by a 0.6 mm Gaussian (a softer reconstruction kernel).

Usage: ``.venv/bin/python benchmarks/image_robustness.py [--seeds 0] [--out benchmarks/results]``
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import shlex
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np
from scipy import ndimage

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from LungFERegLib import phantom, pipeline  # noqa: E402
from fine_methods import interior_metrics  # noqa: E402
import machine_info  # noqa: E402

AIR_HU = -1000.0


def _noise(sd: float, stream: int) -> Callable[[phantom.Phantom], phantom.Phantom]:
    def apply(case: phantom.Phantom) -> phantom.Phantom:
        rng = np.random.default_rng([stream, 7])
        return dataclasses.replace(case, ee_ct=case.ee_ct + rng.normal(0.0, sd, case.ee_ct.shape),
                                   ei_ct=case.ei_ct + rng.normal(0.0, sd, case.ei_ct.shape))
    return apply


def _ei(transform: Callable[[np.ndarray, phantom.Phantom], np.ndarray]) -> Callable[[phantom.Phantom], phantom.Phantom]:
    return lambda case: dataclasses.replace(case, ei_ct=transform(case.ei_ct, case))


def _blurred(ct: np.ndarray, case: phantom.Phantom) -> np.ndarray:
    return ndimage.gaussian_filter(ct, 0.6 / np.asarray(case.geometry.spacing, dtype=float)[::-1])


PERTURBATIONS: dict[str, Callable[[phantom.Phantom], phantom.Phantom]] = {
    "none": lambda case: case,
    "noise +25": _noise(25.0, 1),
    "noise +50": _noise(50.0, 2),
    "EI +30 HU": _ei(lambda ct, case: ct + 30.0),
    "EI -30 HU": _ei(lambda ct, case: ct - 30.0),
    "EI x1.05": _ei(lambda ct, case: AIR_HU + 1.05 * (ct - AIR_HU)),
    "EI x0.95": _ei(lambda ct, case: AIR_HU + 0.95 * (ct - AIR_HU)),
    "EI blurred": _ei(_blurred),
}


def run_one(case: phantom.Phantom, perturbed: phantom.Phantom, fit_offset: bool) -> dict:
    """The image step on the perturbed CTs (as ``fine_methods.run_method``), measured against the
    unperturbed truth."""
    options = pipeline.RegistrationOptions(fine="image", allow_inverted=True, fit_hu_offset=fit_offset)
    t0 = time.perf_counter()
    result = pipeline.register(perturbed.ee_mask, perturbed.geometry, perturbed.ei_mask, perturbed.geometry, options,
                               fixed_mask=perturbed.fixed_mask, reference_geometry=perturbed.geometry,
                               ee_ct=perturbed.ee_ct, ei_ct=perturbed.ei_ct)
    wall = time.perf_counter() - t0
    m = interior_metrics(result.ee_mesh, result.displacement, case)
    info = result.summary["loads"]["fine_info"]
    return {"r_ezz": m["r_ezz"], "rms_J": m["rms_J"], "mean_J_error": m["mean_J_error"],
            "abs_mean_ezz_error": m["abs_mean_ezz_error"], "displacement_rms_mm": m["displacement_rms_mm"],
            "inverted": m["inverted"], "hausdorff_percent": result.summary["surface_error"]["hausdorff_percent"],
            "ei_offset_HU": info.get("ei_offset_HU"), "ei_offset_suggested_HU": info.get("ei_offset_suggested_HU"),
            "wall_s": wall}


def write_report(path: Path, header: dict, rows: list[dict]) -> None:
    lines = ["# The image step on perturbed CT pairs", "",
             f"Date: {header['date']}. Machine: {header['machine']}.", f"Command: `{header['command']}`.", "",
             "Truth: the phantom's (unperturbed). `offset fit`: `--fit-hu-offset` (the EI HU offset fitted with "
             "the displacements) or the default without it; `suggested offset`: what the fit would take at its "
             "end (`ei_offset_suggested_HU`, warned about beyond 10 HU). Bars of issue 8: r(ε_zz) ≥ 0.8, "
             "RMS(J) ≤ 0.05, |mean ε_zz error| ≤ 0.01.", "",
             "| seed | perturbation | offset fit | fitted offset (HU) | suggested offset (HU) | r(ε_zz) | RMS(J) | "
             "mean J error | \\|mean ε_zz error\\| | disp RMS (mm) | HD % | inverted | wall s |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for row in rows:
        offset = "–" if row["ei_offset_HU"] is None else f"{row['ei_offset_HU']:+.1f}"
        lines.append(f"| {row['seed']} | {row['perturbation']} | {'yes' if row['fit_offset'] else 'no'} | {offset} | "
                     f"{row['ei_offset_suggested_HU']:+.1f} | "
                     f"{row['r_ezz']:.3f} | {row['rms_J']:.4f} | {row['mean_J_error']:+.4f} | "
                     f"{row['abs_mean_ezz_error']:.4f} | {row['displacement_rms_mm']:.3f} | "
                     f"{row['hausdorff_percent']:.2f} | {row['inverted']} | {row['wall_s']:.1f} |")
    path.write_text("\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0", help="comma-separated phantom seeds (default 0)")
    parser.add_argument("--perturbations", default=",".join(PERTURBATIONS),
                        help=f"comma-separated subset of: {', '.join(PERTURBATIONS)}")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results", help="output folder")
    args = parser.parse_args(argv)
    names = [p.strip() for p in args.perturbations.split(",") if p.strip()]
    unknown = [p for p in names if p not in PERTURBATIONS]
    if unknown:
        parser.error(f"unknown perturbation(s) {unknown}")
    m = machine_info.machine()
    header = {"date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
              "machine": f"{m['platform']}, {m['cpu']}, {m['cpu_count']} logical cores, Python {m['python']}",
              "command": " ".join(shlex.quote(a) for a in [".venv/bin/python", "benchmarks/image_robustness.py",
                                                           *(argv if argv is not None else sys.argv[1:])])}
    rows = []
    for seed in (int(s) for s in args.seeds.split(",")):
        case = phantom.make_phantom(seed=seed)
        for name in names:
            perturbed = PERTURBATIONS[name](case)
            for fit_offset in (True, False):
                row = {"seed": seed, "perturbation": name, "fit_offset": fit_offset,
                       **run_one(case, perturbed, fit_offset)}
                rows.append(row)
                print(f"seed {seed} {name:11s} offset fit {'on ' if fit_offset else 'off'}: r {row['r_ezz']:.3f} "
                      f"RMS(J) {row['rms_J']:.4f} mean J err {row['mean_J_error']:+.4f} "
                      f"offset {row['ei_offset_HU'] if row['ei_offset_HU'] is not None else '-'}", flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    write_report(args.out / "image_robustness.md", header, rows)
    (args.out / "image_robustness.json").write_text(json.dumps({**header, "rows": rows}, indent=1))
    print(f"wrote {args.out / 'image_robustness.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
