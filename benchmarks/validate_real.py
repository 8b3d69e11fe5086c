"""Validation on real lung masks: N25 and DIR-Lab COPD cases 1-3 (issue 7).

For every case and fine method: ``lungfereg run`` (through ``runner.run_case``; expiration = EE,
inspiration = EI, automatic boundary regions, no fixed mask) -> mesh size and quality, fitted
loads, surface error, strain summary, stage timings, and the Hausdorff floor of the run's mesh
size (``distance.mesh_hausdorff_floor``: what a perfect fit on such a mesh would still score). For
the COPD cases also the landmark target registration error (TRE): each expiration landmark X
(world LPS from ``exp_ijk`` through the exp mask's ``TransformContinuousIndexToPhysicalPoint``) is
moved by the FE displacement sampled trilinearly on the EE grid, and X + u(X) is compared with its
inspiration partner. The same TRE for mask-only baselines, image registrations of signed distance
maps of the same masks (fixed/reference = EE, moving/floating = EI, so the transform maps X to
X + u(X)): identity, a SimpleITK affine registration, SimpleITK demons (multi-resolution, started
from the affine; its setting chosen by ``--demons-sweep`` on COPD 1 and 2, so COPD 3 is held out), a
SimpleITK B-spline registration and, when its binaries exist, NiftyReg ``reg_f3d``; for each also
the run time, Dice, folding and the Hausdorff distance of the mapped EE surface to the EI surface
(``baseline_hausdorff``, comparable with the FE runs'). Identity TRE is checked against the data
README.

Usage: ``.venv/bin/python benchmarks/validate_real.py [--data ../shared/data] [--out DIR]
[--cases n25,copd1,copd2,copd3] [--fine pressure-field,pressure-field+shift,springs,hyperelastic+shift,hyperelastic+deform,none]
[--fine-mesh-tets 200000 --fine-mesh-cases copd1] [--floor-sizes 6,4] [--mesher gmsh [--surface-mesh-size MM]]
[--hyperelastic-iterations N] [--hyperelastic-far-power P] [--no-niftyreg]
[--baselines identity,affine,demons,bspline,niftyreg] [--threads 2]
[--reuse] [--report PATH.md]``; ``--fine ""`` runs the baselines only. Expensive results are cached
in --out and reused with --reuse. Writes benchmarks/results/validate_real.md and .json
(``--report``: elsewhere; the graded-mesh run is in validate_real_gmsh.md; the baselines alone in
validate_real_baselines.md). ``--demons-sweep --cases copd1,copd2`` runs only the demons settings
sweep and writes benchmarks/results/validate_real_demons_sweep.md and .json (``--sweep-report``).
"""

from __future__ import annotations

import argparse
import datetime
import functools
import json
import os
import shlex
import subprocess
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import SimpleITK as sitk  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))
import machine_info  # noqa: E402
from method_labels import parse_method  # noqa: E402

from LungFERegLib import distance, masks, mesh_io, meshing, runner, surfaces  # noqa: E402
from LungFERegLib import field_of_view as fov  # noqa: E402
from LungFERegLib.io import InputError, geometry_of, read_image, read_mask  # noqa: E402
from LungFERegLib.pipeline import FINE_METHODS, HYPERELASTIC_STEPS, RegistrationOptions  # noqa: E402
from LungFERegLib.registration_fields import field_strain  # noqa: E402
from LungFERegLib.resample import sample_field  # noqa: E402

CASES = {
    "n25": ("n25/N25E_resampledLungMask.nii.gz", "n25/N25I_resampledLungMask.nii.gz", None),
    **{f"copd{n}": (f"copd/case_{n:02d}_exp_mask.nii.gz", f"copd/case_{n:02d}_insp_mask.nii.gz", n)
       for n in (1, 2, 3)},
}
IDENTITY_TRE_README_MM = {1: 16.9, 2: 14.3, 3: 8.5}
SDM_CLAMP_MM = 40.0  # signed distances are clipped to +-40 mm: the far field carries no lung shape
CROP_MARGIN_MM = 20.0
BSPLINE_MESH, BSPLINE_SCALES = 3, (1, 2, 4)  # control grid 3 -> 6 -> 12 per image axis
#: the mask-only baselines (``--baselines``), in the report's order, and their labels there
BASELINE_LABELS = {"identity": "identity (no registration)", "affine": "SimpleITK affine (SDM)",
                   "demons": "SimpleITK demons (SDM)", "bspline": "SimpleITK B-spline (SDM)",
                   "niftyreg": "NiftyReg reg_f3d --ssd (SDM)"}
AFFINE_SHRINKS, AFFINE_SMOOTHING_MM = (4, 2, 1), (2.0, 1.0, 0.0)
AFFINE_SAMPLING, AFFINE_ITERATIONS = 0.2, 300  # random share of the voxels per level; iterations per level
COMMANDS: list[str] = []


def log(message: str) -> None:
    print(message, flush=True)


def machine() -> dict:
    return {**machine_info.machine(), "simpleitk": sitk.Version_VersionString()}


# --------------------------------------------------------------------------- landmarks and TRE

def landmarks_world(data: Path, case_number: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(X_exp (300, 3), Y_insp (300, 3)) LPS mm and exp_ijk (300, 3) of one COPD case.

    Converted point by point with SimpleITK's ``TransformContinuousIndexToPhysicalPoint`` of each
    phase's mask, and cross-checked against the vectorised ``ImageGeometry.index_to_lps``.
    """
    lm = np.load(data / "copd" / "landmarks_cases_01-03.npz")
    row = int(np.flatnonzero(lm["case"] == case_number)[0])
    exp_ijk, insp_ijk = lm["exp_ijk"][row].astype(float), lm["insp_ijk"][row].astype(float)
    out = []
    for phase, ijk in (("exp", exp_ijk), ("insp", insp_ijk)):
        image = sitk.ReadImage(str(data / "copd" / f"case_{case_number:02d}_{phase}_mask.nii.gz"))
        world = np.array([image.TransformContinuousIndexToPhysicalPoint(p.tolist()) for p in ijk])
        check = geometry_of(image).index_to_lps(ijk)
        if not np.allclose(world, check, atol=1e-6):
            raise RuntimeError(f"case {case_number} {phase}: landmark conversions disagree by "
                               f"{np.abs(world - check).max()} mm")
        out.append(world)
    return out[0], out[1], exp_ijk


def tre_statistics(mapped: np.ndarray, target: np.ndarray, subset: np.ndarray | None = None) -> dict:
    """Mean, SD, median, 95th percentile and max of |mapped - target| (mm); (n, 3) LPS points."""
    d = np.linalg.norm(np.asarray(mapped) - np.asarray(target), axis=1)
    if subset is not None:
        d = d[subset]
    return {"mean_mm": float(d.mean()), "sd_mm": float(d.std(ddof=1)), "median_mm": float(np.median(d)),
            "p95_mm": float(np.percentile(d, 95)), "max_mm": float(d.max()), "n": int(d.size)}


def landmark_affine_fit(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """X mapped by the affine map fitted to the landmark pairs themselves (least squares, LPS mm).
    An oracle, not a method: it uses the answers. Its TRE is what any globally affine motion can
    reach; the rest of the landmark motion is non-affine."""
    design = np.column_stack([X, np.ones(len(X))])
    coefficients, *_ = np.linalg.lstsq(design, Y, rcond=None)
    return design @ coefficients


def inside_mask(mask: np.ndarray, ijk: np.ndarray) -> np.ndarray:
    """Whether each continuous (i, j, k) index falls in a true voxel of a (k, j, i) mask."""
    idx = np.rint(ijk).astype(int)
    ok = np.all((idx >= 0) & (idx < np.array(mask.shape[::-1])), axis=1)
    flags = np.zeros(len(idx), bool)
    flags[ok] = mask[idx[ok, 2], idx[ok, 1], idx[ok, 0]]
    return flags


# --------------------------------------------------------------------------- FE runs

def fe_run(ee: Path, ei: Path, out: Path, fine: str, target_tets: int | None, reuse: bool,
           mesher: str = "stuffing", surface_size_mm: float | None = None,
           hyperelastic_iterations: int | None = None, far_power: float = 0.0) -> dict:
    """``lungfereg run`` on one pair (cached in ``out``); returns summary, wall time, options.
    fine: a fine method, with "+shift" appended for ``--hilum translate`` or "+deform" for ``--hilum
    deform``. mesher, surface_size_mm,
    hyperelastic_iterations: ``--mesher``, ``--surface-mesh-size``, ``--hyperelastic-iterations``
    (the last only for the hyperelastic step); far_power: ``--hyperelastic-far-power`` (hyperelastic only)."""
    fine, hilum, _ = parse_method(fine, far_power=False)
    record = out / "validation_run.json"
    if reuse and record.exists() and (out / "displacement.nii.gz").exists():
        COMMANDS.append(json.loads(record.read_text())["command"] + "   # reused")
        return json.loads(record.read_text())
    size = None
    if target_tets is not None:
        mask, geometry = read_mask(ee)
        clean, _ = masks.clean_lung_mask(mask, geometry)
        size = meshing.default_mesh_size(clean, geometry, target_tets=target_tets)
    iterations = hyperelastic_iterations if fine in HYPERELASTIC_STEPS else None
    power = far_power if fine in HYPERELASTIC_STEPS else 0.0
    options = RegistrationOptions(mesh_size_mm=size, fine=fine, hilum=hilum, mesher=mesher,
                                  surface_mesh_size_mm=surface_size_mm, hyperelastic_iterations=iterations,
                                  hyperelastic_far_power=power).validated()
    command = (f"lungfereg run --ee {ee} --ei {ei} --out {out} --fine {fine}"
               + (f" --hilum {hilum}" if hilum != "fixed" else "") + (f" --mesher {mesher}" if mesher != "stuffing" else "")
               + (f" --surface-mesh-size {surface_size_mm:g}" if surface_size_mm else "")
               + (f" --hyperelastic-iterations {iterations}" if iterations else "")
               + (f" --hyperelastic-far-power {power:g}" if power else "")
               + (f" --mesh-size {size:.4f}" if size else "") + " --overwrite")
    COMMANDS.append(command)
    log(f"$ {command}")
    t0 = time.perf_counter()
    result = runner.run_case(runner.CaseInputs(ee, ei), out, options, overwrite=True)
    wall = time.perf_counter() - t0
    entry = {"command": command, "wall_s": wall, "summary": json.loads((out / "summary.json").read_text())}
    del result
    record.write_text(json.dumps(entry, indent=1))
    return entry


def fe_mapping(out: Path, points: np.ndarray) -> np.ndarray:
    """X + u(X) with u the FE displacement image of a run folder, sampled trilinearly (edge values
    extended beyond the grid; the run already filled voxels outside the mesh with the nearest value)."""
    u, geometry = read_image(out / "displacement.nii.gz")
    return points + sample_field(u.astype(float), geometry, points, order=1, outside="nearest")


# --------------------------------------------------------------------------- mask-only baselines

def signed_distance_pair(ee: Path, ei: Path) -> tuple[sitk.Image, sitk.Image, sitk.Image]:
    """Clamped signed distance maps (mm, negative inside) of the EE and EI masks, cropped to the
    union bounding box + CROP_MARGIN_MM, and the cropped EE mask (all non-zero labels)."""
    ee_mask = sitk.Cast(sitk.ReadImage(str(ee)) != 0, sitk.sitkUInt8)
    ei_mask = sitk.Cast(sitk.ReadImage(str(ei)) != 0, sitk.sitkUInt8)
    ei_mask = sitk.Resample(ei_mask, ee_mask, sitk.Transform(), sitk.sitkNearestNeighbor, 0)
    union = sitk.GetArrayFromImage(ee_mask | ei_mask).astype(bool)
    nz = np.argwhere(union)  # (k, j, i)
    margin = np.ceil(CROP_MARGIN_MM / np.array(ee_mask.GetSpacing())[::-1]).astype(int)
    lo = np.maximum(nz.min(axis=0) - margin, 0)
    hi = np.minimum(nz.max(axis=0) + margin + 1, np.array(union.shape))
    index, size = [int(v) for v in lo[::-1]], [int(v) for v in (hi - lo)[::-1]]

    def sdm(m: sitk.Image) -> sitk.Image:
        d = sitk.SignedMaurerDistanceMap(m, insideIsPositive=False, squaredDistance=False, useImageSpacing=True)
        d = sitk.Clamp(sitk.Cast(d, sitk.sitkFloat32), sitk.sitkFloat32, -SDM_CLAMP_MM, SDM_CLAMP_MM)
        return sitk.RegionOfInterest(d, size, index)

    return sdm(ee_mask), sdm(ei_mask), sitk.RegionOfInterest(ee_mask, size, index)


def bspline_registration(fixed: sitk.Image, moving: sitk.Image) -> tuple[sitk.Transform, dict]:
    """SimpleITK B-spline registration, fixed = EE SDM, moving = EI SDM: mean squares,
    L-BFGS (LBFGS2), three levels (shrink 4, 2, 1; smoothing 2, 1, 0 mm) with the control grid refined 3 -> 6 -> 12."""
    initial = sitk.BSplineTransformInitializer(fixed, [BSPLINE_MESH] * 3, order=3)
    reg = sitk.ImageRegistrationMethod()
    reg.SetMetricAsMeanSquares()
    reg.SetMetricSamplingStrategy(reg.RANDOM)
    reg.SetMetricSamplingPercentagePerLevel([0.1, 0.05, 0.02], 1)
    reg.SetInterpolator(sitk.sitkLinear)
    reg.SetOptimizerAsLBFGS2(solutionAccuracy=1e-4, numberOfIterations=100, deltaConvergenceTolerance=1e-5)
    reg.SetInitialTransformAsBSpline(initial, inPlace=True, scaleFactors=list(BSPLINE_SCALES))
    reg.SetShrinkFactorsPerLevel([4, 2, 1])
    reg.SetSmoothingSigmasPerLevel([2.0, 1.0, 0.0])
    reg.SmoothingSigmasAreSpecifiedInPhysicalUnitsOn()
    t0 = time.perf_counter()
    transform = reg.Execute(fixed, moving)
    info = {"time_s": time.perf_counter() - t0, "final_metric": reg.GetMetricValue(),
            "stop": reg.GetOptimizerStopConditionDescription(),
            "settings": f"sitk.ImageRegistrationMethod, BSplineTransform order 3, control grid "
                        f"{BSPLINE_MESH}->{BSPLINE_MESH * 2}->{BSPLINE_MESH * 4} per axis, mean squares, "
                        "L-BFGS (LBFGS2, 100 it/level), random sampling 10/5/2 % per level, shrink 4/2/1, smoothing 2/1/0 mm, "
                        f"SDMs clamped to +-{SDM_CLAMP_MM:.0f} mm, cropped to the lungs + {CROP_MARGIN_MM:.0f} mm"}
    return transform, info


def field_quality(field: sitk.Image, fixed_mask: sitk.Image, moving_sdm: sitk.Image) -> dict:
    """Dice of the EI mask pulled back onto EE through a displacement field and folding (J <= 0)
    inside the EE lung. field: sitkVectorFloat64 on the fixed_mask grid, LPS vectors, EE point X ->
    X + d(X) in the EI (moving) image (ITK convention)."""
    lung = sitk.GetArrayFromImage(fixed_mask).astype(bool)
    # J by LungFERegLib's central differences in world axes (ITK's Jacobian filter ignores the
    # direction matrix, which is diag(-1, -1, 1) here)
    jac = field_strain(sitk.GetArrayFromImage(field), geometry_of(fixed_mask), lung)["J"]
    transform = sitk.DisplacementFieldTransform(sitk.Image(field))  # takes (and empties) the copy, not field
    warped = sitk.GetArrayFromImage(sitk.Resample(moving_sdm, fixed_mask, transform, sitk.sitkLinear, 100.0)) < 0
    dice = 2.0 * np.sum(warped & lung) / (warped.sum() + lung.sum())
    return {"dice_ei_warped_vs_ee": float(dice), "folded_voxels_in_lung": int(np.sum(jac[lung] <= 0)),
            "J_mean_in_lung": float(jac[lung].mean()), "J_min_in_lung": float(jac[lung].min())}


def transform_quality(transform: sitk.Transform, fixed_mask: sitk.Image, moving_sdm: sitk.Image) -> dict:
    """``field_quality`` of a transform mapping EE points to EI points (its displacement field on
    the fixed_mask grid)."""
    field = sitk.TransformToDisplacementField(transform, sitk.sitkVectorFloat64, fixed_mask.GetSize(),
                                              fixed_mask.GetOrigin(), fixed_mask.GetSpacing(),
                                              fixed_mask.GetDirection())
    return field_quality(field, fixed_mask, moving_sdm)


def transform_points(transform: sitk.Transform, points: np.ndarray) -> np.ndarray:
    """(n, 3) LPS points mapped by a SimpleITK transform, point by point."""
    return np.array([transform.TransformPoint(p) for p in np.asarray(points, float).tolist()]).reshape(-1, 3)


def field_points(field: sitk.Image, points: np.ndarray) -> np.ndarray:
    """X + d(X) for a displacement field image (LPS vectors), sampled trilinearly (edge values
    extended beyond the grid), as ``sitk.DisplacementFieldTransform`` with linear interpolation."""
    u = sitk.GetArrayFromImage(field).astype(float)
    return points + sample_field(u, geometry_of(field), points, order=1, outside="nearest")


def field_image(u: np.ndarray, like: sitk.Image) -> sitk.Image:
    """A (k, j, i, 3) LPS displacement array as a sitkVectorFloat64 image on the grid of ``like``."""
    image = sitk.GetImageFromArray(np.asarray(u, dtype=np.float64), isVector=True)
    image.CopyInformation(like)
    return image


# ------------------------------------------------ surfaces and the Hausdorff distance of a baseline

@dataclass(frozen=True)
class CaseSurfaces:
    """The EE and EI lung surfaces of one pair, both built as the pipeline builds its EI surface
    (``surfaces.mask_surface`` of the cleaned mask, triangle size = the smallest voxel spacing), the
    masks' fields of view (``field_of_view.field_of_view``, rounding = that size, as the pipeline's
    EI view) and the normaliser: ``distance.lung_height_mm`` of the EE surface points."""

    ee_points: np.ndarray
    ee_triangles: np.ndarray
    ei_points: np.ndarray
    ei_triangles: np.ndarray
    ee_view: fov.FieldOfView
    ei_view: fov.FieldOfView
    length_mm: float
    ee_mask_extent_mm: float  # masks.superior_inferior_extent_mm of the cleaned EE mask: the FE runs' normaliser


def case_surfaces(ee: Path, ei: Path) -> CaseSurfaces:
    """``CaseSurfaces`` of one EE/EI mask pair (all non-zero labels)."""
    built = []
    for path in (ee, ei):
        mask, geometry = read_mask(path)
        clean, _ = masks.clean_lung_mask(mask, geometry)
        size = min(geometry.spacing)
        points, triangles = surfaces.mask_surface(clean, geometry, size_mm=size)
        built.append((points, triangles, fov.field_of_view(mask, geometry, size),
                      masks.superior_inferior_extent_mm(clean, geometry)))
    (ep, et, ev, extent), (ip, it, iv, _) = built
    return CaseSurfaces(ep, et, ip, it, ev, iv, distance.lung_height_mm(ep), extent)


def baseline_hausdorff(mapped: np.ndarray, surf: CaseSurfaces) -> dict:
    """The Hausdorff distance of a baseline, comparable with the FE runs': the EE surface points
    mapped through the baseline's transform (``mapped``, (n, 3) LPS) against the EI surface points.

    ``whole_surface``: ``distance.node_set_hausdorff(mapped, ei_points)`` over every point, percent
    of the EE surface's ``distance.lung_height_mm``. The top-level numbers use the pipeline's rule for
    lungs a grid face cuts (``field_of_view.real_surface`` then ``distance.surface_errors``, the
    functions the FE runs' surface error uses): points on the cut cap are left out of the statistics
    (each point still measured to the whole other set); with no cut face both are the same. hd95 and
    mean are point-to-surface, as the FE runs'."""
    whole = distance.node_set_hausdorff(mapped, surf.ei_points)
    node_kept, ei_kept = fov.real_surface(surf.ee_points, mapped, surf.ei_points, surf.ee_view, surf.ei_view)
    errors = distance.surface_errors(mapped, surf.ei_points, surf.ei_triangles, pred_triangles=surf.ee_triangles,
                                     characteristic_length_mm=surf.length_mm, pred_kept=node_kept, true_kept=ei_kept)
    errors.pop("per_node_mm")
    return {"hausdorff_mm": errors["hausdorff_mm"], "hausdorff_percent": errors["hausdorff_percent"],
            "hd95_mm": errors["hd95_mm"], "mean_mm": errors["mean_mm"],
            "characteristic_length_mm": surf.length_mm, "fe_characteristic_length_mm": surf.ee_mask_extent_mm,
            "left_out": errors["left_out"], "ee_surface_points": len(surf.ee_points),
            "ei_surface_points": len(surf.ei_points),
            "whole_surface": {**whole, "hausdorff_percent": 100.0 * whole["hausdorff_mm"] / surf.length_mm}}


# --------------------------------------------------------------------------- affine

def affine_registration(fixed: sitk.Image, moving: sitk.Image) -> tuple[sitk.Transform, dict]:
    """SimpleITK affine registration, fixed = EE SDM, moving = EI SDM (the transform maps EE points
    to EI points): ``CenteredTransformInitializer`` (geometry), mean squares, regular-step gradient
    descent with physical-shift scales, three levels (shrink 4, 2, 1; smoothing 2, 1, 0 mm)."""
    initial = sitk.CenteredTransformInitializer(fixed, moving, sitk.AffineTransform(3),
                                                sitk.CenteredTransformInitializerFilter.GEOMETRY)
    reg = sitk.ImageRegistrationMethod()
    reg.SetMetricAsMeanSquares()
    reg.SetMetricSamplingStrategy(reg.RANDOM)
    reg.SetMetricSamplingPercentage(AFFINE_SAMPLING, 1)
    reg.SetInterpolator(sitk.sitkLinear)
    reg.SetOptimizerAsRegularStepGradientDescent(learningRate=2.0, minStep=1e-3, numberOfIterations=AFFINE_ITERATIONS,
                                                 relaxationFactor=0.7, gradientMagnitudeTolerance=1e-6)
    reg.SetOptimizerScalesFromPhysicalShift()
    reg.SetInitialTransform(initial, inPlace=False)
    reg.SetShrinkFactorsPerLevel(list(AFFINE_SHRINKS))
    reg.SetSmoothingSigmasPerLevel(list(AFFINE_SMOOTHING_MM))
    reg.SmoothingSigmasAreSpecifiedInPhysicalUnitsOn()
    t0 = time.perf_counter()
    transform = reg.Execute(fixed, moving)
    info = {"time_s": time.perf_counter() - t0, "final_metric": reg.GetMetricValue(),
            "iterations_last_level": reg.GetOptimizerIteration(),
            "stop": reg.GetOptimizerStopConditionDescription(), "settings": AFFINE_SETTINGS}
    return transform, info


AFFINE_SETTINGS = ("sitk.ImageRegistrationMethod, AffineTransform initialised by CenteredTransformInitializer "
                   "(GEOMETRY), mean squares, random sampling "
                   f"{100 * AFFINE_SAMPLING:.0f} % (seed 1), linear interpolation, regular-step gradient descent "
                   f"(learning rate 2, min step 1e-3, relaxation 0.7, {AFFINE_ITERATIONS} it/level) with "
                   "SetOptimizerScalesFromPhysicalShift, shrink "
                   + "/".join(map(str, AFFINE_SHRINKS)) + ", smoothing " + "/".join(f"{s:g}" for s in AFFINE_SMOOTHING_MM)
                   + f" mm; SDMs clamped to +-{SDM_CLAMP_MM:.0f} mm, cropped to the lungs + {CROP_MARGIN_MM:.0f} mm")


def affine_transform(fixed: sitk.Image, moving: sitk.Image, fixed_mask: sitk.Image, cache: Path,
                     reuse: bool) -> tuple[sitk.Transform, dict]:
    """The affine registration of the SDMs (``affine_registration``) with its ``transform_quality``,
    cached as affine.tfm / affine.json in ``cache`` (the demons baseline starts from it too)."""
    cache.mkdir(parents=True, exist_ok=True)
    tfm, info_file = cache / "affine.tfm", cache / "affine.json"
    if reuse and tfm.exists() and info_file.exists():
        transform, info = sitk.ReadTransform(str(tfm)), json.loads(info_file.read_text())
        info["reused"] = True
        return transform, info
    log("SimpleITK affine on signed distance maps")
    transform, info = affine_registration(fixed, moving)
    info.update(transform_quality(transform, fixed_mask, moving))
    sitk.WriteTransform(transform, str(tfm))
    info_file.write_text(json.dumps(info, indent=1))
    return transform, info


def affine_baseline(affine: tuple[sitk.Transform, dict]) -> tuple[dict, Callable]:
    """(info, mapping of (n, 3) EE points to EI points) of the affine baseline, from the
    (transform, info) of ``affine_transform``."""
    transform, info = affine
    return dict(info), lambda points: transform_points(transform, points)


# --------------------------------------------------------------------------- demons

@dataclass(frozen=True)
class DemonsSetting:
    """One setting of the multi-resolution demons registration of the SDMs.

    forces: "diffeomorphic" (``DiffeomorphicDemonsRegistrationFilter``, ESM gradient) or "symmetric"
    (``FastSymmetricForcesDemonsRegistrationFilter``); shrinks / iterations: per level, coarse to fine
    (the last level is the full cropped grid); field_sigma: Gaussian smoothing of the displacement
    field after each iteration (voxels of the level); update_sigma: of the update field (0 = none);
    affine_init: start from the affine baseline's displacement field."""

    forces: str = "diffeomorphic"
    shrinks: tuple[int, ...] = (4, 2, 1)
    iterations: tuple[int, ...] = (100, 50, 25)
    field_sigma: float = 2.0
    update_sigma: float = 0.0
    affine_init: bool = True

    @property
    def key(self) -> str:
        return (f"{self.forces}_s{'-'.join(map(str, self.shrinks))}_it{'-'.join(map(str, self.iterations))}"
                f"_sd{self.field_sigma:g}" + (f"_up{self.update_sigma:g}" if self.update_sigma else "")
                + ("_affine" if self.affine_init else "_noaffine"))

    def describe(self) -> str:
        return (f"{self.forces}, shrink {'/'.join(map(str, self.shrinks))}, "
                f"{'/'.join(map(str, self.iterations))} it, field sigma {self.field_sigma:g} vox"
                + (f", update sigma {self.update_sigma:g} vox" if self.update_sigma else "")
                + (", affine init" if self.affine_init else ", no affine init"))


#: the sweep (``--demons-sweep``), scored by the mean TRE over COPD 1 and 2 only (COPD 3 held out)
DEMONS_SWEEP = (
    DemonsSetting("diffeomorphic", field_sigma=1.0),
    DemonsSetting("diffeomorphic", field_sigma=2.0),
    DemonsSetting("diffeomorphic", field_sigma=3.0),
    DemonsSetting("diffeomorphic", field_sigma=2.0, affine_init=False),
    DemonsSetting("diffeomorphic", shrinks=(2, 1), iterations=(50, 25), field_sigma=2.0),
    DemonsSetting("diffeomorphic", iterations=(200, 100, 50), field_sigma=2.0),
    # the two neighbours of the best at the sweep's edge (added 2026-12-24): more iterations, and sigma 3 with them
    DemonsSetting("diffeomorphic", iterations=(400, 200, 100), field_sigma=2.0),
    DemonsSetting("diffeomorphic", iterations=(200, 100, 50), field_sigma=3.0),
    DemonsSetting("diffeomorphic", field_sigma=2.0, update_sigma=1.0),
    DemonsSetting("symmetric", field_sigma=1.0),
    DemonsSetting("symmetric", field_sigma=2.0),
    DemonsSetting("symmetric", field_sigma=3.0),
    DemonsSetting("symmetric", field_sigma=2.0, affine_init=False),
    DemonsSetting("symmetric", iterations=(200, 100, 50), field_sigma=2.0),
)
#: the setting the baseline runs: the sweep's best on COPD 1 and 2 (benchmarks/results/validate_real_demons_sweep.md)
DEMONS_SETTING = DemonsSetting("diffeomorphic", iterations=(400, 200, 100), field_sigma=2.0)
DEMONS_FIXED_SETTINGS = ("MaximumUpdateStepLength 0.5, MaximumRMSError 0.02, IntensityDifferenceThreshold 0.001, "
                         "UseImageSpacing on (ITK defaults); pyramid: the SDMs smoothed with a Gaussian of "
                         "shrink/2 mm then sitk.Shrink, the field upsampled between levels by sitk.Resample "
                         "(linear, nearest extrapolation)")


def _pyramid_level(image: sitk.Image, shrink: int) -> sitk.Image:
    """The image at one pyramid level: Gaussian smoothing of shrink / 2 mm, then ``sitk.Shrink``."""
    if shrink == 1:
        return image
    return sitk.Shrink(sitk.SmoothingRecursiveGaussian(image, 0.5 * shrink), [shrink] * 3)


def _resampled_field(field: sitk.Image, reference: sitk.Image) -> sitk.Image:
    """A displacement field resampled (linear, nearest-neighbour extrapolation beyond its grid) on
    the grid of ``reference``; the vectors are physical, so they are not rescaled."""
    f = sitk.ResampleImageFilter()
    f.SetReferenceImage(reference)
    f.SetInterpolator(sitk.sitkLinear)
    f.SetOutputPixelType(sitk.sitkVectorFloat64)
    f.SetUseNearestNeighborExtrapolator(True)
    return f.Execute(field)


def demons_registration(fixed: sitk.Image, moving: sitk.Image, setting: DemonsSetting,
                        initial: sitk.Transform | None = None) -> tuple[sitk.Image, dict]:
    """Multi-resolution demons, fixed = EE SDM, moving = EI SDM; initial: a transform (the affine)
    whose displacement field on the coarsest level starts the first level. Returns the displacement
    field on the fixed grid (sitkVectorFloat64, LPS: EE point X -> X + d(X) in the EI image) and info."""
    if setting.shrinks[-1] != 1 or len(setting.shrinks) != len(setting.iterations):
        raise ValueError(f"demons levels must end at shrink 1, one iteration count each: {setting}")
    filters = {"diffeomorphic": sitk.DiffeomorphicDemonsRegistrationFilter,
               "symmetric": sitk.FastSymmetricForcesDemonsRegistrationFilter}
    t0 = time.perf_counter()
    field, levels = None, []
    for shrink, iterations in zip(setting.shrinks, setting.iterations):
        f_level, m_level = _pyramid_level(fixed, shrink), _pyramid_level(moving, shrink)
        if field is not None:
            field = _resampled_field(field, f_level)
        elif initial is not None:
            field = sitk.TransformToDisplacementField(initial, sitk.sitkVectorFloat64, f_level.GetSize(),
                                                      f_level.GetOrigin(), f_level.GetSpacing(),
                                                      f_level.GetDirection())
        demons = filters[setting.forces]()
        demons.SetNumberOfIterations(int(iterations))
        demons.SetSmoothDisplacementField(True)
        demons.SetStandardDeviations(float(setting.field_sigma))
        if setting.update_sigma:
            demons.SetSmoothUpdateField(True)
            demons.SetUpdateFieldStandardDeviations(float(setting.update_sigma))
        demons.SetUseImageSpacing(True)
        field = demons.Execute(f_level, m_level) if field is None else demons.Execute(f_level, m_level, field)
        levels.append({"shrink": shrink, "size": list(f_level.GetSize()), "iterations": demons.GetElapsedIterations(),
                       "rms_change": demons.GetRMSChange(), "metric": demons.GetMetric()})
    info = {"time_s": time.perf_counter() - t0, "levels": levels, "setting": setting.key,
            "settings": f"{setting.describe()}; {DEMONS_FIXED_SETTINGS}; same cropped SDMs"}
    return field, info


def demons_baseline(sdms, cache: Path, reuse: bool, affine: Callable[[], tuple[sitk.Transform, dict]],
                    setting: DemonsSetting = DEMONS_SETTING) -> tuple[dict, Callable]:
    """(info, mapping of (n, 3) EE points to EI points) of the demons baseline with ``setting``: the
    field (demons_field.mha) and info cached in ``cache``; ``affine()``: the (transform, info) of
    ``affine_transform`` it starts from, asked for only when it runs; time_s includes the affine's
    when it starts from it."""
    fixed, moving, fixed_mask = sdms
    cache.mkdir(parents=True, exist_ok=True)
    field_file, info_file = cache / "demons_field.mha", cache / "demons.json"
    if (reuse and field_file.exists() and info_file.exists()
            and json.loads(info_file.read_text()).get("setting") == setting.key):
        field, info = sitk.ReadImage(str(field_file), sitk.sitkVectorFloat64), json.loads(info_file.read_text())
        info["reused"] = True
    else:
        start, affine_info = affine() if setting.affine_init else (None, {})
        log(f"SimpleITK demons on signed distance maps: {setting.describe()}")
        field, info = demons_registration(fixed, moving, setting, start)
        info["demons_time_s"] = info["time_s"]
        info["affine_time_s"] = affine_info.get("time_s", 0.0)
        info["time_s"] += info["affine_time_s"]
        info.update(field_quality(field, fixed_mask, moving))
        sitk.WriteImage(sitk.Cast(field, sitk.sitkVectorFloat32), str(field_file), useCompression=True)
        field = sitk.ReadImage(str(field_file), sitk.sitkVectorFloat64)  # the cached field, as a rerun reads it
        info_file.write_text(json.dumps(info, indent=1))
    return info, lambda points: field_points(field, points)


# --------------------------------------------------------------------------- B-spline, reg_f3d, identity

def bspline_baseline(sdms, cache: Path, reuse: bool) -> tuple[dict, Callable]:
    """(info, mapping of (n, 3) EE points to EI points) of the SimpleITK B-spline baseline
    (transform and info cached in ``cache``)."""
    fixed, moving, fixed_mask = sdms
    cache.mkdir(parents=True, exist_ok=True)
    tfm, info_file = cache / "bspline.tfm", cache / "bspline.json"
    if reuse and tfm.exists() and info_file.exists():
        transform, info = sitk.ReadTransform(str(tfm)), json.loads(info_file.read_text())
        info["reused"] = True
    else:
        log("SimpleITK B-spline on signed distance maps")
        transform, info = bspline_registration(fixed, moving)
        info.update(transform_quality(transform, fixed_mask, moving))
        sitk.WriteTransform(transform, str(tfm))
        info_file.write_text(json.dumps(info, indent=1))
    return info, lambda points: transform_points(transform, points)


def niftyreg_baseline(sdms, cache: Path, bindir: Path, reuse: bool, threads: int) -> tuple[dict, Callable]:
    """(info, mapping of (n, 3) EE points to EI points) of NiftyReg reg_f3d (ref = EE SDM, flo = EI
    SDM, --ssd, otherwise defaults), its control-point grid evaluated on the cropped EE grid."""
    from LungFERegLib.io import write_image
    from LungFERegLib.registration_fields import read_displacement_field

    fixed, moving, fixed_mask = sdms
    cache.mkdir(parents=True, exist_ok=True)
    cpp, info_file = cache / "niftyreg_cpp.nii.gz", cache / "niftyreg.json"
    ref, flo = cache / "ee_sdm.nii.gz", cache / "ei_sdm.nii.gz"
    command = [str(bindir / "reg_f3d"), "-ref", str(ref), "-flo", str(flo), "-cpp", str(cpp),
               "-res", str(cache / "niftyreg_res.nii.gz"), "--ssd", "-omp", str(threads)]
    if reuse and cpp.exists() and info_file.exists():
        info = json.loads(info_file.read_text())
        info["reused"] = True
        COMMANDS.append(" ".join(map(shlex.quote, command)) + "   # reused")
    else:
        for image, path in ((fixed, ref), (moving, flo)):
            write_image(path, sitk.GetArrayFromImage(image), geometry_of(image))
        COMMANDS.append(" ".join(map(shlex.quote, command)))
        log(f"$ {COMMANDS[-1]}")
        t0 = time.perf_counter()
        proc = subprocess.run(command, capture_output=True, text=True, timeout=3600)
        if proc.returncode != 0:
            raise RuntimeError(f"reg_f3d failed ({proc.returncode}): {proc.stderr[-500:]}")
        info = {"time_s": time.perf_counter() - t0,
                "settings": f"reg_f3d --ssd -omp {threads} (other options default: -sx -5, -be 0.001, -ln 3), "
                            "same cropped SDMs"}
    u, geometry = read_displacement_field(cpp, reference_geometry=geometry_of(fixed))
    if "dice_ei_warped_vs_ee" not in info:
        if tuple(geometry.array_shape) != tuple(sitk.GetArrayViewFromImage(fixed_mask).shape):
            raise RuntimeError(f"reg_f3d field grid {geometry.size} is not the cropped EE grid {fixed_mask.GetSize()}")
        info.update(field_quality(field_image(u, fixed_mask), fixed_mask, moving))
        info_file.write_text(json.dumps({k: v for k, v in info.items() if k != "reused"}, indent=1))
    return info, lambda points: points + sample_field(u, geometry, points, order=1, outside="nearest")


def identity_baseline(sdms) -> tuple[dict, Callable]:
    """(info, the identity mapping): no registration, the masks' own overlap."""
    fixed, moving, fixed_mask = sdms
    info = {"time_s": 0.0, "settings": "no registration: X -> X (Dice: the EE and EI masks as they are)",
            **transform_quality(sitk.Transform(3, sitk.sitkIdentity), fixed_mask, moving)}
    return info, lambda points: np.array(points, dtype=float)


def run_baselines(name: str, ee: Path, ei: Path, X: np.ndarray, Y: np.ndarray, args, bindir: Path | None) -> dict:
    """The chosen mask-only baselines (``args.baselines``) of one COPD case: for each, its info (time,
    settings, Dice and folding), the landmark TRE and ``baseline_hausdorff`` (one helper for all),
    keyed by ``BASELINE_LABELS``; a failing baseline gets an error entry."""
    cache = args.out / name / "baselines"
    sdms = signed_distance_pair(ee, ei)
    affine = functools.cache(lambda: affine_transform(*sdms, cache, args.reuse))  # for the affine and demons' start
    surf = None
    out = {}
    for key in args.baselines:
        label = BASELINE_LABELS[key]
        if key == "niftyreg" and bindir is None:
            log(f"{name} [{label}]: skipped (no NiftyReg binaries)")
            continue
        try:
            if key == "identity":
                info, mapping = identity_baseline(sdms)
            elif key == "affine":
                info, mapping = affine_baseline(affine())
            elif key == "demons":
                info, mapping = demons_baseline(sdms, cache, args.reuse, affine)
            elif key == "bspline":
                info, mapping = bspline_baseline(sdms, cache, args.reuse)
            else:
                info, mapping = niftyreg_baseline(sdms, cache, bindir, args.reuse, args.threads)
            entry = {**info, "tre": tre_statistics(mapping(X), Y)}
            surf = surf or case_surfaces(ee, ei)
            entry["surface_error"] = baseline_hausdorff(mapping(surf.ee_points), surf)
        except Exception as exc:
            entry = {"error": f"{type(exc).__name__}: {exc}"}
            log(f"{name} [{label}] FAILED: {entry['error']}\n{traceback.format_exc(limit=3)}")
        out[label] = entry
        if "tre" in entry:
            log(f"{name} [{label}]: TRE {entry['tre']['mean_mm']:.2f} mm, HD {entry['surface_error']['hausdorff_mm']:.1f} "
                f"mm ({entry['surface_error']['hausdorff_percent']:.2f} %), Dice {entry['dice_ei_warped_vs_ee']:.3f}, "
                f"{entry['folded_voxels_in_lung']} folded, {entry['time_s']:.0f} s")
    return out


# --------------------------------------------------------------------------- the demons sweep

def demons_sweep(args) -> int:
    """``--demons-sweep``: every ``DEMONS_SWEEP`` setting on the chosen COPD cases (meant: copd1,
    copd2; COPD 3 held out), scored by the mean over the cases of the mean landmark TRE; results
    cached per case and setting under --out/<case>/demons_sweep (``--reuse``); writes
    ``args.sweep_report`` (.md and .json)."""
    names = [n for n in args.cases_list if CASES[n][2] is not None]
    if not names:
        raise SystemExit("--demons-sweep needs COPD cases (landmarks)")
    t_start = time.perf_counter()
    rows = {s.key: {"setting": s.describe(), "cases": {}} for s in DEMONS_SWEEP}
    affine_times = {}
    for name in names:
        ee_rel, ei_rel, number = CASES[name]
        ee, ei = args.data / ee_rel, args.data / ei_rel
        X, Y, _ = landmarks_world(args.data, number)
        sdms = signed_distance_pair(ee, ei)
        fixed, moving, fixed_mask = sdms
        affine, affine_info = affine_transform(fixed, moving, fixed_mask, args.out / name / "baselines", args.reuse)
        affine_times[name] = affine_info["time_s"]
        for setting in DEMONS_SWEEP:
            record = args.out / name / "demons_sweep" / f"{setting.key}.json"
            if args.reuse and record.exists():
                result = json.loads(record.read_text())
            else:
                log(f"{name}: demons sweep {setting.describe()}")
                field, info = demons_registration(fixed, moving, setting, affine if setting.affine_init else None)
                result = {"tre": tre_statistics(field_points(field, X), Y), "demons_time_s": info["time_s"],
                          "time_s": info["time_s"] + (affine_info["time_s"] if setting.affine_init else 0.0),
                          "levels": info["levels"], **field_quality(field, fixed_mask, moving)}
                record.parent.mkdir(parents=True, exist_ok=True)
                record.write_text(json.dumps(result, indent=1))
            rows[setting.key]["cases"][name] = result
            log(f"{name} [{setting.key}]: TRE {result['tre']['mean_mm']:.2f} mm, {result['time_s']:.0f} s, "
                f"{result['folded_voxels_in_lung']} folded")
    for row in rows.values():
        row["score_mm"] = float(np.mean([c["tre"]["mean_mm"] for c in row["cases"].values()]))
    best = min(rows, key=lambda k: rows[k]["score_mm"])
    info = {"machine": machine(), "date": datetime.datetime.now().isoformat(timespec="seconds"),
            "command": " ".join(map(shlex.quote, [".venv/bin/python", "benchmarks/validate_real.py", *args.argv])),
            "cases": names, "best": best, "script_setting": DEMONS_SETTING.key, "affine_time_s": affine_times,
            "total_s": time.perf_counter() - t_start, "notes": args.note, "settings": rows}
    m = info["machine"]
    L = ["# Demons on the signed distance maps: the settings sweep", "",
         f"Date: {info['date']}. Machine: {m['platform']}, {m['cpu']}, {m['cpu_count']} logical cores, SimpleITK "
         f"{m['simpleitk']}. Total {info['total_s'] / 60:.1f} min.", "", f"Command: `{info['command']}`", "",
         f"The settings were chosen on {', '.join(names)} only: each setting is scored by the mean over these "
         "cases of the mean landmark TRE (mm), the best becomes `DEMONS_SETTING` in benchmarks/validate_real.py"
         + (", so COPD 3 is the held-out case of the demons baseline." if "copd3" not in names else
            ". (COPD 3 was in this sweep, so it is not held out.)"),
         "", f"Best: **{rows[best]['setting']}** (`{best}`). The script's `DEMONS_SETTING`: `{DEMONS_SETTING.key}`"
         + (" (the same)." if best == DEMONS_SETTING.key else " (NOT the same: update the constant)."), "",
         "Fixed throughout: fixed = EE SDM, moving = EI SDM (clamped to +-40 mm, cropped to the lungs + 20 mm); "
         f"{DEMONS_FIXED_SETTINGS}. Affine init = the affine baseline's transform as the starting displacement "
         "field. Time includes the affine registration when the setting starts from it (affine: "
         + ", ".join(f"{n} {t:.0f} s" for n, t in affine_times.items()) + ").", "",
         "| setting | " + " | ".join(f"{n} TRE mean / median / p95 (mm)" for n in names) + " | score (mm) | "
         + " | ".join(f"{n} folded / Dice" for n in names) + " | " + " | ".join(f"{n} time (s)" for n in names) + " |",
         "|---|" + "---|" * (3 * len(names) + 1)]
    for key, row in sorted(rows.items(), key=lambda kv: kv[1]["score_mm"]):
        c = [row["cases"][n] for n in names]
        L.append(f"| {row['setting']}{' **(best)**' if key == best else ''} | "
                 + " | ".join(f"{r['tre']['mean_mm']:.2f} / {r['tre']['median_mm']:.2f} / {r['tre']['p95_mm']:.2f}" for r in c)
                 + f" | {row['score_mm']:.2f} | "
                 + " | ".join(f"{r['folded_voxels_in_lung']} / {r['dice_ei_warped_vs_ee']:.3f}" for r in c) + " | "
                 + " | ".join(f"{r['time_s']:.0f}" for r in c) + " |")
    if args.note:
        L += ["", "Notes:", "", *[f"- {n}" for n in args.note]]
    L.append("")
    args.sweep_report.parent.mkdir(parents=True, exist_ok=True)
    args.sweep_report.write_text("\n".join(L))
    args.sweep_report.with_suffix(".json").write_text(json.dumps(_json_ready(info), indent=1))
    log(f"best demons setting on {', '.join(names)}: {best} ({rows[best]['score_mm']:.2f} mm); report {args.sweep_report}")
    return 0


def find_niftyreg() -> Path | None:
    try:
        from niftyreg_benchmark import find_niftyreg as finder
    except ImportError:
        return None
    return finder(REPO.parent / "niftyreg-venv")


# --------------------------------------------------------------------------- one case

def fe_metrics(entry: dict) -> dict:
    """The report's numbers from one run's summary.json."""
    s = entry["summary"]
    return {"mesh": s["mesh"], "mesh_size_mm": s["options"]["mesh_size_mm"], "solver": s["options"]["solver"],
            "mesher": s["options"].get("mesher", "stuffing"),
            "surface_mesh_size_mm": s["options"].get("surface_mesh_size_mm"),
            "loads_coarse_kPa": s["loads"]["coarse"], "loads_fine": s["loads"]["fine"],
            "coarse_rms_residual_mm": s["loads"]["coarse_rms_residual_mm"],
            "fine_rms_residual_mm": s["loads"]["fine_rms_residual_mm"], "regions": s["regions"],
            "surface_error": s["surface_error"], "mask_surface_error": s.get("mask_surface_error"),
            "strain": s["strain"], "masks": s["masks"],
            "timings_s": s["timings_s"], "wall_s": entry["wall_s"], "command": entry["command"]}


def hausdorff_split(out: Path) -> dict:
    """Where the node-set Hausdorff distance of one run comes from, read from its output files:
    the forward part (predicted EI boundary nodes -> nearest true-EI surface vertex) and the
    backward part (true-EI vertices -> nearest predicted node), each with the boundary region
    of the predicted node where it is attained, and the region's share of the worst 1 % of nodes;
    and how much of each side is farther than the 2 % bar (of the length the run normalised by):
    the Hausdorff distance is one point, these say whether a few points or a whole region miss."""
    from scipy.spatial import cKDTree

    from LungFERegLib.regions import REGION_NAMES

    predicted, triangles, _, _ = mesh_io.read_vtp(out / "surface_error.vtp")
    _, _, _, facet_data = mesh_io.read_vtp(out / "boundary_regions.vtp")  # same nodes and triangles
    ei_points = mesh_io.read_vtp(out / "surface_ei.vtp")[0]
    node_region = np.zeros(len(predicted), dtype=int)
    for corner in range(3):  # a node takes the largest code of its facets (fixed < ... < mediastinal)
        np.maximum.at(node_region, triangles[:, corner], facet_data["region"].astype(int))
    forward = cKDTree(ei_points).query(predicted)[0]
    backward, nearest = cKDTree(predicted).query(ei_points)
    worst = np.argsort(forward)[-max(1, len(forward) // 100):]
    names, counts = np.unique(node_region[worst], return_counts=True)
    bar_mm = 0.02 * json.loads((out / "summary.json").read_text())["surface_error"]["characteristic_length_mm"]
    return {"bar_mm": bar_mm, "forward_beyond_bar_percent": float(100.0 * np.mean(forward > bar_mm)),
            "backward_beyond_bar_percent": float(100.0 * np.mean(backward > bar_mm)),
            "forward_mm": float(forward.max()), "forward_region": REGION_NAMES[int(node_region[forward.argmax()])],
            "backward_mm": float(backward.max()),
            "backward_region": REGION_NAMES[int(node_region[nearest[backward.argmax()]])],
            "worst_1pct_forward_regions": {REGION_NAMES[int(k)]: int(c) for k, c in zip(names, counts)}}


def hausdorff_floor(ei: Path, out: Path, size_mm: float, length_mm: float, cache: dict,
                    mesher: str = "stuffing", surface_size_mm: float | None = None) -> dict:
    """The run's Hausdorff distance next to what its mesh size allows (``distance.mesh_hausdorff_floor``:
    the EI mask meshed with the run's mesher and sizes, its boundary nodes against the run's true EI
    surface), and the predicted nodes against that EI mesh's boundary nodes (the paper's eq. 3 when
    the EI lung is meshed too). ``cache`` keeps the floor mesh per (EI mask, mesher, sizes)."""
    key = (str(ei), mesher, round(size_mm, 6), surface_size_mm and round(surface_size_mm, 6))
    if key not in cache:
        mask, geometry = read_mask(ei)
        ei_points = mesh_io.read_vtp(out / "surface_ei.vtp")[0]
        cache[key] = distance.mesh_hausdorff_floor(mask, geometry, size_mm, ei_points,
                                                    characteristic_length_mm=length_mm, mesher=mesher,
                                                    surface_size_mm=surface_size_mm)
    floor = dict(cache[key])
    ei_nodes = floor.pop("boundary_points")
    predicted = mesh_io.read_vtp(out / "surface_error.vtp")[0]
    to_mesh = distance.node_set_hausdorff(predicted, ei_nodes)
    return {**floor, "vs_ei_mesh": {**to_mesh, "hausdorff_percent": 100.0 * to_mesh["hausdorff_mm"] / length_mm}}


def validate_case(name: str, args, bindir: Path | None) -> dict:
    ee_rel, ei_rel, number = CASES[name]
    ee, ei = args.data / ee_rel, args.data / ei_rel
    case: dict = {"ee": str(ee), "ei": str(ei), "runs": {}}
    if number is not None:
        X, Y, exp_ijk = landmarks_world(args.data, number)
        ee_mask, _ = read_mask(ee)
        in_ee = inside_mask(ee_mask, exp_ijk)
        identity = tre_statistics(X, Y)
        case["landmarks"] = {"n": len(X), "inside_ee_mask": int(in_ee.sum()), "identity": identity,
                             "identity_readme_mm": IDENTITY_TRE_README_MM[number],
                             "affine_oracle": tre_statistics(landmark_affine_fit(X, Y), Y)}
        log(f"{name}: identity TRE {identity['mean_mm']:.2f} mm (README {IDENTITY_TRE_README_MM[number]}), "
            f"{in_ee.sum()}/{len(X)} landmarks inside the EE mask")
    floors: dict = {}
    variants = [(fine, None) for fine in args.fine]
    if args.fine_mesh_tets and args.fine and name in args.fine_mesh_cases:
        variants.append((args.fine[0], args.fine_mesh_tets))
    for fine, tets in variants:
        label = fine if tets is None else f"{fine}, ~{tets // 1000}k tets"
        out = args.out / name / (fine if tets is None else f"{fine}_{tets}")
        try:
            entry = fe_run(ee, ei, out, fine, tets, args.reuse, args.mesher, args.surface_mesh_size,
                           args.hyperelastic_iterations, args.hyperelastic_far_power)
            run = fe_metrics(entry)
            run["folder"] = str(out)
            run["hausdorff_split"] = hausdorff_split(out)
            run["hausdorff_floor"] = hausdorff_floor(ei, out, run["mesh_size_mm"],
                                                     run["surface_error"]["characteristic_length_mm"], floors,
                                                     args.mesher, run["surface_mesh_size_mm"])
            if number is not None:
                fe_lung, _ = read_mask(out / "lung_mask.nii.gz")
                in_fe = inside_mask(fe_lung, exp_ijk)
                mapped = fe_mapping(out, X)
                run["tre"] = tre_statistics(mapped, Y)
                # what is left once the best global affine correction is applied: the FE map's non-affine error
                run["tre_then_affine_oracle"] = tre_statistics(landmark_affine_fit(mapped, Y), Y)
                run["tre_inside_fe_lung"] = tre_statistics(mapped, Y, in_fe)
                run["landmarks_inside_fe_lung"] = int(in_fe.sum())
            case["runs"][label] = run
            log(f"{name} [{label}]: {run['mesh']['tets']} tets, HD {run['surface_error']['hausdorff_mm']:.1f} mm "
                f"({run['surface_error']['hausdorff_percent']:.2f} %), mean {run['surface_error']['mean_mm']:.2f} mm"
                + (f", TRE {run['tre']['mean_mm']:.2f} mm" if "tre" in run else "")
                + f", {run['wall_s']:.0f} s")
        except Exception as exc:  # report and continue with the next variant / case
            kind = "input error" if isinstance(exc, InputError) else type(exc).__name__
            case["runs"][label] = {"error": f"{kind}: {exc}"}
            log(f"{name} [{label}] FAILED: {kind}: {exc}\n{traceback.format_exc(limit=3)}")
    first = next((r for r in case["runs"].values() if "hausdorff_floor" in r), None)
    if args.floor_sizes and first is not None:
        case["floor_by_size"] = []
        for size in args.floor_sizes:
            log(f"{name}: the Hausdorff floor at h = {size} mm")
            f = hausdorff_floor(ei, Path(first["folder"]), size, first["surface_error"]["characteristic_length_mm"],
                                floors, args.mesher, meshing.mesher_sizes(args.mesher, size)[0])
            f.pop("vs_ei_mesh")
            case["floor_by_size"].append(f)
    if number is not None and args.baselines:
        case["baselines"] = run_baselines(name, ee, ei, X, Y, args, bindir)
    return case


# --------------------------------------------------------------------------- targets and report

MESH_BARS = "min dihedral >= 10 deg, no tets < 10 deg, no inverted tets, mesh volume within 1 % of the mask volume"


def targets(cases: dict) -> list[tuple[str, str, bool | None]]:
    """(case, statement, reached) for the issue's bars, for the first (default) fine method."""
    rows = []
    for name, case in cases.items():
        for label, run in case["runs"].items():
            if "error" in run:
                rows.append((name, f"[{label}] run completed", False))
                continue
            m = run["mesh"]
            vol_err = abs(m["volume_mm3"] / run["masks"]["ee_volume_mm3"] - 1.0)
            rows.append((name, f"[{label}] mesh bars ({MESH_BARS}): min {m['min_dihedral_deg']:.1f} deg, "
                               f"{m['n_below_10_deg']} < 10 deg, volume error {100 * vol_err:.2f} %",
                         m["min_dihedral_deg"] >= 10 and m["n_below_10_deg"] == 0
                         and m["mesh_inverted_before_fit"] == 0 and vol_err <= 0.01))
            rows.append((name, f"[{label}] zero inverted elements after the fit ({m['inverted_elements']})",
                         m["inverted_elements"] == 0))
            hd = run["surface_error"]["hausdorff_percent"]
            floor = run.get("hausdorff_floor", {}).get("hausdorff_percent")
            rows.append((name, f"[{label}] normalised Hausdorff <= 2 % ({hd:.2f} %"
                               + ("" if floor is None else f"; the floor of a mesh this size: {floor:.2f} %") + ")",
                         hd <= 2.0))
            if "tre" in run:
                ident = case["landmarks"]["identity"]["mean_mm"]
                tre = run["tre"]["mean_mm"]
                rows.append((name, f"[{label}] FE mean TRE <= half identity ({tre:.2f} vs {ident / 2:.2f} mm)",
                             tre <= ident / 2))
                b = case.get("baselines", {}).get("SimpleITK B-spline (SDM)", {})
                if "tre" in b:
                    rows.append((name, f"[{label}] FE mean TRE < B-spline baseline ({tre:.2f} vs "
                                       f"{b['tre']['mean_mm']:.2f} mm)", tre < b["tre"]["mean_mm"]))
    return rows


def _f(v, d=2) -> str:
    return "n/a" if v is None else f"{v:.{d}f}"


def _tre_row(case: str, method: str, t: dict, time_s: float | None = None) -> str:
    """One row of the report's TRE table from ``tre_statistics`` output."""
    time = "" if time_s is None else f"{time_s:.0f} "
    return (f"| {case} | {method} | {_f(t['mean_mm'])} | {_f(t['sd_mm'])} | {_f(t['median_mm'])} | "
            f"{_f(t['p95_mm'])} | {_f(t['max_mm'])} | {time}|")


def _baseline_section(cases: dict) -> list[str]:
    """The report's "Mask-only baselines" table, one row per (case, baseline), and each one's settings."""
    bl = [(n, lab, b) for n, c in cases.items() for lab, b in c.get("baselines", {}).items()]
    if not bl:
        return []
    L = ["## Mask-only baselines", "",
         "Each transform maps EE points to EI points (fixed/reference = EE SDM, moving/floating = EI SDM). TRE over "
         "the 300 landmarks (mm). HD: the EE lung surface (`surfaces.mask_surface` of the cleaned EE mask, "
         "triangles of the smallest voxel spacing, as the pipeline builds its EI surface) mapped through the "
         "transform, against the EI surface built the same way: node-set Hausdorff (`distance.node_set_hausdorff`, "
         "the FE runs' HD), % of the EE surface's superior-inferior extent (`distance.lung_height_mm`); where a "
         "grid face cuts a lung, the cap is left out by the pipeline's rule (`field_of_view.real_surface`, "
         "`distance.surface_errors`), as in the FE runs. Dice: the EI mask pulled back onto EE vs the EE mask. "
         "Folded: EE-lung voxels with J <= 0. Time: the registration's wall time (demons: with its affine start).",
         "", "| case | baseline | TRE mean | median | p95 | HD % | HD (mm) | Dice | folded voxels | time (s) | "
         "J mean / min in lung |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for n, lab, b in bl:
        if "tre" not in b:
            L.append(f"| {n} | {lab} | failed: {b['error']} |" + " |" * 8)
            continue
        t, e = b["tre"], b.get("surface_error", {})  # .get: reports rendered from older JSON lack some numbers
        L.append(f"| {n} | {lab} | {t['mean_mm']:.2f} | {t['median_mm']:.2f} | {t['p95_mm']:.2f} | "
                 f"{_f(e.get('hausdorff_percent'))} | {_f(e.get('hausdorff_mm'), 1)} | "
                 f"{_f(b.get('dice_ei_warped_vs_ee'), 3)} | {b.get('folded_voxels_in_lung', 'n/a')} | "
                 f"{b['time_s']:.0f} | {_f(b.get('J_mean_in_lung'), 3)} / {_f(b.get('J_min_in_lung'), 3)} |")
    L += ["", "Settings:", ""]
    for lab in dict.fromkeys(x[1] for x in bl):
        settings = next((b["settings"] for _, l2, b in bl if l2 == lab and "settings" in b), None)
        if settings:
            L.append(f"- {lab}: {settings}")
    cut = [(n, lab, b["surface_error"]) for n, lab, b in bl if "surface_error" in b
           and any(b["surface_error"]["left_out"].values())]
    if cut:
        L += ["", "Where a grid face cuts a lung (points left out of the HD by the field-of-view rule: EE surface "
              "points / EI surface points), the HD over the whole surfaces: "
              + "; ".join(f"{n} {lab}: {e['whole_surface']['hausdorff_mm']:.1f} mm "
                          f"({e['whole_surface']['hausdorff_percent']:.2f} %), left out "
                          f"{e['left_out']['predicted_nodes']} / {e['left_out']['ei_vertices']}" for n, lab, e in cut)
              + "."]
    lengths = {n: b["surface_error"] for n, _, b in bl if "surface_error" in b}
    L += [] if not lengths else ["", "Normaliser (EE surface height, mm; in brackets the FE runs' `characteristic_length_mm`, the EE mask's "
          "voxel-face extent): " + ", ".join(f"{n} {e['characteristic_length_mm']:.1f} ({e['fe_characteristic_length_mm']:.1f})"
                                            for n, e in lengths.items())
          + ". The baselines' EE point set is the dense mask surface, the FE runs' the mesh's boundary nodes.", ""]
    return L


def write_report(path: Path, cases: dict, info: dict) -> None:
    m = info["machine"]
    L = ["# Validation on real lung masks (N25, DIR-Lab COPD 1-3)", "",
         f"Date: {info['date']}. Machine: {m['platform']}, {m['cpu']}, {m['cpu_count']} logical cores, "
         f"Python {m['python']}, SimpleITK {m['simpleitk']}. Total script time {info['total_s'] / 60:.1f} min.", "",
         f"Command: `{info['command']}`", "",
         "EE = expiration, EI = inspiration, all non-zero labels, automatic boundary regions (no fixed mask), "
         "E = 1 kPa, nu = 0.3. Surface error: predicted EI boundary nodes vs the true EI surface (Hausdorff "
         "normalised by the EE superior-inferior extent). COPD distances use the header spacing of the "
         "pre-aligned masks (not comparable with papers in the original DIR-Lab space). Data: DIR-Lab "
         "COPDgene (Castillo et al. 2013) via mattiaspaul/VoxelMorphPlusPlus; N25 via "
         "ntustison/antsCtLungRegistrationExample.", "",
         "## Landmark TRE (mm, 300 landmark pairs per case)", "",
         "| case | method | mean | SD | median | p95 | max | time (s) |", "|---|---|---|---|---|---|---|---|"]
    for name, case in cases.items():
        if "landmarks" not in case:
            continue
        lm = case["landmarks"]
        L.append(_tre_row(name, f"identity (README: {lm['identity_readme_mm']})", lm["identity"]))
        if "affine_oracle" in lm:
            L.append(_tre_row(name, "affine fitted to the landmarks (oracle: uses the answers)", lm["affine_oracle"]))
        for label, run in case["runs"].items():
            if "tre" in run:
                L.append(_tre_row(name, f"FE {label}", run["tre"], run["timings_s"]["total"]))
            if "tre_then_affine_oracle" in run:
                L.append(_tre_row(name, f"FE {label}, then an affine map fitted to the landmarks (oracle)",
                                  run["tre_then_affine_oracle"]))
        for label, b in case.get("baselines", {}).items():
            if label == BASELINE_LABELS["identity"]:
                continue  # the identity row above
            if "tre" in b:
                L.append(_tre_row(name, label, b["tre"], b["time_s"]))
            else:
                L.append(f"| {name} | {label} | failed: {b['error']} | | | | | |")
    L += ["", "Landmarks inside the lung masks (nearest voxel): "
          + "; ".join(f"{n}: {c['landmarks']['inside_ee_mask']}/{c['landmarks']['n']} in the EE mask"
                      + "".join(f", {r['landmarks_inside_fe_lung']} in the FE lung ({lab})"
                                for lab, r in c["runs"].items() if "landmarks_inside_fe_lung" in r)
                      for n, c in cases.items() if "landmarks" in c) + "."
          + (" Landmarks outside the mesh use the nearest-filled displacement. FE TRE over landmarks inside the FE "
             "lung only: " + "; ".join(f"{n} {lab} {_f(r['tre_inside_fe_lung']['mean_mm'])} mm" for n, c in cases.items()
                                      for lab, r in c["runs"].items() if "tre_inside_fe_lung" in r) + "."
             if any(c["runs"] for c in cases.values()) else ""), ""]
    L += _baseline_section(cases)
    fe_start = len(L)  # the FE sections, left out when there are no FE runs (--fine "")
    L += ["## FE runs: mesh, fit, surface error, strain, time", "",
          "| case | fine | nodes | tets | h (mm) | min / max dihedral | inverted after fit | HD (mm) | HD % | HD95 | "
          "mean | HD % moved EE mask | coarse / fine RMS residual (mm) | EI/EE volume (masks) | predicted / EE volume | "
          "J mean ± SD | ε_zz mean ± SD | solver | total (s) |", "|" + "---|" * 19]
    for name, case in cases.items():
        for label, run in case["runs"].items():
            if "error" in run:
                L.append(f"| {name} | {label} | failed: {run['error']} |" + " |" * 17)
                continue
            mm, e, s = run["mesh"], run["surface_error"], run["strain"]
            L.append(f"| {name} | {label} | {mm['nodes']} | {mm['tets']} | {run['mesh_size_mm']:.2f} | "
                     f"{mm['min_dihedral_deg']:.1f} / {mm['max_dihedral_deg']:.1f} | {mm['inverted_elements']} | "
                     f"{e['hausdorff_mm']:.1f} | {e['hausdorff_percent']:.2f} | {e['hd95_mm']:.2f} | {e['mean_mm']:.2f} | "
                     f"{_f((run.get('mask_surface_error') or {}).get('hausdorff_percent'))} | "
                     f"{run['coarse_rms_residual_mm']:.2f} / {run['fine_rms_residual_mm']:.2f} | "
                     f"{run['masks']['volume_ratio']:.3f} | {mm['predicted_volume_mm3'] / mm['volume_mm3']:.3f} | "
                     f"{s['J']['mean']:.3f} ± {s['J']['std']:.3f} | {s['zz']['mean']:.3f} ± {s['zz']['std']:.3f} | "
                     f"{run['solver']} | {run['timings_s']['total']:.0f} |")
    L += ["", "Where the Hausdorff distance comes from (node sets, from each run's surface_error.vtp, "
          "boundary_regions.vtp and surface_ei.vtp): forward = predicted EI boundary node -> nearest true-EI "
          "vertex, backward = true-EI vertex -> nearest predicted node, with the region of the predicted node; "
          "regions of the worst 1 % of forward distances; last columns: the share of predicted nodes (forward) "
          "and of true-EI vertices (backward) farther than the 2 % bar.", "",
          "| case | fine | forward max (mm) | at | backward max (mm) | at | worst 1 % forward | 2 % bar (mm) | "
          "beyond it: forward / backward (%) |", "|---|---|---|---|---|---|---|---|---|"]
    for name, case in cases.items():
        for label, run in case["runs"].items():
            h = run.get("hausdorff_split")
            if h:
                share = ", ".join(f"{k} {v}" for k, v in h["worst_1pct_forward_regions"].items())
                beyond = (f"{h['bar_mm']:.1f} | {h['forward_beyond_bar_percent']:.3f} / "
                          f"{h['backward_beyond_bar_percent']:.3f}" if "bar_mm" in h else " | ")
                L.append(f"| {name} | {label} | {h['forward_mm']:.1f} | {h['forward_region']} | {h['backward_mm']:.1f} | "
                         f"{h['backward_region']} | {share} | {beyond} |")
    L += ["", "What the mesh size allows (`distance.mesh_hausdorff_floor`): the EI mask meshed by the same "
          "mesher with the run's lattice spacing h, its boundary nodes against the true EI surface: a perfect "
          "fit on a mesh of this size still has this node-set Hausdorff distance, because the lattice cannot "
          "hold a wedge thinner than about h (the tips of the costophrenic recesses). Last columns: the "
          "predicted nodes against that EI mesh's boundary nodes (the paper's eq. 3 with both lungs meshed).", "",
          "| case | fine | h (mm) | HD % | floor HD % | floor HD (mm) | floor: EI mesh -> surface / surface -> EI mesh "
          "max (mm) | floor HD95 / mean (mm) | HD % vs EI mesh nodes | HD95 / mean vs EI mesh nodes (mm) |",
          "|---|---|---|---|---|---|---|---|---|---|"]
    for name, case in cases.items():
        for label, run in case["runs"].items():
            f = run.get("hausdorff_floor")
            if f:
                v = f["vs_ei_mesh"]
                L.append(f"| {name} | {label} | {f['mesh_size_mm']:.2f} | {run['surface_error']['hausdorff_percent']:.2f} | "
                         f"{f['hausdorff_percent']:.2f} | {f['hausdorff_mm']:.1f} | {f['a_to_b_max']:.1f} / "
                         f"{f['b_to_a_max']:.1f} | {f['hd95_mm']:.2f} / {f['mean_mm']:.2f} | {v['hausdorff_percent']:.2f} | "
                         f"{v['hd95_mm']:.2f} / {v['mean_mm']:.2f} |")
    sizes = [(n, f) for n, c in cases.items() for f in c.get("floor_by_size", [])]
    if sizes:
        L += ["", "The floor against the mesh size (`--floor-sizes`; the EI mask meshed at each h, normalised by the "
              "EE lung height of the case's first run):", "",
              "| case | h (mm) | tets | floor HD % | floor HD (mm) | HD95 / mean (mm) |", "|---|---|---|---|---|---|"]
        for n, f in sizes:
            L.append(f"| {n} | {f['mesh_size_mm']:.2f} | {f['tets']} | {f['hausdorff_percent']:.2f} | "
                     f"{f['hausdorff_mm']:.1f} | {f['hd95_mm']:.2f} / {f['mean_mm']:.2f} |")
    L += ["", "Stage timings (s):", "", "| case | fine | " + " | ".join(STAGE_NAMES) + " |",
          "|---|---|" + "---|" * len(STAGE_NAMES)]
    for name, case in cases.items():
        for label, run in case["runs"].items():
            if "timings_s" in run:
                L.append(f"| {name} | {label} | " + " | ".join(_f(run["timings_s"].get(k), 1) for k in STAGE_NAMES) + " |")
    L += ["", "Fitted coarse loads (kPa = units of E; outward normal traction):", ""]
    for name, case in cases.items():
        for label, run in case["runs"].items():
            if "loads_coarse_kPa" in run:
                loads = ", ".join(f"{k} {v:+.3f}" for k, v in run["loads_coarse_kPa"].items())
                fine = run["loads_fine"]
                extra = (f"; fine field min/max/RMS {fine['field_min_kPa']:+.4f}/{fine['field_max_kPa']:+.4f}/"
                         f"{fine['field_rms_kPa']:.4f} kPa" if "field_rms_kPa" in fine else "")
                L.append(f"- {name} [{label}]: {loads}{extra}; regions {run['regions']['fixed']} fixed / "
                         f"{run['regions']['diaphragm']} diaphragm / {run['regions']['rib_cage']} rib cage / "
                         f"{run['regions']['mediastinal']} mediastinal facets ({run['regions']['fixed_source']})")
    if not any(c["runs"] for c in cases.values()):
        del L[fe_start:]
    if info["targets"]:
        L += ["", "## Targets (issue 7)", "", "| case | target | reached |", "|---|---|---|"]
        for name, statement, ok in info["targets"]:
            L.append(f"| {name} | {statement} | {'yes' if ok else 'NO'} |")
    if info.get("notes"):
        L += ["", "Notes:", "", *[f"- {n}" for n in info["notes"]]]
    L += ["", "Commands (`# reused`: taken from the cache in the --out folder):", "", "```", *info["commands"], "```", ""]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(L))


STAGE_NAMES = ("masks", "meshing", "surfaces", "regions", "assembly", "coarse_fit", "fine_fit", "strain",
               "stress", "surface_error", "resampling", "total")


def _json_ready(value):
    if isinstance(value, dict):
        return {k: _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data",
                        help="folder with n25/ and copd/ (default ../shared/data from the project root)")
    parser.add_argument("--out", type=Path, default=Path("/tmp/lungfereg-validate-real"),
                        help="working folder for the run outputs and cached baselines")
    parser.add_argument("--cases", default="n25,copd1,copd2,copd3", help="comma-separated subset of "
                        + ",".join(CASES))
    parser.add_argument("--fine", default="pressure-field,pressure-field+shift,springs,hyperelastic+shift,none",
                        help="comma-separated fine methods, '+shift' appended for --hilum translate, '+deform' "
                             "for --hilum deform (hyperelastic only) (default "
                             "pressure-field,pressure-field+shift,springs,hyperelastic+shift,none; pressure-field "
                             "is the masks-only library default)")
    parser.add_argument("--fine-mesh-tets", type=int, default=None,
                        help="also run the first fine method with a mesh of about this many tets")
    parser.add_argument("--fine-mesh-cases", default="copd1", help="cases for --fine-mesh-tets")
    parser.add_argument("--floor-sizes", default="",
                        help="comma-separated mesh sizes (mm) at which to also report each case's Hausdorff floor")
    parser.add_argument("--mesher", choices=meshing.MESHERS, default="stuffing",
                        help="the runs' --mesher (gmsh: graded, boundary a third of the mesh size); the floors "
                             "use the same mesher")
    parser.add_argument("--surface-mesh-size", type=float, default=None, metavar="MM",
                        help="with --mesher gmsh: the runs' --surface-mesh-size (default: a third of the mesh size)")
    parser.add_argument("--hyperelastic-iterations", type=int, default=None, metavar="N",
                        help="the hyperelastic runs' --hyperelastic-iterations (default: the library's, 40 at most)")
    parser.add_argument("--hyperelastic-far-power", type=float, default=0.0, metavar="P",
                        help="--hyperelastic-far-power of the hyperelastic runs (default 0)")
    parser.add_argument("--no-niftyreg", action="store_true", help="skip the NiftyReg baseline")
    parser.add_argument("--baselines", default=",".join(BASELINE_LABELS),
                        help="comma-separated mask-only baselines of the COPD cases, of " + ",".join(BASELINE_LABELS)
                             + " (default all; empty: none)")
    parser.add_argument("--demons-sweep", action="store_true",
                        help="only run the demons settings sweep on --cases (meant: copd1,copd2) and write "
                             "--sweep-report")
    parser.add_argument("--sweep-report", type=Path,
                        default=REPO / "benchmarks" / "results" / "validate_real_demons_sweep.md")
    parser.add_argument("--threads", type=int, default=2, help="reg_f3d -omp threads and SimpleITK's default threads")
    parser.add_argument("--reuse", action="store_true", help="reuse FE runs and baselines cached in --out")
    parser.add_argument("--note", action="append", default=[], help="a line for the report's notes (repeatable)")
    parser.add_argument("--report", type=Path, default=REPO / "benchmarks" / "results" / "validate_real.md")
    args = parser.parse_args(argv)
    args.fine = [f.strip() for f in args.fine.split(",") if f.strip()]
    try:
        [parse_method(f, far_power=False) for f in args.fine]
    except ValueError as error:
        parser.error(f"{error}: a fine method of {', '.join(FINE_METHODS)}, optionally with +shift or +deform")
    names = [c.strip() for c in args.cases.split(",") if c.strip()]
    args.baselines = [b.strip() for b in args.baselines.split(",") if b.strip()]
    if [b for b in args.baselines if b not in BASELINE_LABELS]:
        parser.error(f"unknown baseline(s) {[b for b in args.baselines if b not in BASELINE_LABELS]}; choose from "
                     + ", ".join(BASELINE_LABELS))
    if args.no_niftyreg:
        args.baselines = [b for b in args.baselines if b != "niftyreg"]
    args.fine_mesh_cases = [c.strip() for c in args.fine_mesh_cases.split(",")]
    args.floor_sizes = [float(v) for v in args.floor_sizes.split(",") if v.strip()]
    unknown = [c for c in names if c not in CASES]
    if unknown:
        parser.error(f"unknown case(s) {unknown}; choose from {', '.join(CASES)}")
    if not (args.data / "copd").is_dir() and not (args.data / "n25").is_dir():
        log(f"SKIP: no data under {args.data} (see ../shared/data/README.md); pass --data")
        return 0
    args.out.mkdir(parents=True, exist_ok=True)
    sitk.ProcessObject.SetGlobalDefaultNumberOfThreads(args.threads)
    args.cases_list, args.argv = names, list(argv if argv is not None else sys.argv[1:])
    if args.demons_sweep:
        return demons_sweep(args)
    t0 = time.perf_counter()
    info = {"machine": machine(), "date": datetime.datetime.now().isoformat(timespec="seconds"),
            "command": " ".join(map(shlex.quote, [".venv/bin/python", "benchmarks/validate_real.py",
                                                  *(argv if argv is not None else sys.argv[1:])]))}
    log(f"machine: {info['machine']}")
    bindir = find_niftyreg() if "niftyreg" in args.baselines else None
    log(f"NiftyReg: {bindir or ('not found; its baseline is skipped' if 'niftyreg' in args.baselines else 'not asked for')}")
    cases = {}
    for name in names:
        try:
            cases[name] = validate_case(name, args, bindir)
        except Exception as exc:
            log(f"{name} FAILED: {type(exc).__name__}: {exc}")
            cases[name] = {"error": f"{type(exc).__name__}: {exc}", "runs": {}}
    info["total_s"] = time.perf_counter() - t0
    info["targets"] = targets(cases)
    info["commands"] = COMMANDS
    info["notes"] = args.note
    write_report(args.report, cases, info)
    args.report.with_suffix(".json").write_text(json.dumps(_json_ready({**info, "cases": cases}), indent=1))
    for name, statement, ok in info["targets"]:
        log(f"{'reached    ' if ok else 'NOT reached'}  {name} {statement}")
    log(f"report: {args.report}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
