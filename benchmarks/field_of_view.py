"""Lungs cut by the field of view (issue 31): the fit that leaves the caps out against the fit that
matches them as lung surface (``pipeline.register(_match_cut=True)``, the behaviour before), both
against a known truth.

Cases:

- ``phantom``: the phantom (seed 0, 0.6 mm voxels, 2 mm mesh) with its EI grid cropped from below
  at several slices (the diaphragm descends past the EI scan's last slice), and separately its EE
  grid; the pressure field (the masks-only default) and the hyperelastic step; the truth is the
  phantom's analytic map.
- ``popi``: the POPI lung mask (``../shared/data/popi``, 512 x 512 x 141, its base 3 mm above the
  bottom of the field of view) as the EE lung, and an EI lung made by a diaphragm-led analytic
  map (``popi_displacement``: the base descends ``--popi-descent`` mm, 15 (quiet breathing) and 30
  (a deep breath) by default, the lower chest widens by 4 %) on the same grid, so cut by its last
  slice; for reference the same EI lung on the grid extended down, which holds all of it. The
  default run (pressure field, automatic mesh size).

Measured: the RMS error of the displacement against the truth at the EE mesh nodes near the cut
(those whose true EI position, for an EI cut, or EE position, for an EE cut, lies less than
``--near`` mm above the cut plane or below it), its mean along z (positive: the lung is held up),
the RMS over every node, and the surface error over the real surface and over the whole.

Usage: ``.venv/bin/python benchmarks/field_of_view.py [--cases phantom,popi] [--out benchmarks/results]``
Writes field_of_view.md and .json there.
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from LungFERegLib import io, phantom, pipeline  # noqa: E402
from LungFERegLib.geometry import ImageGeometry  # noqa: E402
import machine_info  # noqa: E402

PHANTOM_EI_CROPS = (14, 17, 20, 24, 28)  # first kept slice; the EI lung starts at 10, the EE lung at 20
PHANTOM_EE_CROPS = (22, 26, 30)
POPI_WIDENING = 0.04


def cropped(mask: np.ndarray, geometry: ImageGeometry, first_k: int) -> tuple[np.ndarray, ImageGeometry]:
    """The mask (k, j, i) and its grid without the slices k < first_k (LPS)."""
    origin = geometry.index_to_lps(np.array([[0.0, 0.0, first_k]]))[0]
    return mask[first_k:], ImageGeometry((geometry.size[0], geometry.size[1], geometry.size[2] - first_k),
                                         geometry.spacing, tuple(origin), geometry.direction)


def near_cut(result: pipeline.RegistrationResult, truth: np.ndarray, plane_z: float, near_mm: float,
             ei_cut: bool) -> dict:
    """Displacement error (mm) against truth (n, 3) at the mesh nodes: near the cut plane (z, LPS
    mm; nodes whose true EI z, or EE z, is below plane_z + near_mm) and everywhere."""
    points = result.ee_mesh.points
    z = points[:, 2] + (truth[:, 2] if ei_cut else 0.0)
    near = z < plane_z + near_mm
    error = result.displacement - truth
    errors = result.summary["surface_error"]
    return {"near_nodes": int(near.sum()), "near_rms_mm": float(np.sqrt(np.mean(np.sum(error[near] ** 2, axis=1)))),
            "near_dz_mm": float(error[near, 2].mean()), "rms_mm": float(np.sqrt(np.mean(np.sum(error**2, axis=1)))),
            "hd_real_percent": errors["hausdorff_percent"], "hd_whole_percent": errors["whole_surface"]["hausdorff_percent"],
            "mean_real_mm": errors["mean_mm"], "mean_whole_mm": errors["whole_surface"]["mean_mm"],
            "cut_fraction": max(result.summary["field_of_view"][lung]["cut_fraction"] for lung in ("ee", "ei"))}


def timed(function, *args, **kwargs):
    start = time.perf_counter()
    value = function(*args, **kwargs)
    return value, round(time.perf_counter() - start, 1)


def phantom_rows(near_mm: float) -> list[dict]:
    case = phantom.make_phantom(seed=0)
    g = case.geometry
    lowest = {lung: int(np.flatnonzero(mask.any(axis=(1, 2))).min())
              for lung, mask in (("EI", case.ei_mask), ("EE", case.ee_mask))}
    rows = []
    for fine in ("pressure-field", "hyperelastic"):
        options = pipeline.RegistrationOptions(mesh_size_mm=2.0, fine=fine)
        uncut = pipeline.register(case.ee_mask, g, case.ei_mask, g, options, fixed_mask=case.fixed_mask,
                                  fixed_geometry=g)
        uncut_truth = phantom.truth_displacement_at(uncut.ee_mesh.points, case.parameters["map"])
        jobs = [("EI", k) for k in PHANTOM_EI_CROPS] + [("EE", k) for k in PHANTOM_EE_CROPS]
        for lung, first in jobs:
            ee, ei = (case.ee_mask, g), (case.ei_mask, g)
            if lung == "EI":
                ei = cropped(case.ei_mask, g, first)
            else:
                ee = cropped(case.ee_mask, g, first)
            plane_z, base_z = (float(z) for z in g.index_to_lps(np.array([[0.0, 0.0, first - 0.5],
                                                                         [0.0, 0.0, lowest[lung] - 0.5]]))[:, 2])
            row = {"case": "phantom", "fine": fine, "cut": lung, "first_slice": first,
                   "cut_above_lung_base_mm": round(plane_z - base_z, 1),
                   "uncut": near_cut(uncut, uncut_truth, plane_z, near_mm, lung == "EI")}
            for label, match in (("excluded", False), ("matched", True)):
                result, seconds = timed(pipeline.register, *ee, *ei, options, fixed_mask=case.fixed_mask,
                                        fixed_geometry=g, reference_geometry=g, _match_cut=match)
                truth = phantom.truth_displacement_at(result.ee_mesh.points, case.parameters["map"])
                row[label] = {**near_cut(result, truth, plane_z, near_mm, lung == "EI"), "seconds": seconds}
            print(f"phantom {fine} {lung} from slice {first}: near-cut RMS {row['excluded']['near_rms_mm']:.2f} "
                  f"(matched {row['matched']['near_rms_mm']:.2f}) mm", flush=True)
            rows.append(row)
    return rows


def popi_displacement(points: np.ndarray, base_z: float, apex_z: float, centre_xy: np.ndarray,
                      descent_mm: float) -> np.ndarray:
    """The diaphragm-led map (LPS mm) at EE points (n, 3): the lower lung descends up to
    descent_mm and widens by up to POPI_WIDENING, both fading upward with a logistic weight
    (mid point at 35 % of the height, width 15 % of it); smooth and invertible (|grad u| < 0.3
    for descents up to 30 mm on POPI's 240 mm lung, so the fixed-point inversion contracts)."""
    height = apex_z - base_z
    weight = 1.0 / (1.0 + np.exp((points[:, 2] - (base_z + 0.35 * height)) / (0.15 * height)))
    u = np.zeros_like(points)
    u[:, :2] = POPI_WIDENING * (points[:, :2] - centre_xy) * weight[:, None]
    u[:, 2] = -descent_mm * weight
    return u


def popi_rows(popi: Path, near_mm: float, descent_mm: float) -> list[dict]:
    mask, g = io.read_mask(popi / "popi_phase00_lung_mask.nii.gz")
    k, j, i = np.nonzero(mask)
    voxels = g.index_to_lps(np.stack([i, j, k], 1)[:: 50].astype(float))
    base_z, apex_z = float(voxels[:, 2].min()), float(voxels[:, 2].max())
    centre = voxels[:, :2].mean(axis=0)
    extra = int(np.ceil(1.2 * descent_mm / g.spacing[2]))  # slices added below: room for the descent
    extended = ImageGeometry((g.size[0], g.size[1], g.size[2] + extra), g.spacing,
                             tuple(g.index_to_lps(np.array([[0.0, 0.0, -extra]]))[0]), g.direction)
    # the EI mask on the extended grid: each voxel centre x is in the EI lung when X(x) (x = X + u(X),
    # by fixed-point iterations) is in the EE lung; only the box the lung can reach, slab by slab
    ei = np.zeros(extended.array_shape, dtype=bool)
    lo = np.array([i.min(), j.min()]) - 30
    hi = np.array([i.max(), j.max()]) + 31
    jj, ii = np.meshgrid(np.arange(max(lo[1], 0), min(hi[1], g.size[1])),
                         np.arange(max(lo[0], 0), min(hi[0], g.size[0])), indexing="ij")
    for k0 in range(0, extended.size[2], 8):
        ks = np.arange(k0, min(k0 + 8, extended.size[2]))
        ijk = np.stack([np.broadcast_to(ii, (len(ks),) + ii.shape), np.broadcast_to(jj, (len(ks),) + ii.shape),
                        np.broadcast_to(ks[:, None, None], (len(ks),) + ii.shape)], -1).reshape(-1, 3)
        x = extended.index_to_lps(ijk.astype(float))
        X = x.copy()
        for _ in range(30):
            X = x - popi_displacement(X, base_z, apex_z, centre, descent_mm)
        inside = g.nearest_voxel_values(mask.astype(np.uint8), X, outside=0) > 0
        ei[ijk[inside, 2], ijk[inside, 1], ijk[inside, 0]] = True
    assert not ei[0].any(), "the extended grid must hold the whole EI lung"
    ei_cut, ei_cut_geometry = cropped(ei, extended, extra)
    plane_z, ei_base_z = (float(z) for z in extended.index_to_lps(
        np.array([[0.0, 0.0, extra - 0.5], [0.0, 0.0, np.flatnonzero(ei.any(axis=(1, 2))).min() - 0.5]]))[:, 2])
    print(f"POPI, descent {descent_mm:g} mm: EI lung {ei.sum()} voxels, {ei[:extra].sum()} of them below the field "
          "of view", flush=True)
    options = pipeline.RegistrationOptions()
    row = {"case": f"popi, descent {descent_mm:g} mm", "fine": "pressure-field", "cut": "EI", "first_slice": 0,
           "cut_above_lung_base_mm": round(plane_z - ei_base_z, 1), "ei_voxels_cut_off": int(ei[:extra].sum()),
           "ei_voxels": int(ei.sum())}
    for label, ei_pair, match in (("uncut", (ei, extended), False), ("excluded", (ei_cut, ei_cut_geometry), False),
                                  ("matched", (ei_cut, ei_cut_geometry), True)):
        result, seconds = timed(pipeline.register, mask, g, *ei_pair, options, _match_cut=match)
        truth = popi_displacement(result.ee_mesh.points, base_z, apex_z, centre, descent_mm)
        row[label] = {**near_cut(result, truth, plane_z, near_mm, True), "seconds": seconds,
                      "tets": result.ee_mesh.n_tets}
        print(f"POPI {label}: near-cut RMS {row[label]['near_rms_mm']:.2f} mm, {seconds} s", flush=True)
    return [row]


def write_report(out: Path, rows: list[dict], near: dict) -> None:
    lines = ["# Lungs cut by the field of view: caps left out vs matched", "",
             *machine_info.report_lines("field_of_view.py"), f"- date: {datetime.date.today().isoformat()}",
             f"- near the cut: nodes whose true EI (EI cut) or EE (EE cut) z is within {near} mm above the cut "
             "plane, or below it; dz: mean error of u_z there (positive: held up); RMS: every node", "",
             "| case | step | cut lung | cut plane above that lung's base (mm) | cap % of surface | near-cut RMS mm excluded / "
             "matched | dz mm excluded / matched | RMS mm excluded / matched | HD % real / whole (excluded) | "
             "HD % real / whole (matched) | uncut near RMS mm | s |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for row in rows:
        e, m = row["excluded"], row["matched"]
        uncut = row.get("uncut", {}).get("near_rms_mm")
        lines.append(f"| {row['case']} | {row['fine']} | {row['cut']} | {row['cut_above_lung_base_mm']} | "
                     f"{100 * e['cut_fraction']:.1f} | {e['near_rms_mm']:.2f} / {m['near_rms_mm']:.2f} | "
                     f"{e['near_dz_mm']:+.2f} / {m['near_dz_mm']:+.2f} | {e['rms_mm']:.2f} / {m['rms_mm']:.2f} | "
                     f"{e['hd_real_percent']:.2f} / {e['hd_whole_percent']:.2f} | "
                     f"{m['hd_real_percent']:.2f} / {m['hd_whole_percent']:.2f} | "
                     f"{'' if uncut is None else f'{uncut:.2f}'} | {e['seconds']} |")
    (out / "field_of_view.md").write_text("\n".join(lines) + "\n")
    (out / "field_of_view.json").write_text(json.dumps({"machine": machine_info.machine(), "rows": rows}, indent=2))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", default="phantom,popi", help="comma-separated: phantom, popi")
    parser.add_argument("--popi", type=Path, default=REPO.parent / "shared" / "data" / "popi")
    parser.add_argument("--popi-descent", default="15,30", help="comma-separated diaphragm descents, mm")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results", help="output folder")
    args = parser.parse_args(argv)
    cases = args.cases.split(",")
    rows = []
    if "phantom" in cases:
        rows += phantom_rows(6.0)
    if "popi" in cases:
        if (args.popi / "popi_phase00_lung_mask.nii.gz").exists():
            rows += [row for descent in args.popi_descent.split(",")
                     for row in popi_rows(args.popi, 10.0, float(descent))]
        else:
            print(f"SKIP popi: {args.popi} has no popi_phase00_lung_mask.nii.gz", flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    write_report(args.out, rows, "6 (phantom) / 10 (POPI)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
