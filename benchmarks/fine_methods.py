"""The same accuracy table for every ``--fine`` method (issue 4), with reference rows (issue 8).

For every phantom (seed x grid direction) and fine method this runs ``pipeline.register`` with the
phantom's fixed (hilum) mask, the EE grid as reference grid, the CT pair for ``image`` and
``allow_inverted=True`` (so that every method reports), and measures against the analytic truth:

- surface: node-set Hausdorff (mm and % of the EE lung height, paper eq. 3), HD95 and mean
  point-to-surface distance (``distance.surface_errors``), all on the predicted EI boundary;
- mesh: inverted elements (J <= 0) and the range of J over the tets;
- interior, over the EE lung voxels inside the mesh (``grid_lung_mask & ee_mask``, as ``lungfereg
  demo``): Pearson r(eps_zz), |mean eps_zz error|, RMS(J - J_true) (``accuracy.strain_accuracy``)
  and displacement RMS (``accuracy.displacement_accuracy``);
- fine-fit time and total time of ``register``.

Reference rows per phantom, on the same mesh:

- ORACLE: the FE interior given the TRUE surface displacement (truth prescribed on every boundary
  node, K solved by ``fem.make_solver``); the best any surface-only fine step can do;
- FLOOR: the P1 interpolation of the truth (nodal truth, element strain by
  ``fem.displacement_gradient``); the floor of every metric on this mesh.

NiftyReg rows are read from ``benchmarks/results/niftyreg.json`` when it exists (marked with the
phantom it was measured on; not re-run here).

Error analysis (``diagnostics`` in the JSON, summarised in the Markdown): the boundary error
u_fit - u_true at the boundary nodes split into its normal and tangential parts (EE outward vertex
normals) per region; interior error by depth below the EE surface and by height; and an
attribution: for the surface-only methods the interior is the FE extension of the boundary values
(tractions load boundary nodes only), so the interior error splits exactly into the oracle's error
plus the FE extension of the normal and of the tangential boundary error, each solved separately.

Usage::

    .venv/bin/python benchmarks/fine_methods.py                       # seeds 0,1,2 on lps + seed 0 oblique
    .venv/bin/python benchmarks/fine_methods.py --seeds 0 --directions lps --methods none,springs
    .venv/bin/python benchmarks/fine_methods.py --cases 0:lps,0:oblique --mesh-size 1.2 --out /tmp/fm

``--seeds`` x ``--directions`` gives the product of the two; ``--cases SEED:DIR,...`` an explicit
list; with neither, the default set above. ``--time-cap MIN`` stops starting new runs after that many
minutes (the skipped runs are listed in the output).
"""

from __future__ import annotations

import argparse
import datetime
import json
import logging
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from LungFERegLib import accuracy, distance, fem, fit, phantom, pipeline, resample  # noqa: E402,F401
from LungFERegLib.geometry import TENSOR_COMPONENTS  # noqa: E402
from LungFERegLib.mesh import TetMesh  # noqa: E402
from LungFERegLib.regions import DIAPHRAGM, MEDIASTINAL, REGION_NAMES, RIB_CAGE  # noqa: E402
from LungFERegLib.strain import strain_measures  # noqa: E402
from LungFERegLib.surfaces import vertex_normals  # noqa: E402
from method_labels import parse_method  # noqa: E402
import machine_info  # noqa: E402

log = logging.getLogger("fine_methods")

DEFAULT_CASES = ((0, "lps"), (1, "lps"), (2, "lps"), (0, "oblique"))
DEFAULT_METHODS = ("none", "displacement", "springs", "hyperelastic", "pressure-field", "image")
ORACLE, FLOOR = "ORACLE (true surface u, FE interior)", "FLOOR (P1 interpolation of truth)"
#: Issue 4 targets (all methods) and issue 8 targets (the image step). "voxel" = largest spacing.
TARGETS_4 = {"hausdorff_percent": 3.0, "hd95_voxels": 1.0, "abs_mean_ezz_error": 0.02, "r_ezz": 0.6,
             "rms_J": 0.08, "inverted": 0}
TARGETS_8 = {"r_ezz": 0.8, "rms_J": 0.05, "abs_mean_ezz_error": 0.01, "inverted": 0}
DEPTH_BANDS_MM = (0.0, 1.0, 2.0, 3.0, np.inf)  # the phantom lungs are ~12 mm thick
SLOW_FINE_FIT_S = 60.0


# --------------------------------------------------------------------------------------------
# Metrics
# --------------------------------------------------------------------------------------------

def surface_metrics(result: pipeline.RegistrationResult, u: np.ndarray) -> dict:
    """``distance.surface_errors`` of the predicted EI boundary X + u (u (n, 3) LPS mm) against
    the true EI surface of ``result``; the same call as the pipeline's."""
    nodes = result.boundary_nodes
    predicted = result.ee_mesh.points[nodes] + u[nodes]
    errors = distance.surface_errors(
        predicted, result.ei_surface_points, result.ei_surface_triangles,
        pred_triangles=np.searchsorted(nodes, result.facets),
        characteristic_length_mm=result.summary["surface_error"]["characteristic_length_mm"])
    errors.pop("per_node_mm")
    return errors


def element_strain_of(mesh: TetMesh, u: np.ndarray) -> dict[str, np.ndarray]:
    """Per-tet strain measures of nodal u (n, 3) mm (linear strain components, J, principal)."""
    return strain_measures(fem.displacement_gradient(mesh, u))


def interior_fields(mesh: TetMesh, u: np.ndarray, case: phantom.Phantom
                    ) -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray, dict[str, np.ndarray]]:
    """Resample u and its element strain onto the phantom grid as the pipeline does by default
    (``RegistrationOptions.strain_volumes``: since 2026-12-25 the nodal average interpolated).

    Returns (mask (k, j, i) = inside mesh & EE lung, grid strain, grid displacement (k, j, i, 3),
    element strain)."""
    strain = element_strain_of(mesh, u)
    nodal = pipeline.RegistrationOptions().strain_volumes == "nodal"
    inside, points, cells = resample.mesh_to_grid(mesh, case.geometry, {"displacement": u},
                                                  {name: strain[name] for name in (*TENSOR_COMPONENTS, "J")},
                                                  recover_cell_fields=nodal)
    return inside & case.ee_mask, cells, points["displacement"], strain


def interior_metrics(mesh: TetMesh, u: np.ndarray, case: phantom.Phantom) -> dict:
    """Interior accuracy of nodal u (n, 3) against the phantom truth over the EE lung voxels
    inside the mesh: the issue-4 scalars, the full ``strain_accuracy`` and element J statistics."""
    mask, grid_strain, grid_u, strain = interior_fields(mesh, u, case)
    acc = accuracy.strain_accuracy(grid_strain, case.truth_strain, mask)
    disp = accuracy.displacement_accuracy(grid_u, case.truth_displacement, mask)
    return {
        "r_ezz": acc["zz"]["pearson_r"],
        "mean_ezz_error": acc["zz"]["mean_error"],
        "abs_mean_ezz_error": abs(acc["zz"]["mean_error"]),
        "rms_ezz_error": acc["zz"]["rms_error"],
        "rms_J": acc["J"]["rms_error"],
        "r_J": acc["J"]["pearson_r"],
        "mean_J_error": acc["J"]["mean_error"],
        "displacement_rms_mm": disp["rms_mm"],
        "displacement_p95_mm": disp["p95_mm"],
        "inverted": int(np.sum(strain["J"] <= 0)),
        "J_min": float(strain["J"].min()),
        "J_max": float(strain["J"].max()),
        "n_voxels": int(mask.sum()),
        "ee_lung_voxels_covered": float(mask.sum() / max(int(case.ee_mask.sum()), 1)),
        "strain_accuracy": acc,
        "displacement_accuracy": disp,
    }


def band_metrics(mesh: TetMesh, u: np.ndarray, case: phantom.Phantom, depth_mm: np.ndarray,
                 height_third: np.ndarray) -> dict:
    """Interior error of u by depth below the EE lung surface (mm bands) and by height third
    (0 base, 1 middle, 2 apex): voxel count, r(eps_zz), mean and RMS eps_zz error, RMS(J)."""
    mask, grid_strain, _, _ = interior_fields(mesh, u, case)
    e_zz = grid_strain["zz"] - case.truth_strain["zz"]
    e_j = grid_strain["J"] - case.truth_strain["J"]

    def stats(sel: np.ndarray) -> dict:
        sel = sel & mask
        if sel.sum() < 10:
            return {"n_voxels": int(sel.sum())}
        return {"n_voxels": int(sel.sum()),
                "r_ezz": accuracy.pearson_r(grid_strain["zz"][sel], case.truth_strain["zz"][sel]),
                "mean_ezz_error": float(e_zz[sel].mean()), "rms_ezz_error": float(np.sqrt(np.mean(e_zz[sel] ** 2))),
                "rms_J": float(np.sqrt(np.mean(e_j[sel] ** 2)))}

    depth = {f"{lo:g}-{hi:g} mm": stats((depth_mm >= lo) & (depth_mm < hi))
             for lo, hi in zip(DEPTH_BANDS_MM[:-1], DEPTH_BANDS_MM[1:])}
    height = {name: stats(height_third == code) for code, name in enumerate(("base", "middle", "apex"))}
    return {"depth": depth, "height": height}


def boundary_node_regions(result: pipeline.RegistrationResult) -> np.ndarray:
    """Region code of every boundary node (b,), the most frequent label of its facets (fixed wins)."""
    nodes = result.boundary_nodes
    local = np.searchsorted(nodes, result.facets)
    counts = np.zeros((len(nodes), max(REGION_NAMES) + 1), dtype=int)
    np.add.at(counts, (local.ravel(), np.repeat(result.facet_regions, 3)), 1)
    code = counts.argmax(axis=1)
    return np.where(counts[:, 1] > 0, 1, code)  # a node on any fixed facet is fixed


def boundary_split(result: pipeline.RegistrationResult, u: np.ndarray, u_true: np.ndarray,
                   normals: np.ndarray, node_region: np.ndarray) -> dict:
    """RMS (mm) of the boundary-node error u - u_true, split into the part along the EE outward
    normal and the tangential part, over all boundary nodes and per region."""
    nodes = result.boundary_nodes
    error = u[nodes] - u_true[nodes]
    n = normals[nodes]
    normal = np.einsum("ij,ij->i", error, n)
    tangential = np.linalg.norm(error - normal[:, None] * n, axis=1)

    def rms(x: np.ndarray) -> float:
        return float(np.sqrt(np.mean(x**2))) if x.size else float("nan")

    out = {"all": {"n_nodes": int(len(nodes)), "normal_rms_mm": rms(normal), "tangential_rms_mm": rms(tangential),
                   "normal_mean_mm": float(normal.mean())}}
    for code, name in REGION_NAMES.items():
        sel = node_region == code
        if sel.any():
            out[name] = {"n_nodes": int(sel.sum()), "normal_rms_mm": rms(normal[sel]),
                         "tangential_rms_mm": rms(tangential[sel]), "normal_mean_mm": float(normal[sel].mean())}
    return out


def hausdorff_location(result: pipeline.RegistrationResult, u: np.ndarray, node_region: np.ndarray) -> dict:
    """Where the node-set Hausdorff maximum of X + u (u (n, 3) mm) sits: the two directed maxima
    (predicted boundary nodes -> true EI vertices and back), the region code and height (0 = lowest,
    1 = highest point of the EE boundary) of the boundary node involved, and the regions of the worst
    1 % of the true -> predicted distances."""
    nodes = result.boundary_nodes
    predicted = result.ee_mesh.points[nodes] + u[nodes]
    z = result.ee_mesh.points[nodes, 2]
    height = (z - z.min()) / max(float(np.ptp(z)), 1e-12)
    to_true, _ = cKDTree(result.ei_surface_points).query(predicted)
    to_pred, nearest = cKDTree(predicted).query(result.ei_surface_points)
    i, j = int(np.argmax(to_true)), int(np.argmax(to_pred))
    worst = nearest[to_pred >= np.percentile(to_pred, 99)]
    share = np.bincount(node_region[worst], minlength=max(REGION_NAMES) + 1) / len(worst)
    return {"pred_to_true_max_mm": float(to_true[i]), "pred_to_true_region": REGION_NAMES[int(node_region[i])],
            "pred_to_true_height": float(height[i]),
            "true_to_pred_max_mm": float(to_pred[j]), "true_to_pred_region": REGION_NAMES[int(node_region[nearest[j]])],
            "true_to_pred_height": float(height[nearest[j]]),
            "worst_1pct_true_to_pred_region_share": {REGION_NAMES[c]: float(share[c]) for c in REGION_NAMES},
            "worst_1pct_true_to_pred_median_height": float(np.median(height[worst]))}


def short_metrics(interior: dict) -> dict:
    return {k: interior[k] for k in ("r_ezz", "mean_ezz_error", "rms_J", "displacement_rms_mm")}


# --------------------------------------------------------------------------------------------
# One phantom
# --------------------------------------------------------------------------------------------

def run_method(case: phantom.Phantom, method: str, mesh_size: float | None) -> pipeline.RegistrationResult:
    """``pipeline.register`` on one phantom; method: a fine method, optionally with "+shift" or
    "+deform" (``--hilum translate`` / ``deform``) and, for hyperelastic, "+farP"
    (``--hyperelastic-far-power P``), e.g. "hyperelastic+deform+far4"."""
    method, hilum, far_power = parse_method(method)
    options = pipeline.RegistrationOptions(mesh_size_mm=mesh_size, fine=method, allow_inverted=True,
                                           hilum=hilum, hyperelastic_far_power=far_power)
    image = method in ("image", "auto")  # "auto" is "image" when both CTs are given
    return pipeline.register(case.ee_mask, case.geometry, case.ei_mask, case.geometry, options,
                             fixed_mask=case.fixed_mask, reference_geometry=case.geometry,
                             ee_ct=case.ee_ct if image else None, ei_ct=case.ei_ct if image else None)


def method_row(result: pipeline.RegistrationResult, case: phantom.Phantom, wall_s: float) -> dict:
    errors = result.summary["surface_error"]
    interior = interior_metrics(result.ee_mesh, result.displacement, case)
    return {**{k: errors[k] for k in ("hausdorff_mm", "hausdorff_percent", "hd95_mm", "mean_mm")},
            **interior, "fine_fit_s": result.timings_s.get("fine_fit"), "total_s": result.timings_s.get("total"),
            "wall_s": wall_s, "timings_s": result.timings_s,
            "mesh": {"nodes": result.ee_mesh.n_nodes, "tets": result.ee_mesh.n_tets,
                     "size_mm": result.summary["options"]["mesh_size_mm"]},
            "fine_info": result.summary["loads"].get("fine_info", {})}


def boundary_solver(result: pipeline.RegistrationResult, E: float, nu: float):
    """FE solver of the mesh of ``result`` with every boundary node prescribed (K assembled here)."""
    mesh = result.ee_mesh
    stiffness = fem.assemble_stiffness(mesh, E, nu)
    return fem.make_solver(stiffness, fem.node_dofs(result.boundary_nodes), method="auto",
                                 points=mesh.points)


def extend(solver, boundary_values: np.ndarray) -> np.ndarray:
    """FE interior (n, 3) for prescribed displacements on the boundary nodes (the rows of
    boundary_values (n, 3) at boundary nodes are read), no body force."""
    n3 = boundary_values.size
    return solver.solve(np.zeros(n3), prescribed=boundary_values.ravel()).reshape(-1, 3)


def run_phantom(seed: int, direction: str, methods: list[str], mesh_size: float | None, deadline: float,
                progress_log, oracle_nus: tuple[float, ...] = ()) -> dict:
    """All methods, the reference rows and the diagnostics on one phantom (see the module docstring)."""
    t0 = time.perf_counter()
    case = phantom.make_phantom(seed=seed, direction=direction)
    phantom_s = time.perf_counter() - t0
    voxel_mm = float(max(case.geometry.spacing))
    info = {"seed": seed, "direction": direction, "grid": list(case.geometry.size),
            "spacing_mm": list(case.geometry.spacing), "voxel_mm": voxel_mm,
            "ee_lung_voxels": int(case.ee_mask.sum()), "phantom_s": round(phantom_s, 2),
            "volume_ratio": case.parameters["volumes"]["ratio_from_jacobian"],
            "lung_height_mm": case.parameters["lung_height_ee_mm"]}
    progress_log(f"phantom seed {seed} {direction}: grid {case.geometry.size}, {phantom_s:.1f} s")
    rows: dict[str, dict] = {}
    results: dict[str, pipeline.RegistrationResult] = {}
    skipped = []
    for method in methods:
        if time.perf_counter() > deadline:
            skipped.append(method)
            progress_log(f"  {method}: skipped (time cap)")
            continue
        t = time.perf_counter()
        try:
            result = run_method(case, method, mesh_size)
        except Exception as exc:  # a failing method is reported, the benchmark goes on
            rows[method] = {"error": f"{type(exc).__name__}: {exc}"}
            progress_log(f"  {method}: FAILED {exc}")
            continue
        wall = time.perf_counter() - t
        results[method] = result
        rows[method] = method_row(result, case, wall)
        r = rows[method]
        progress_log(f"  {method:>14}: HD {r['hausdorff_percent']:.2f} %  HD95 {r['hd95_mm']:.2f} mm  "
                     f"r(ezz) {r['r_ezz']:.3f}  mean err {r['mean_ezz_error']:+.4f}  RMS(J) {r['rms_J']:.3f}  "
                     f"inv {r['inverted']}  fine {r['fine_fit_s']:.1f} s  total {r['total_s']:.1f} s")
    info["skipped_methods"] = skipped
    if not results:
        return {"phantom": info, "rows": rows, "diagnostics": {}}

    # reference rows and diagnostics on the (method-independent) mesh of the first run
    ref = next(iter(results.values()))
    mesh = ref.ee_mesh
    if not all(np.array_equal(r.ee_mesh.tets, mesh.tets) for r in results.values()):
        log.warning("methods produced different meshes; reference rows use the first")
    E, nu = ref.summary["options"]["E_kPa"], ref.summary["options"]["nu"]
    t = time.perf_counter()
    u_true = phantom.truth_displacement_at(mesh.points, case.parameters)
    solver = boundary_solver(ref, E, nu)
    u_oracle = extend(solver, u_true)
    oracle_s = time.perf_counter() - t
    floor_surface = surface_metrics(ref, u_true)  # oracle and floor share the boundary values
    rows[ORACLE] = {**{k: floor_surface[k] for k in ("hausdorff_mm", "hausdorff_percent", "hd95_mm", "mean_mm")},
                    **interior_metrics(mesh, u_oracle, case), "fine_fit_s": oracle_s, "total_s": None}
    rows[FLOOR] = {**{k: floor_surface[k] for k in ("hausdorff_mm", "hausdorff_percent", "hd95_mm", "mean_mm")},
                   **interior_metrics(mesh, u_true, case), "fine_fit_s": None, "total_s": None}
    progress_log(f"  oracle: r(ezz) {rows[ORACLE]['r_ezz']:.3f} RMS(J) {rows[ORACLE]['rms_J']:.3f}; "
                 f"floor: r(ezz) {rows[FLOOR]['r_ezz']:.3f} RMS(J) {rows[FLOOR]['rms_J']:.3f} ({oracle_s:.1f} s)")

    # --- diagnostics: where the error is
    # normal of the true EI surface at the true image X + u_true of each boundary node: an error
    # along it moves the surface, an error across it slides along the EI surface (invisible to it)
    normals = vertex_normals(mesh.points + u_true, ref.facets)
    node_region = boundary_node_regions(ref)
    depth = ndimage.distance_transform_edt(case.ee_mask, sampling=tuple(case.geometry.spacing)[::-1])
    z = case.geometry.voxel_centres_lps()[..., 2]
    z_lo, z_hi = z[case.ee_mask].min(), z[case.ee_mask].max()
    height = np.clip(((z - z_lo) / (z_hi - z_lo) * 3).astype(int), 0, 2)
    diagnostics = {"oracle_bands": band_metrics(mesh, u_oracle, case, depth, height),
                   "floor_bands": band_metrics(mesh, u_true, case, depth, height),
                   "oracle_poisson_ratio": {f"{nu:g}": short_metrics(rows[ORACLE])},
                   "floor_hausdorff_location": hausdorff_location(ref, u_true, node_region),
                   "methods": {}}
    for other_nu in oracle_nus:
        if time.perf_counter() > deadline:
            break
        other = extend(boundary_solver(ref, E, other_nu), u_true)
        diagnostics["oracle_poisson_ratio"][f"{other_nu:g}"] = short_metrics(interior_metrics(mesh, other, case))
    nodes = ref.boundary_nodes
    for method, result in results.items():
        u = result.displacement
        d = {"boundary_error": boundary_split(ref, u, u_true, normals, node_region),
             "hausdorff_location": hausdorff_location(ref, u, node_region),
             "bands": band_metrics(mesh, u, case, depth, height)}
        # boundary-value attribution: truth + normal part / + tangential part of the error
        error = np.zeros_like(u)
        error[nodes] = u[nodes] - u_true[nodes]
        normal_part = np.zeros_like(u)
        normal_part[nodes] = np.einsum("ij,ij->i", error[nodes], normals[nodes])[:, None] * normals[nodes]
        tangential_part = error - normal_part
        own = extend(solver, u)  # FE extension of the method's own boundary values
        d["interior_is_fe_extension_max_mm"] = float(np.abs(own - u).max())
        d["own_boundary_fe_extension"] = short_metrics(interior_metrics(mesh, own, case))
        d["truth_plus_normal_error"] = short_metrics(interior_metrics(mesh, extend(solver, u_true + normal_part), case))
        d["truth_plus_tangential_error"] = short_metrics(
            interior_metrics(mesh, extend(solver, u_true + tangential_part), case))
        for code in (DIAPHRAGM, RIB_CAGE, MEDIASTINAL):
            part = np.zeros_like(u)
            part[nodes[node_region == code]] = error[nodes[node_region == code]]
            d[f"truth_plus_{REGION_NAMES[code]}_error"] = short_metrics(
                interior_metrics(mesh, extend(solver, u_true + part), case))
        diagnostics["methods"][method] = d
    return {"phantom": info, "rows": rows, "diagnostics": diagnostics}


# --------------------------------------------------------------------------------------------
# NiftyReg rows from the NiftyReg benchmark
# --------------------------------------------------------------------------------------------

def niftyreg_rows(results_dir: Path, current_grid: list[int] | None) -> tuple[dict, str]:
    """reg_f3d rows of benchmarks/results/niftyreg.json in this table's columns, and a note on the
    phantom they were measured on (grid read from niftyreg.md; compared with today's seed-0 grid)."""
    path = results_dir / "niftyreg.json"
    if not path.exists():
        return {}, "benchmarks/results/niftyreg.json not found: no NiftyReg rows"
    data = json.loads(path.read_text())
    grid = None
    md = results_dir / "niftyreg.md"
    if md.exists():
        import re

        found = re.search(r"grid \((\d+), (\d+), (\d+)\) voxels", md.read_text())
        grid = [int(g) for g in found.groups()] if found else None
    try:
        commit = subprocess.run(["git", "-C", str(REPO), "log", "-1", "--format=%h %ad", "--date=short", "--",
                                 str(path)], capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    same = grid is not None and current_grid is not None and list(grid) == list(current_grid)
    note = (f"NiftyReg rows: read from benchmarks/results/niftyreg.json (file as of {commit or 'unknown'}), measured "
            f"on the seed-0 LPS phantom with grid {tuple(grid) if grid else 'unknown'}"
            + ("" if same else f", an OLDER phantom version than today's seed-0 grid {tuple(current_grid or ())}")
            + "; not re-run here, same statistics (finite-difference strain of the control-point grid inside "
              "ee_mask). Surface metrics do not apply (image registration has no mesh).")
    rows = {}
    for name, row in data.get("rows", {}).items():
        if not name.startswith("reg_f3d"):
            continue
        vs = row["vs_truth"]
        rows[f"NiftyReg {name}"] = {
            "r_ezz": vs["zz"]["pearson_r"], "mean_ezz_error": vs["zz"]["mean"] - vs["zz"]["truth_mean"],
            "abs_mean_ezz_error": abs(vs["zz"]["mean"] - vs["zz"]["truth_mean"]), "rms_J": vs["J"]["rms_error"],
            "displacement_rms_mm": row.get("disp_rms_mm"), "total_s": row.get("time_s"),
            "phantom_grid": grid, "phantom_is_current": same}
    return rows, note


# --------------------------------------------------------------------------------------------
# Tables
# --------------------------------------------------------------------------------------------

def _fmt(value, spec: str) -> str:
    if value is None or (isinstance(value, float) and not np.isfinite(value)):
        return "n/a"
    return format(value, spec)


def _mark(ok: bool | None) -> str:
    return "" if ok is None else (" ✓" if ok else " ✗")


def checks(row: dict, voxel_mm: float, targets: dict) -> dict[str, bool | None]:
    """Pass/fail of each target for one row (None where the metric is missing or not targeted)."""
    out: dict[str, bool | None] = {}
    for key, bound in targets.items():
        metric = "hd95_mm" if key == "hd95_voxels" else key
        value = row.get(metric)
        if value is None or not np.isfinite(value):
            out[metric] = None
            continue
        limit = bound * voxel_mm if key == "hd95_voxels" else bound
        out[metric] = bool(value >= limit) if key == "r_ezz" else bool(value <= limit)
    return out


HEADER = ("| row | HD (mm) | HD % | HD95 (mm) | mean (mm) | inverted | J range | r(ε_zz) | \\|mean ε_zz err\\| "
          "| RMS(J) | disp RMS (mm) | fine fit (s) | total (s) |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|")


def table_row(name: str, row: dict, voxel_mm: float) -> str:
    if "error" in row:
        return f"| {name} | failed: {row['error']} |" + " |" * 11
    c4 = checks(row, voxel_mm, TARGETS_4)
    c8 = checks(row, voxel_mm, TARGETS_8) if name == "image" else {}

    def mark(key: str) -> str:
        text = _mark(c4.get(key))
        if c8.get(key) is not None:
            text += "⁸" + ("✓" if c8[key] else "✗")
        return text

    j_range = ("n/a" if row.get("J_min") is None else f"{row['J_min']:.3g}–{row['J_max']:.3g}")
    return (f"| {name} | {_fmt(row.get('hausdorff_mm'), '.2f')} | {_fmt(row.get('hausdorff_percent'), '.2f')}"
            f"{mark('hausdorff_percent')} | {_fmt(row.get('hd95_mm'), '.2f')}{mark('hd95_mm')} | "
            f"{_fmt(row.get('mean_mm'), '.3f')} | {_fmt(row.get('inverted'), 'd')}{mark('inverted')} | {j_range} | "
            f"{_fmt(row.get('r_ezz'), '.3f')}{mark('r_ezz')} | {_fmt(row.get('abs_mean_ezz_error'), '.4f')}"
            f"{mark('abs_mean_ezz_error')} | {_fmt(row.get('rms_J'), '.3f')}{mark('rms_J')} | "
            f"{_fmt(row.get('displacement_rms_mm'), '.3f')} | {_fmt(row.get('fine_fit_s'), '.1f')} | "
            f"{_fmt(row.get('total_s'), '.1f')} |")


MEAN_KEYS = ("hausdorff_mm", "hausdorff_percent", "hd95_mm", "mean_mm", "inverted", "J_min", "J_max", "r_ezz",
             "abs_mean_ezz_error", "rms_J", "displacement_rms_mm", "fine_fit_s", "total_s")


def mean_rows(phantoms: list[dict]) -> dict[str, dict]:
    """Mean over phantoms of every numeric column, per row name (J_min: the minimum, J_max: the
    maximum, inverted: the sum); n_phantoms says how many phantoms each mean covers."""
    names: list[str] = []
    for p in phantoms:
        names += [n for n in p["rows"] if n not in names]
    out = {}
    for name in names:
        rows = [p["rows"][name] for p in phantoms if name in p["rows"] and "error" not in p["rows"][name]]
        if not rows:
            continue
        mean = {"n_phantoms": len(rows)}
        for key in MEAN_KEYS:
            values = [r[key] for r in rows if r.get(key) is not None]
            if not values:
                mean[key] = None
            elif key == "J_min":
                mean[key] = float(min(values))
            elif key == "J_max":
                mean[key] = float(max(values))
            elif key == "inverted":
                mean[key] = int(sum(values))
            else:
                mean[key] = float(np.mean(values))
        out[name] = mean
    return out


def diagnostics_markdown(phantoms: list[dict]) -> list[str]:
    """Error-analysis tables averaged over the phantoms."""
    lines = []
    methods: list[str] = []
    for p in phantoms:
        methods += [m for m in p["diagnostics"].get("methods", {}) if m not in methods]
    if not methods:
        return lines

    def avg(get) -> float:
        values = []
        for p in phantoms:
            try:
                v = get(p["diagnostics"])
            except (KeyError, TypeError):
                continue
            if v is not None and np.isfinite(v):
                values.append(v)
        return float(np.mean(values)) if values else float("nan")

    lines += ["## Error analysis (means over the phantoms)", "",
              "### Boundary error u_fit − u_true at the boundary nodes, normal vs tangential", "",
              "Normal = the true EI surface normal at the true image X + u_true(X) of the node: the normal part moves "
              "the surface off the EI surface, the tangential part slides along it (invisible to surface metrics).", "",
              "RMS in mm; normal mean > 0: the fitted surface lies outside the true one.", "",
              "| method | all: normal RMS | all: tangential RMS | normal mean | diaphragm n / t | rib cage n / t "
              "| mediastinal n / t | fixed n / t |", "|---|---|---|---|---|---|---|---|"]
    for m in methods:
        def region(name, part, m=m):
            return avg(lambda d: d["methods"][m]["boundary_error"][name][part])
        cells = [f"{region('all', 'normal_rms_mm'):.3f}", f"{region('all', 'tangential_rms_mm'):.3f}",
                 f"{region('all', 'normal_mean_mm'):+.3f}"]
        for name in ("diaphragm", "rib_cage", "mediastinal", "fixed"):
            cells.append(f"{region(name, 'normal_rms_mm'):.3f} / {region(name, 'tangential_rms_mm'):.3f}")
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    lines += ["", "### Attribution: FE interior from the truth plus only the normal / only the tangential part "
              "of each method's boundary error", "",
              "For the surface-only methods the interior is exactly the FE extension of the boundary values "
              "(column 'max |own ext − u|' ≈ 0 checks it), so these rows say which part of the boundary error "
              "costs the interior accuracy. 'own boundary' = FE interior from the method's own boundary values (the "
              "fit itself for the surface-only methods, not for image); oracle = truth on the boundary.", "",
              "| method | max \\|own ext − u\\| (mm) | r(ε_zz): own boundary / truth+normal err / truth+tangential err / "
              "oracle | RMS(J): own boundary / +normal / +tangential / oracle | mean ε_zz err: own boundary / +normal / "
              "+tangential / oracle |",
              "|---|---|---|---|---|"]
    oracle = [p["rows"][ORACLE] for p in phantoms if ORACLE in p["rows"]]
    oracle_r = float(np.mean([o["r_ezz"] for o in oracle]))
    oracle_j = float(np.mean([o["rms_J"] for o in oracle]))
    oracle_m = float(np.mean([o["mean_ezz_error"] for o in oracle]))
    for m in methods:
        def g(key, metric, m=m):
            return avg(lambda d: d["methods"][m][key][metric])
        lines.append(
            f"| {m} | {avg(lambda d: d['methods'][m]['interior_is_fe_extension_max_mm']):.1e} | "
            f"{g('own_boundary_fe_extension', 'r_ezz'):.3f} / {g('truth_plus_normal_error', 'r_ezz'):.3f} / "
            f"{g('truth_plus_tangential_error', 'r_ezz'):.3f} / {oracle_r:.3f} | "
            f"{g('own_boundary_fe_extension', 'rms_J'):.3f} / {g('truth_plus_normal_error', 'rms_J'):.3f} / "
            f"{g('truth_plus_tangential_error', 'rms_J'):.3f} / {oracle_j:.3f} | "
            f"{g('own_boundary_fe_extension', 'mean_ezz_error'):+.4f} / {g('truth_plus_normal_error', 'mean_ezz_error'):+.4f} / "
            f"{g('truth_plus_tangential_error', 'mean_ezz_error'):+.4f} / {oracle_m:+.4f} |")
    lines += ["", "### Mean strain error per component (volume vs its partition)", "",
              "Mean over the phantoms of (recovered − true) mean over the lung, and Pearson r, per component.", "",
              "| row | mean err ε_xx / ε_yy / ε_zz / J | r ε_xx / ε_yy / ε_zz / J |", "|---|---|---|"]
    for name in [*methods, ORACLE]:
        def comp(c, key, name=name):
            values = [p["rows"][name]["strain_accuracy"][c][key] for p in phantoms
                      if name in p["rows"] and "strain_accuracy" in p["rows"][name]]
            return float(np.mean(values)) if values else float("nan")
        lines.append(f"| {name} | " + " / ".join(f"{comp(c, 'mean_error'):+.3f}" for c in ("xx", "yy", "zz", "J"))
                     + " | " + " / ".join(f"{comp(c, 'pearson_r'):.2f}" for c in ("xx", "yy", "zz", "J")) + " |")
    lines += ["", "### Attribution by region: truth plus the method's boundary error on one region only", "",
              "| method | RMS(J): +diaphragm / +rib cage / +mediastinal | r(ε_zz): +diaphragm / +rib cage / "
              "+mediastinal | mean ε_zz err: +diaphragm / +rib cage / +mediastinal |", "|---|---|---|---|"]
    for m in methods:
        cells = []
        for metric, spec in (("rms_J", ".3f"), ("r_ezz", ".3f"), ("mean_ezz_error", "+.4f")):
            cells.append(" / ".join(format(avg(lambda d, r=r: d["methods"][m][f"truth_plus_{r}_error"][metric]), spec)
                                    for r in ("diaphragm", "rib_cage", "mediastinal")))
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    lines += ["", "### Where the node-set Hausdorff maximum sits", "",
              "Directed maxima (mm) with the region and height (0 = lowest, 1 = highest EE boundary point) of the "
              "boundary node involved, and the regions holding the worst 1 % of true EI vertex → predicted node "
              "distances (share), per phantom.", "",
              "| phantom | row | pred→true max (region, height) | true→pred max (region, height) | worst 1 % "
              "true→pred: diaphragm / rib cage / mediastinal share, median height |", "|---|---|---|---|---|"]
    for p in phantoms:
        diag = p["diagnostics"]
        if not diag:
            continue
        entries = [("FLOOR", diag["floor_hausdorff_location"])]
        entries += [(m, diag["methods"][m]["hausdorff_location"]) for m in diag["methods"]]
        for name, h in entries:
            share = h["worst_1pct_true_to_pred_region_share"]
            lines.append(
                f"| {p['phantom']['seed']} {p['phantom']['direction']} | {name} | {h['pred_to_true_max_mm']:.2f} "
                f"({h['pred_to_true_region']}, {h['pred_to_true_height']:.2f}) | {h['true_to_pred_max_mm']:.2f} "
                f"({h['true_to_pred_region']}, {h['true_to_pred_height']:.2f}) | {share['diaphragm']:.2f} / "
                f"{share['rib_cage']:.2f} / {share['mediastinal']:.2f}, {h['worst_1pct_true_to_pred_median_height']:.2f} |")
    nus: list[str] = []
    for p in phantoms:
        nus += [nu for nu in p["diagnostics"].get("oracle_poisson_ratio", {}) if nu not in nus]
    if nus:
        lines += ["", "### ORACLE with other Poisson ratios (the FE model's own interior error)", "",
                  "| ν | r(ε_zz) | mean ε_zz err | RMS(J) | disp RMS (mm) |", "|---|---|---|---|---|"]
        for nu in sorted(nus, key=float):
            row = [avg(lambda d, k=k: d["oracle_poisson_ratio"][nu][k])
                   for k in ("r_ezz", "mean_ezz_error", "rms_J", "displacement_rms_mm")]
            lines.append(f"| {nu} | {row[0]:.3f} | {row[1]:+.4f} | {row[2]:.3f} | {row[3]:.3f} |")

    def band_table(title: str, kind: str, bands: list[str]) -> list[str]:
        out = ["", f"### Interior error by {title}", "",
               "RMS(J) / r(ε_zz) / mean ε_zz error per band.", "",
               "| row | " + " | ".join(bands) + " |", "|---|" + "---|" * len(bands)]
        entries = [("ORACLE", lambda d: d["oracle_bands"]), ("FLOOR", lambda d: d["floor_bands"])]
        entries += [(m, (lambda d, m=m: d["methods"][m]["bands"])) for m in methods]
        for name, get in entries:
            cells = []
            for b in bands:
                j = avg(lambda d: get(d)[kind][b].get("rms_J"))
                r = avg(lambda d: get(d)[kind][b].get("r_ezz"))
                e = avg(lambda d: get(d)[kind][b].get("mean_ezz_error"))
                cells.append(f"{j:.3f} / {r:.2f} / {e:+.3f}")
            out.append(f"| {name} | " + " | ".join(cells) + " |")
        return out

    first = next(p for p in phantoms if p["diagnostics"])
    depth_bands = list(first["diagnostics"]["oracle_bands"]["depth"])
    counts = [int(np.mean([p["diagnostics"]["oracle_bands"]["depth"][b]["n_voxels"] for p in phantoms
                           if p["diagnostics"]])) for b in depth_bands]
    lines += band_table("depth below the EE lung surface (mean voxel counts " + ", ".join(map(str, counts)) + ")",
                        "depth", depth_bands)
    lines += band_table("height (thirds of the EE lung's z extent)", "height", ["base", "middle", "apex"])
    return lines


def write_outputs(out: Path, header: dict, phantoms: list[dict], nifty: dict, nifty_note: str) -> None:
    means = mean_rows(phantoms)
    voxel = max(p["phantom"]["voxel_mm"] for p in phantoms) if phantoms else 0.6
    lines = ["# Fine-step comparison on the synthetic phantoms (issue 4, issue 8)", "",
             f"- date: {header['date']}", f"- machine: {header['machine']}", f"- command: `{header['command']}`",
             f"- code: {header['code']}", f"- total benchmark time: {header.get('elapsed_s', 0):.0f} s", "",
             "Every row runs `pipeline.register` (fixed mask = phantom hilum mask, reference grid = EE grid, "
             "CT pair for `image`, `allow_inverted=True`). Interior metrics over the EE lung voxels inside the "
             "mesh (`grid_lung_mask & ee_mask`), against the analytic truth. ORACLE = FE interior given the "
             "true surface displacement; FLOOR = P1 interpolation of the truth on the same mesh (both share "
             "the true boundary, so their surface metrics are equal).", "",
             f"Targets, issue 4 (all rows): HD % ≤ {TARGETS_4['hausdorff_percent']}, HD95 ≤ 1 voxel "
             f"({voxel} mm), |mean ε_zz err| ≤ {TARGETS_4['abs_mean_ezz_error']}, r(ε_zz) ≥ {TARGETS_4['r_ezz']}, "
             f"RMS(J) ≤ {TARGETS_4['rms_J']}, 0 inverted: ✓ / ✗. Issue 8 (the `image` row): r ≥ "
             f"{TARGETS_8['r_ezz']}, RMS(J) ≤ {TARGETS_8['rms_J']}, |mean err| ≤ {TARGETS_8['abs_mean_ezz_error']}, "
             "0 inverted: ⁸✓ / ⁸✗. Times: `fine fit` = the fine_fit stage (oracle: assembly + solve), "
             "`total` = register() end to end. J range over the tets.", ""]
    if header.get("skipped"):
        lines += [f"**Skipped by the time cap:** {', '.join(header['skipped'])}", ""]
    slow = sorted({f"{m} ({r['fine_fit_s']:.0f} s)" for p in phantoms for m, r in p["rows"].items()
                   if r.get("fine_fit_s") and r["fine_fit_s"] > SLOW_FINE_FIT_S and m not in (ORACLE, FLOOR)})
    if slow:
        lines += [f"**Slow fine steps (> {SLOW_FINE_FIT_S:.0f} s):** {', '.join(slow)}", ""]
    lines += ["## Mean over phantoms", "",
              f"{len(phantoms)} phantoms: " + ", ".join(f"seed {p['phantom']['seed']} {p['phantom']['direction']}"
                                                        for p in phantoms)
              + ". Means of each column (J range: min/max over all; inverted: total).", "", HEADER]
    for name, row in means.items():
        lines.append(table_row(name, row, voxel))
    if nifty:
        lines += ["", nifty_note, "", HEADER]
        for name, row in nifty.items():
            lines.append(table_row(name, row, voxel))
    for p in phantoms:
        info = p["phantom"]
        lines += ["", f"## Phantom seed {info['seed']}, {info['direction']} grid", "",
                  f"Grid {tuple(info['grid'])} of {info['spacing_mm'][0]:g} mm voxels, {info['ee_lung_voxels']} EE "
                  f"lung voxels, volume ratio {info['volume_ratio']:.3f}, EE lung height {info['lung_height_mm']:.1f} mm"
                  + (f"; mesh {next(iter(r['mesh'] for r in p['rows'].values() if 'mesh' in r), {})}"
                     if any("mesh" in r for r in p["rows"].values()) else "")
                  + (f"; skipped: {', '.join(info['skipped_methods'])}" if info["skipped_methods"] else "") + ".",
                  "", HEADER]
        for name, row in p["rows"].items():
            lines.append(table_row(name, row, info["voxel_mm"]))
    lines += [""] + diagnostics_markdown(phantoms) + [""]
    out.mkdir(parents=True, exist_ok=True)
    (out / "fine_methods.md").write_text("\n".join(lines))
    payload = {**header, "targets_issue4": TARGETS_4, "targets_issue8": TARGETS_8, "mean_over_phantoms": means,
               "niftyreg": {"note": nifty_note, "rows": nifty}, "phantoms": phantoms}
    (out / "fine_methods.json").write_text(json.dumps(payload, indent=1, default=_json_default))


def _json_default(value):
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating,)):
        return float(value)
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value)}")


# --------------------------------------------------------------------------------------------
# Main
# --------------------------------------------------------------------------------------------

def parse_cases(args: argparse.Namespace) -> list[tuple[int, str]]:
    if args.cases:
        cases = []
        for item in args.cases.split(","):
            seed, _, direction = item.partition(":")
            cases.append((int(seed), direction or "lps"))
        return cases
    if args.seeds is None and args.directions is None:
        return list(DEFAULT_CASES)
    seeds = [int(s) for s in (args.seeds or "0").split(",")]
    directions = (args.directions or "lps").split(",")
    return [(s, d) for d in directions for s in seeds]


def machine() -> str:
    m = machine_info.machine()
    load = ", load average " + " ".join(f"{x:.1f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else ""
    return (f"{m['platform']}, {m['cpu']}, {m['cpu_count']} logical cores, Python {m['python']}, "
            f"numpy {np.__version__}, OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}{load}")


def code_version() -> str:
    try:
        head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(REPO), "diff", "--name-only", "HEAD", "--", "LungFERegLib"],
                               capture_output=True, text=True, timeout=10).stdout.split()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return f"commit {head}" + (f", uncommitted changes in {', '.join(dirty)}" if dirty else ", LungFERegLib clean")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", default=None, help="comma-separated phantom seeds (product with --directions)")
    parser.add_argument("--directions", default=None, help="comma-separated grid directions: lps, ras, oblique")
    parser.add_argument("--cases", default=None, help="explicit SEED:DIR list, e.g. 0:lps,0:oblique")
    parser.add_argument("--methods", default=",".join(DEFAULT_METHODS),
                        help=f"comma-separated fine methods (default {','.join(DEFAULT_METHODS)}; 'auto' is "
                             "run with the CTs, i.e. as image; '+shift' / '+deform' appended: --hilum translate / "
                             "deform; '+farP' after hyperelastic: --hyperelastic-far-power P)")
    parser.add_argument("--mesh-size", type=float, default=None, metavar="MM", help="mesh size (default: automatic)")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results", help="output folder")
    parser.add_argument("--oracle-nu", default="0.1,0.45",
                        help="extra Poisson ratios for the oracle (diagnostic; empty: none)")
    parser.add_argument("--from-json", type=Path, default=None, metavar="JSON",
                        help="only re-write the Markdown (and JSON) from an earlier run's JSON, no computation")
    parser.add_argument("--time-cap", type=float, default=25.0, metavar="MIN",
                        help="start no new run after this many minutes (default 25)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    try:
        [parse_method(m) for m in methods]
    except ValueError as error:
        parser.error(f"{error}; choose from {pipeline.FINE_METHODS}, optionally with '+shift' or '+deform' and, "
                     "for hyperelastic, '+farP' (P a number)")
    if args.from_json is not None:
        data = json.loads(args.from_json.read_text())
        header = {k: data[k] for k in ("date", "machine", "command", "code", "cases", "methods", "mesh_size_mm",
                                       "elapsed_s", "skipped") if k in data}
        nifty, note = niftyreg_rows(REPO / "benchmarks" / "results", next(
            (p["phantom"]["grid"] for p in data["phantoms"]
             if p["phantom"]["seed"] == 0 and p["phantom"]["direction"] == "lps"), None))
        write_outputs(args.out, header, data["phantoms"], nifty, note)
        print(f"re-wrote {args.out / 'fine_methods.md'} from {args.from_json}")
        return 0
    cases = parse_cases(args)
    started = time.perf_counter()
    deadline = started + 60.0 * args.time_cap
    header = {"date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"), "machine": machine(),
              "command": " ".join(shlex.quote(a) for a in [sys.executable, *sys.argv]), "code": code_version(),
              "cases": [f"{s}:{d}" for s, d in cases], "methods": methods, "mesh_size_mm": args.mesh_size}

    def say(message: str) -> None:
        print(message, flush=True)

    for key in ("date", "machine", "command", "code"):
        say(f"{key}: {header[key]}")
    phantoms = []
    skipped = []
    for seed, direction in cases:
        if time.perf_counter() > deadline:
            skipped.append(f"seed {seed} {direction} (all methods)")
            continue
        result = run_phantom(seed, direction, methods, args.mesh_size, deadline, say,
                             tuple(float(v) for v in args.oracle_nu.split(",") if v.strip()))
        skipped += [f"seed {seed} {direction} {m}" for m in result["phantom"]["skipped_methods"]]
        phantoms.append(result)
        header["elapsed_s"] = time.perf_counter() - started
        header["skipped"] = skipped
        current = next((p["phantom"]["grid"] for p in phantoms
                        if p["phantom"]["seed"] == 0 and p["phantom"]["direction"] == "lps"), None)
        nifty, note = niftyreg_rows(REPO / "benchmarks" / "results", current)
        write_outputs(args.out, header, phantoms, nifty, note)  # after every phantom: partial results survive
    header["elapsed_s"] = time.perf_counter() - started
    header["skipped"] = skipped
    current = next((p["phantom"]["grid"] for p in phantoms
                    if p["phantom"]["seed"] == 0 and p["phantom"]["direction"] == "lps"), None)
    nifty, note = niftyreg_rows(REPO / "benchmarks" / "results", current)
    write_outputs(args.out, header, phantoms, nifty, note)
    say(f"wrote {args.out / 'fine_methods.md'} and {args.out / 'fine_methods.json'} "
        f"({header['elapsed_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
