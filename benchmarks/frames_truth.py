"""FE frames against the phantom's intermediate truth (issue 28).

For each phantom seed, phases at volume fractions 0.25, 0.5, 0.75 on the phantom's breathing path
(diaphragm first, rib cage later: not a scaling of the EE -> EI map) and EI; ``pipeline.register``
with ``frames=4`` (fractions k/4) for the image step and the masks-only default (pressure field).
Each frame k is measured against the truth of the phase of the same volume fraction inside the EE
lung (its voxels inside the mesh, as the demo measures): displacement RMS (mm), r(eps_zz), RMS(J - J_true), and the predicted surface against the
phase's mask (mean and Hausdorff distance, mm). ``scaled truth`` is the EI truth scaled to the
same volume (the best a path that scales the EE -> EI map can do), measured the same way: the part
of the error a model's path cannot remove.

Usage: ``.venv/bin/python benchmarks/frames_truth.py [--seeds 0 1 2] [--out benchmarks/results]``
"""

from __future__ import annotations

import argparse
import datetime
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np
from scipy.optimize import brentq

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

import machine_info  # noqa: E402

from LungFERegLib import accuracy, distance, phantom, pipeline, resample, surfaces  # noqa: E402
from LungFERegLib.pipeline import RegistrationOptions  # noqa: E402
from LungFERegLib.strain import jacobian  # noqa: E402

PHASES = (0.25, 0.5, 0.75, 1.0)
METHODS = {"image": dict(fine="image"), "pressure-field (masks only)": dict(fine="pressure-field")}


def measure(u_grid, strain, case, phase, mesh=None, u_nodes=None, boundary=None, facets=None, inside=None) -> dict:
    """Against the phase's truth over the EE lung voxels (those inside the mesh, when given)."""
    mask = case.ee_mask if inside is None else case.ee_mask & inside
    disp = accuracy.displacement_accuracy(u_grid, phase.truth_displacement, mask)
    acc = accuracy.strain_accuracy(strain, phase.truth_strain, mask)
    row = {"disp_rms_mm": disp["rms_mm"], "r_zz": acc["zz"]["pearson_r"], "rms_J": acc["J"]["rms_error"]}
    if mesh is not None:
        points, triangles = surfaces.mask_surface(phase.mask, case.geometry, size_mm=min(case.geometry.spacing))
        errors = distance.surface_errors((mesh.points + u_nodes)[boundary], points, triangles,
                                         pred_triangles=np.searchsorted(boundary, facets),
                                         characteristic_length_mm=float(np.ptp(mesh.points[:, 2])))
        row.update(surface_mean_mm=errors["mean_mm"], surface_hd_mm=errors["hausdorff_mm"])
    return row


def scaled_truth(case, phase) -> dict:
    """The EI truth scaled by the factor giving the phase's mean J over the EE lung."""
    centres = case.geometry.voxel_centres_lps().reshape(-1, 3)[case.ee_mask.ravel()]
    gradient = phantom.truth_gradient_at(centres, case.parameters)
    target = phase.truth_strain["J"][case.ee_mask].mean()
    c = 1.0 if phase.volume_fraction == 1.0 else brentq(lambda c: jacobian(c * gradient).mean() - target, 0, 1)
    u = c * case.truth_displacement
    grad = c * gradient
    strain = {"zz": np.zeros(case.ee_mask.shape), "J": np.zeros(case.ee_mask.shape)}
    strain["zz"][case.ee_mask] = grad[:, 2, 2]
    strain["J"][case.ee_mask] = jacobian(grad)
    return measure(u, strain, case, phase)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    rows = []
    for seed in args.seeds:
        case = phantom.make_phantom(seed=seed, phases=PHASES)
        for k, phase in enumerate(case.phases, start=1):
            rows.append({"seed": seed, "method": "scaled truth", "volume_fraction": phase.volume_fraction,
                         **scaled_truth(case, phase)})
        for method, options in METHODS.items():
            t0 = time.perf_counter()
            result = pipeline.register(case.ee_mask, case.geometry, case.ei_mask, case.geometry,
                                       RegistrationOptions(frames=len(PHASES), **options), fixed_mask=case.fixed_mask,
                                       ee_ct=case.ee_ct, ei_ct=case.ei_ct)
            seconds = time.perf_counter() - t0
            mesh = result.ee_mesh
            for frame, phase in zip(result.frames, case.phases):
                inside, grids, cells = resample.mesh_to_grid(  # the frames' volumes as the pipeline writes them
                    mesh, case.geometry, {"u": frame.displacement}, frame.element_strain,
                    recover_cell_fields=result.summary["options"]["strain_volumes"] == "nodal")
                row = measure(grids["u"], cells, case, phase, mesh, frame.displacement, result.boundary_nodes,
                              result.facets, inside)
                rows.append({"seed": seed, "method": method, "volume_fraction": phase.volume_fraction,
                             "fe_volume_fraction": frame.volume_fraction, "load_fraction": frame.load_fraction,
                             "run_s": seconds, "frames_s": result.timings_s["frames"], **row})
            print(f"seed {seed} {method}: {seconds:.1f} s (frames {result.timings_s['frames']:.2f} s)", flush=True)
    lines = ["# FE frames against the phantom's intermediate truth", "",
             *machine_info.report_lines("frames_truth.py"),
             f"- date: {datetime.date.today()}; the 2 cores were shared with two other engineers' jobs", "",
             "| method | volume fraction | disp RMS mm | r(ε_zz) | RMS(J) | surface mean mm | surface HD mm |",
             "|---|---|---|---|---|---|---|"]
    for method in ("image", "pressure-field (masks only)", "scaled truth"):
        for fraction in PHASES:
            sel = [r for r in rows if r["method"] == method and r["volume_fraction"] == fraction]
            mean = lambda key: np.mean([r[key] for r in sel]) if sel and key in sel[0] else float("nan")
            lines.append(f"| {method} | {fraction:.2f} | {mean('disp_rms_mm'):.3f} | {mean('r_zz'):.3f} | "
                         f"{mean('rms_J'):.3f} | {mean('surface_mean_mm'):.3f} | {mean('surface_hd_mm'):.3f} |")
    lines += ["", f"means over seeds {args.seeds}; `scaled truth` = the EI truth scaled to the phase's volume "
              "(no mesh: surface columns n/a)."]
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "frames_truth.md").write_text("\n".join(lines) + "\n")
    (args.out / "frames_truth.json").write_text(json.dumps(rows, indent=1))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
