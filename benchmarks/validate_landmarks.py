"""Landmark constraints on the real DIR-Lab COPD masks, scored on held-out landmarks (issue 29).

For each COPD case (300 expert pairs; expiration = EE, inspiration = EI) and each count n of
constraint points (default 10, 30, 150) and seed: n random pairs whose EE point lies in the EE mask
are written as landmark CSV files (LPS) and given to ``lungfereg run`` (``runner.run_case`` with
``--landmarks-ee/--landmarks-ei``); the TRE is measured on the other pairs only, never on a point
used in the fit. Next to it, on the same held-out pairs: the unconstrained fit of the same options,
identity, and a thin-plate spline through the same constraint points alone (scipy
``RBFInterpolator``, kernel thin_plate_spline, displacement Y - X interpolated at X; the baseline a
user could run without any FE model). The FE displacement is sampled trilinearly from the run's
``displacement.nii.gz`` as in ``validate_real.py``.

Usage: ``.venv/bin/python benchmarks/validate_landmarks.py [--data ../shared/data] [--cases 1,2,3]
[--counts 10,30,150] [--seeds 0,1,2] [--fine hyperelastic] [--hilum fixed] [--weight W] [--radius MM]
[--mesher stuffing|gmsh --surface-mesh-size MM --far-power P] [--out DIR] [--reuse] [--report PATH.md]``.
Writes benchmarks/results/validate_landmarks.md and .json (``--report``: elsewhere), after every fit
(marked partial until the last). Run in parts (e.g. one process per case on several cores), then
``--merge PART.json ...`` writes one report of their cases (the same options required; marked
partial unless every case has every count with every seed).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import shlex
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from scipy.interpolate import RBFInterpolator  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))
import machine_info  # noqa: E402
from validate_real import fe_mapping, inside_mask, landmarks_world  # noqa: E402

from LungFERegLib import runner  # noqa: E402
from LungFERegLib.io import InputError, atomic_file, read_mask  # noqa: E402
from LungFERegLib.landmarks import DEFAULT_LANDMARK_WEIGHT  # noqa: E402
from LungFERegLib.pipeline import RegistrationOptions  # noqa: E402


def write_points(path: Path, points: np.ndarray, labels: np.ndarray) -> Path:
    """A landmark CSV (header x,y,z,label; LPS mm)."""
    rows = ["x,y,z,label"] + [f"{p[0]:.6f},{p[1]:.6f},{p[2]:.6f},{int(label)}" for p, label in zip(points, labels)]
    path.write_text("\n".join(rows) + "\n")
    return path


def tps_mapping(X: np.ndarray, Y: np.ndarray, points: np.ndarray) -> np.ndarray:
    """points + the thin-plate spline through the displacements Y - X at X (LPS mm)."""
    return points + RBFInterpolator(X, Y - X, kernel="thin_plate_spline")(points)


def mean_tre(mapped: np.ndarray, target: np.ndarray) -> float:
    return float(np.linalg.norm(mapped - target, axis=1).mean())


def run_fit(ee: Path, ei: Path, out: Path, options: RegistrationOptions, landmarks: tuple[Path, Path] | None) -> dict:
    inputs = runner.CaseInputs(ee, ei, **({} if landmarks is None else {"landmarks_ee": landmarks[0],
                                                                          "landmarks_ei": landmarks[1]}))
    t0 = time.perf_counter()
    try:
        result = runner.run_case(inputs, out, options, overwrite=True)
    except InputError as exc:  # e.g. folded elements: a failed run is a result too
        return {"wall_s": round(time.perf_counter() - t0, 1), "error": str(exc), "hausdorff_percent": float("nan"),
                "landmarks": None, "inverted": None}
    return {"wall_s": round(time.perf_counter() - t0, 1), "hausdorff_percent": result.summary["surface_error"]["hausdorff_percent"],
            "landmarks": result.summary.get("landmarks"), "inverted": result.summary["mesh"]["inverted_elements"]}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data")
    parser.add_argument("--cases", default="1,2,3")
    parser.add_argument("--counts", default="10,30,150")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--fine", default="hyperelastic")
    parser.add_argument("--hilum", default="fixed")
    parser.add_argument("--weight", type=float, default=DEFAULT_LANDMARK_WEIGHT)
    parser.add_argument("--radius", type=float, default=None, help="mm (default: the library's, 5 %% of the lung height)")
    parser.add_argument("--mesher", default="stuffing")
    parser.add_argument("--surface-mesh-size", type=float, default=None)
    parser.add_argument("--far-power", type=float, default=0.0)
    parser.add_argument("--out", type=Path, default=Path("/tmp/lungfereg_validate_landmarks"))
    parser.add_argument("--reuse", action="store_true", help="reuse the unconstrained fits already in --out")
    parser.add_argument("--report", type=Path, default=REPO / "benchmarks" / "results" / "validate_landmarks.md")
    parser.add_argument("--merge", type=Path, nargs="+", help="the JSON records of runs in parts: one report of them")
    args = parser.parse_args()
    if args.merge:
        return merge_records(args.merge, args.report)
    options = RegistrationOptions(fine=args.fine, hilum=args.hilum, landmark_weight=args.weight,
                                  landmark_radius_mm=args.radius, mesher=args.mesher,
                                  surface_mesh_size_mm=args.surface_mesh_size,
                                  hyperelastic_far_power=args.far_power).validated()
    counts = [int(c) for c in args.counts.split(",")]
    seeds = [int(s) for s in args.seeds.split(",")]
    record = {"command": "python benchmarks/validate_landmarks.py " + " ".join(shlex.quote(a) for a in sys.argv[1:]),
              "machine": machine_info.machine(), "date": datetime.date.today().isoformat(),
              "options": {"fine": args.fine, "hilum": args.hilum, "landmark_weight": args.weight,
                          "landmark_radius_mm": args.radius,
                          "mesher": args.mesher, "surface_mesh_size_mm": args.surface_mesh_size,
                          "far_power": args.far_power}, "cases": {}}
    for number in (int(c) for c in args.cases.split(",")):
        ee = args.data / "copd" / f"case_{number:02d}_exp_mask.nii.gz"
        ei = args.data / "copd" / f"case_{number:02d}_insp_mask.nii.gz"
        X, Y, ijk = landmarks_world(args.data, number)
        mask, _ = read_mask(ee)
        usable = np.flatnonzero(inside_mask(mask, ijk))  # EE points in the EE mask (about 99 %)
        case_out = args.out / f"copd{number}"
        case_out.mkdir(parents=True, exist_ok=True)
        plain_record = case_out / "unconstrained" / "validation_run.json"
        if args.reuse and plain_record.exists():  # the unconstrained fit of these options, run before
            plain = json.loads(plain_record.read_text())
        else:
            plain = run_fit(ee, ei, case_out / "unconstrained", options, None)
            plain_record.write_text(json.dumps(plain))
        plain_mapped = fe_mapping(case_out / "unconstrained", X)
        rows = []
        for n in counts:
            for seed in seeds:
                chosen = np.sort(np.random.default_rng(1000 * number + 10 * n + seed).choice(usable, n, replace=False))
                held = np.setdiff1d(np.arange(len(X)), chosen)
                files = (write_points(case_out / f"ee_{n}_{seed}.csv", X[chosen], chosen),
                         write_points(case_out / f"ei_{n}_{seed}.csv", Y[chosen], chosen))
                out = case_out / f"n{n}_s{seed}"
                fit = run_fit(ee, ei, out, options, files)
                row = {"n": n, "seed": seed, "held_out": int(len(held)),
                       "tre_identity": mean_tre(X[held], Y[held]), "tre_unconstrained": mean_tre(plain_mapped[held], Y[held]),
                       "tre_landmarks": mean_tre(fe_mapping(out, X[held]), Y[held]) if "error" not in fit else float("nan"),
                       "tre_tps": mean_tre(tps_mapping(X[chosen], Y[chosen], X[held]), Y[held]), **fit}
                rows.append(row)
                print(f"copd{number} n={n} seed={seed}: held-out TRE identity {row['tre_identity']:.2f}, unconstrained "
                      f"{row['tre_unconstrained']:.2f}, landmarks {row['tre_landmarks']:.2f}, TPS {row['tre_tps']:.2f} mm; "
                      f"HD {fit['hausdorff_percent']:.2f} % ({plain['hausdorff_percent']:.2f} unconstrained), "
                      f"{fit['wall_s']} s", flush=True)
                record["cases"][f"copd{number}"] = {"unconstrained": plain, "usable_landmarks": int(len(usable)),
                                                    "rows": rows}
                write_report(record, args.report, partial=True)  # a record of every fit so far
    write_report(record, args.report)
    return 0


def merge_records(paths: list[Path], report: Path) -> int:
    """One report of the cases of several records (runs in parts) of the same options, partial
    unless every case has every count with every seed."""
    records = [json.loads(path.read_text()) for path in paths]
    if any(r["options"] != records[0]["options"] for r in records):
        raise SystemExit("--merge: the records were run with different options: "
                         + "; ".join(f"{p}: {r['options']}" for p, r in zip(paths, records)))
    merged = dict(records[0], command="; ".join(r["command"] for r in records), cases={})
    for r in records:  # a case run in several parts keeps every part's fits (one per count and seed)
        for case, data in r["cases"].items():
            if case not in merged["cases"]:
                merged["cases"][case] = dict(data, rows=list(data["rows"]))
                continue
            done = {(row["n"], row["seed"]) for row in merged["cases"][case]["rows"]}
            merged["cases"][case]["rows"] += [row for row in data["rows"] if (row["n"], row["seed"]) not in done]
    # complete when every case has every count with every seed of the parts (a part may be stopped early
    # once another part has run its remaining fits); else the report says it is partial
    counts = {row["n"] for data in merged["cases"].values() for row in data["rows"]}
    seeds = {row["seed"] for data in merged["cases"].values() for row in data["rows"]}
    complete = all({(row["n"], row["seed"]) for row in data["rows"]} >= {(n, s) for n in counts for s in seeds}
                   for data in merged["cases"].values())
    write_report(merged, report, partial=not complete)
    return 0


def write_report(record: dict, path: Path, partial: bool = False) -> None:
    """The markdown tables (means over seeds, then each seed) and the JSON beside it; partial: the
    run has not finished (said in both)."""
    record["partial"] = partial
    lines = [f"# Landmark constraints, held-out TRE ({record['date']})", "",
             *(["**Partial: the run (or a part of it) did not finish; these are the fits it did.**", ""]
               if partial else []),
             f"`{record['command']}`", "", f"machine: {record['machine']}", "", f"options: {record['options']}", "",
             "Mean TRE (mm) over the landmarks NOT used in the fit, mean over seeds; HD: Hausdorff distance of the "
             "constrained fit (unconstrained in brackets).", "",
             "| case | n | seeds | identity | unconstrained | with landmarks | change | thin-plate spline | HD % | s |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    keys = ("tre_identity", "tre_unconstrained", "tre_landmarks", "tre_tps", "hausdorff_percent", "wall_s")
    for case, data in record["cases"].items():
        for n in sorted({r["n"] for r in data["rows"]}):
            rows = [r for r in data["rows"] if r["n"] == n]
            mean = {key: float(np.mean([r[key] for r in rows])) for key in keys}
            change = 100 * (mean["tre_landmarks"] / mean["tre_unconstrained"] - 1)
            lines.append(f"| {case} | {n} | {len(rows)} | {mean['tre_identity']:.2f} | {mean['tre_unconstrained']:.2f} | "
                         f"**{mean['tre_landmarks']:.2f}** | {change:+.0f} % | {mean['tre_tps']:.2f} | "
                         f"{mean['hausdorff_percent']:.2f} ({data['unconstrained']['hausdorff_percent']:.2f}) | "
                         f"{mean['wall_s']:.0f} |")
    lines += ["", "Each fit: held-out TRE with landmarks / thin-plate spline (mm), the better in bold.", "",
              "| case | n | seed | FE | TPS | HD % | inverted | s |", "|---|---|---|---|---|---|---|---|"]
    wins = total = 0
    for case, data in record["cases"].items():
        for r in sorted(data["rows"], key=lambda r: (r["n"], r["seed"])):
            fe, tps = r["tre_landmarks"], r["tre_tps"]
            wins, total = wins + (fe < tps), total + 1
            lines.append(f"| {case} | {r['n']} | {r['seed']} | {'**%.2f**' % fe if fe < tps else '%.2f' % fe} | "
                         f"{'**%.2f**' % tps if tps <= fe else '%.2f' % tps} | {r['hausdorff_percent']:.2f} | "
                         f"{r['inverted']} | {r['wall_s']:.0f} |")
    lines += ["", f"The FE fit is below the spline in {wins} of {total} fits."]
    path.parent.mkdir(parents=True, exist_ok=True)
    for target, text in ((path, "\n".join(lines) + "\n"), (path.with_suffix(".json"), json.dumps(record, indent=1))):
        with atomic_file(target) as tmp:  # whole files only
            Path(tmp).write_text(text)
    if not partial:
        print("\n".join(lines))


if __name__ == "__main__":
    sys.exit(main())
