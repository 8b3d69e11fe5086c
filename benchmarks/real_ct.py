"""The image step on a real clinical thorax CT with known breathing maps, against NiftyReg reg_f3d.

The EE scan is the real POPI CT (../shared/data/popi: 512 x 512 x 141, 0.98 x 0.98 x 2 mm, LPS, a
Philips scanner, real vessels, airways, noise and partial volume) with its lung mask. Only one
phase exists, so each EI scan is made from it by a breathing map of our own, different in kind
(``MAPS``), which is the truth:

- ``diaphragm``: the diaphragm-led descent of the lung bases, the whole body moved smoothly with it;
- ``rib-cage``: lateral (bucket-handle) and anterior (pump-handle) expansion of the rib cage;
- ``regional``: gravity-dependent expansion (the posterior, dependent lung of a supine patient
  expands more) plus two regional bursts of expansion, one per lung;
- ``sliding``: the lung descends and widens inside a chest wall that stays still (the motion is
  discontinuous at the lung surface, as the pleura lets it be).

Every EI lung's density follows mass conservation (HU + 1000 scaled by 1/J), every EI scan gets
its own Gaussian noise, and the pairs also vary the acquisition: ``rib-cage`` has an HU offset of
+40 between the phases, ``regional`` puts the EI scan on another grid (0.8 mm in-plane, 3 mm
slices averaged over their thickness, a shifted field of view). The diaphragm-led maps push the
lung bases past the last slice of the EI scan (the POPI bases sit 2 mm above the bottom of the
field of view), as in many clinical pairs.

Each pair goes through ``lungfereg run`` (image step, default options) and through reg_f3d
(``-ref EE -flo EI``, its defaults and any other of the named ``NIFTYREG_SETTINGS``), one subprocess each, in
turn per pair so that all see the same machine state; peak memory is each command's own (GNU time;
machine_info.timed_subprocess). Scored inside the EE lung against the truth: Pearson r and RMS error of each strain
component and of J, displacement RMS, the surface error of the predicted EI lung (the EE lung
surface moved by each method's displacement, against the EI mask's surface: Hausdorff in % of the
EE lung height, over the real surface, leaving out the part of the EI surface on the border of its
field of view and predicted points beyond it, and over the whole; and against the true EI surface,
the EE surface moved by the true map, whose floor is 0 where the EI mask's is not: ``regional``'s
EI mask on 3 mm slices loses detail the true map keeps), inverted elements (FE), run time and peak
memory.

Usage: ``.venv/bin/python benchmarks/real_ct.py [--maps diaphragm,rib-cage,regional,sliding]
[--slice-mm 0.6] [--skip-niftyreg] [--skip-lungfereg] [--niftyreg-settings default,lung,...] [--work DIR]
[--append] [--rescore-niftyreg] [--report benchmarks/results/real_ct.md]``. A pair already in ``DIR/<map>/pair``
is reused, and with ``--rescore-niftyreg`` the reg_f3d grids kept there.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import shlex
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np
import SimpleITK as sitk
from scipy import ndimage

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
sys.path.insert(0, str(REPO))
import machine_info  # noqa: E402
from niftyreg_benchmark import build_niftyreg, find_niftyreg  # noqa: E402

from LungFERegLib import distance, surfaces  # noqa: E402
from LungFERegLib.accuracy import pearson_r  # noqa: E402
from LungFERegLib.geometry import TENSOR_COMPONENTS, ImageGeometry  # noqa: E402
from LungFERegLib.io import read_image, read_mask, write_image  # noqa: E402
from LungFERegLib.registration_fields import field_strain, read_displacement_field  # noqa: E402
from LungFERegLib.strain import strain_measures  # noqa: E402

POPI = REPO.parent / "shared" / "data" / "popi"
COMPONENTS = (*TENSOR_COMPONENTS, "J")
#: reg_f3d settings for lung CT: 5 levels for the large breathing motion, control points 5 mm
#: apart, light bending energy, NMI (robust to the density change and to an HU offset).
NIFTYREG_LUNG = ["-ln", "5", "-sx", "5", "-be", "0.0005"]
#: Named reg_f3d settings (``--niftyreg-settings``; the report lists them in this order). Past
#: ``default`` and ``lung``, a sweep tuned on ``diaphragm`` only and scored on the other maps
#: (benchmarks/results/real_ct_niftyreg_sweep.md); NMI unless said otherwise, -le 0.01 its default.
NIFTYREG_SETTINGS = {
    "default": [],
    "lung": NIFTYREG_LUNG,
    "ln4-be0.005": ["-ln", "4", "-sx", "5", "-be", "0.005"],  # 4 levels, 10x the lung bending energy
    "ln4-sx10": ["-ln", "4", "-sx", "10", "-be", "0.001"],  # a coarser 10 mm grid, the default bending energy
    "ln4-lncc5": ["-ln", "4", "-sx", "5", "-be", "0.001", "--lncc", "-5"],  # LNCC (kernel sd 5 voxels) for NMI
    "ln4-be0.01": ["-ln", "4", "-sx", "5", "-be", "0.01", "-le", "0.01"],  # 20x the lung bending energy
    "ln5-be0.005": ["-ln", "5", "-sx", "5", "-be", "0.005"],  # the lung settings with 10x their bending energy
}
SLAB = 6  # EI slices per block when building an EI scan (about 1.6 M voxels)
SOFT_TISSUE_HU = 40.0  # what fills lung the sliding lung leaves behind against its still wall


# ----------------------------------------------------------------------------------- the maps

@dataclasses.dataclass(frozen=True)
class LungBox:
    """The EE lung's extent (LPS mm): x_mid the midline between the lungs, y_posterior its most
    posterior point, y_mid its A-P centre, depth its A-P extent, z_apex and height its S-I extent."""
    x_mid: float
    y_mid: float
    y_posterior: float
    depth: float
    z_apex: float
    height: float
    centres: tuple[tuple[float, float, float], tuple[float, float, float]]  # one per lung

    @classmethod
    def of(cls, mask: np.ndarray, geometry: ImageGeometry) -> "LungBox":
        labels, count = ndimage.label(mask)
        sizes = ndimage.sum(mask, labels, range(1, count + 1))
        two = np.argsort(sizes)[::-1][:2] + 1
        points = geometry.index_to_lps(np.argwhere(mask)[:, ::-1].astype(float))
        lo, hi = points.min(axis=0), points.max(axis=0)
        centres = tuple(tuple(geometry.index_to_lps(np.argwhere(labels == n).mean(axis=0)[None, ::-1])[0])
                        for n in two)
        return cls(x_mid=float(np.mean([c[0] for c in centres])), y_mid=float((lo[1] + hi[1]) / 2),
                   y_posterior=float(hi[1]), depth=float(hi[1] - lo[1]), z_apex=float(hi[2]),
                   height=float(hi[2] - lo[2]), centres=centres)


def _descent(x: np.ndarray, box: LungBox) -> np.ndarray:
    """0 at and above the apex, 1 at the EE lung base, growing as the square of the depth below
    the apex (C1 at the apex), at LPS points x (..., 3)."""
    s = np.maximum((box.z_apex - x[..., 2]) / box.height, 0.0)
    return s * s


def diaphragm_map(x: np.ndarray, box: LungBox) -> np.ndarray:
    """The bases descend 20 mm; the lower lung also widens a little, more to the front, and
    shears sideways (every strain component varies)."""
    d = _descent(x, box)
    ux = (0.03 * (x[..., 0] - box.x_mid) + 0.02 * (x[..., 1] - box.y_mid)) * d
    return np.stack([ux, 0.06 * (x[..., 1] - box.y_mid) * d, -20.0 * d], axis=-1)


def rib_cage_map(x: np.ndarray, box: LungBox) -> np.ndarray:
    """Lateral expansion led by the lower ribs, anterior expansion by the upper ribs (the spine,
    at the most posterior lung point, stays), a small descent."""
    s = np.clip((box.z_apex - x[..., 2]) / box.height, 0.0, 1.2)
    ux = 0.10 * (x[..., 0] - box.x_mid) * (0.3 + 0.7 * s)
    uy = 0.12 * (x[..., 1] - box.y_posterior) * (1.0 - 0.5 * s)
    return np.stack([ux, uy, -6.0 * _descent(x, box)], axis=-1)


def regional_map(x: np.ndarray, box: LungBox) -> np.ndarray:
    """Gravity-dependent descent (the posterior lung of a supine patient moves 1.8 x what the
    anterior does) plus a local burst of expansion in each lung (8 %, 30 mm wide)."""
    dependent = 1.0 + 0.8 * np.clip((x[..., 1] - box.y_mid) / box.depth + 0.5, 0.0, 1.0)
    u = np.zeros(x.shape, dtype=float)
    u[..., 2] = -12.0 * _descent(x, box) * dependent
    for centre in box.centres:
        r = x - np.asarray(centre)
        u += 0.08 * r * np.exp(-np.sum(r * r, axis=-1, keepdims=True) / (2 * 30.0 ** 2))
    return u


def sliding_map(x: np.ndarray, box: LungBox) -> np.ndarray:
    """The lung descends 15 mm at the base and widens sideways; applied to the lung only."""
    d = _descent(x, box)
    return np.stack([0.05 * (x[..., 0] - box.x_mid) * np.sqrt(d), 0.04 * (x[..., 1] - box.y_mid) * d,
                     -15.0 * d], axis=-1)


@dataclasses.dataclass(frozen=True)
class BreathingMap:
    """One synthetic EE -> EI pair: the map, what the body does, and how the EI scan differs."""
    name: str
    displacement: Callable[[np.ndarray, LungBox], np.ndarray]
    body_still: bool = False  # True: only the lung moves (sliding), the rest of the EI scan is the EE's
    noise_hu: float = 10.0
    hu_offset: float = 0.0
    ei_spacing: tuple[float, float, float] | None = None  # EI grid (i, j, k) mm; None = the EE grid
    ei_shift_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    description: str = ""


MAPS = {m.name: m for m in (
    BreathingMap("diaphragm", diaphragm_map, noise_hu=10.0,
                 description="diaphragm-led, 20 mm at the bases, body moved smoothly, bases leave the EI field of view"),
    BreathingMap("rib-cage", rib_cage_map, noise_hu=20.0, hu_offset=40.0,
                 description="rib-cage-led (lateral + anterior), +40 HU offset and 20 HU noise in the EI scan"),
    BreathingMap("regional", regional_map, ei_spacing=(0.8, 0.8, 3.0), ei_shift_mm=(7.0, -5.0, 4.0),
                 description="gravity-dependent + two regional bursts, EI on a 0.8 x 0.8 x 3 mm grid (3 mm thick slices)"),
    BreathingMap("sliding", sliding_map, body_still=True,
                 description="lung slides down and out inside a still chest wall (discontinuous at the pleura)"),
)}


# ------------------------------------------------------------------------------- the EI scan

def inverse_points(x: np.ndarray, displacement: Callable[[np.ndarray], np.ndarray], tol_mm: float = 1e-3,
                   iterations: int = 50) -> np.ndarray:
    """EE points X with X + u(X) = x for LPS points x (n, 3), by fixed-point iteration (converges
    while |grad u| < 1, true of every map here)."""
    X = x - displacement(x)
    for _ in range(iterations):
        new = x - displacement(X)
        step = float(np.max(np.abs(new - X))) if len(X) else 0.0
        X = new
        if step < tol_mm:
            break
    return X


def map_gradient(x: np.ndarray, displacement: Callable[[np.ndarray], np.ndarray], h: float = 0.25) -> np.ndarray:
    """grad u (n, 3, 3), [component, LPS axis], of a map at LPS points x (n, 3), by central
    differences of step h mm (exact to O(h^2))."""
    grad = np.empty((len(x), 3, 3))
    for axis in range(3):
        e = np.zeros(3)
        e[axis] = h
        grad[:, :, axis] = (displacement(x + e) - displacement(x - e)) / (2 * h)
    return grad


def jacobian_at(x: np.ndarray, displacement: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    """det(I + grad u) at LPS points (n, 3) (``map_gradient``)."""
    return np.linalg.det(map_gradient(x, displacement) + np.eye(3))


def _sample(volume: np.ndarray, geometry: ImageGeometry, points: np.ndarray, outside: float | None) -> np.ndarray:
    """Trilinear value of ``volume`` (k, j, i) at LPS points (n, 3); beyond the grid the nearest
    edge value (outside None) or ``outside``."""
    kji = geometry.lps_to_index(points)[:, ::-1].T
    mode = "nearest" if outside is None else "constant"
    return ndimage.map_coordinates(volume, kji, order=1, mode=mode, cval=0.0 if outside is None else outside)


def ei_grid(ee: ImageGeometry, spacing: tuple[float, float, float] | None, shift_mm) -> ImageGeometry:
    """The EI scan's grid: the EE's, or the same field of view at another spacing, shifted."""
    if spacing is None:
        return ee
    extent = np.asarray(ee.size) * np.asarray(ee.spacing)
    size = tuple(int(n) for n in np.ceil(extent / np.asarray(spacing)))
    origin = np.asarray(ee.origin) + ee.direction_matrix @ (np.asarray(shift_mm) + 0.5 * (np.asarray(spacing)
                                                                                          - np.asarray(ee.spacing)))
    return ImageGeometry(size, tuple(float(s) for s in spacing), tuple(float(o) for o in origin), ee.direction)


def make_ei_scan(ct: np.ndarray, mask: np.ndarray, geometry: ImageGeometry, breathing: BreathingMap,
                 box: LungBox, seed: int) -> tuple[np.ndarray, np.ndarray, ImageGeometry]:
    """The EI CT (int16 HU) and lung mask (uint8) of one map on its EI grid, block by block.

    Each EI voxel x takes the EE tissue at X = phi^-1(x) (trilinear), lung density scaled by 1/J
    (mass conservation: HU + 1000 is proportional to density), then the offset and noise. A thick
    EI slice averages three samples across its thickness. EE tissue beyond the EE scan takes the
    edge value, as a scanner sees more body; the EI mask there is empty."""
    g = ei_grid(geometry, breathing.ei_spacing, breathing.ei_shift_mm)
    u = lambda p: breathing.displacement(p, box)  # noqa: E731
    ct_f = ct.astype(np.float32)
    mask_f = mask.astype(np.float32)
    thick = breathing.ei_spacing is not None and breathing.ei_spacing[2] > geometry.spacing[2]
    offsets = (-g.spacing[2] / 3, 0.0, g.spacing[2] / 3) if thick else (0.0,)
    rng = np.random.default_rng(seed)
    ei_ct = np.empty(g.array_shape, np.int16)
    ei_mask = np.empty(g.array_shape, np.uint8)
    ni, nj = g.size[0], g.size[1]
    j, i = np.meshgrid(np.arange(nj), np.arange(ni), indexing="ij")
    for k0 in range(0, g.size[2], SLAB):
        k1 = min(k0 + SLAB, g.size[2])
        kk = np.arange(k0, k1)[:, None, None] * np.ones((1, nj, ni))
        ijk = np.stack([np.broadcast_to(i, kk.shape), np.broadcast_to(j, kk.shape), kk], -1).reshape(-1, 3)
        hu = np.zeros(len(ijk))
        lung = np.zeros(len(ijk))
        for dz in offsets:
            x = g.index_to_lps(ijk) + g.direction_matrix[:, 2] * dz
            X = inverse_points(x, u)
            in_lung = _sample(mask_f, geometry, X, 0.0)
            tissue = _sample(ct_f, geometry, X, None)
            density = np.where(in_lung > 0, (tissue + 1000.0) / jacobian_at(X, u) - 1000.0, tissue)
            value = in_lung * density + (1 - in_lung) * tissue
            if breathing.body_still:  # outside the moved lung: the EE scan where it is, lung left behind filled
                here = _sample(ct_f, geometry, x, None)
                was_lung = _sample(mask_f, geometry, x, 0.0)
                still = was_lung * SOFT_TISSUE_HU + (1 - was_lung) * here
                value = np.where(in_lung > 0.5, density, still)
            hu += value / len(offsets)
            lung += in_lung / len(offsets)
        hu += breathing.hu_offset + rng.normal(0.0, breathing.noise_hu, len(hu))
        ei_ct[k0:k1] = np.clip(np.rint(hu), -1024, 3071).reshape(k1 - k0, nj, ni)
        ei_mask[k0:k1] = (lung > 0.5).reshape(k1 - k0, nj, ni)
    return ei_ct, ei_mask, g


def truth_at(points: np.ndarray, breathing: BreathingMap, box: LungBox) -> tuple[np.ndarray, dict]:
    """The true u (n, 3) LPS mm and its strain measures (``strain.strain_measures``: the small
    strain's components, J, principal strains) at LPS points (n, 3), from the map itself
    (``map_gradient``)."""
    u = lambda p: breathing.displacement(p, box)  # noqa: E731
    return u(points), strain_measures(map_gradient(points, u))


def field_at_voxels(u: np.ndarray, geometry: ImageGeometry, mask: np.ndarray) -> tuple[np.ndarray, dict]:
    """A displacement field's values (n, 3) and its central-difference strain (the same as
    ``registration_fields.field_strain``) at the voxels of ``mask``, in slabs of slices so that
    the gradient of a clinical grid never sits in memory whole. u: (k, j, i, 3) LPS mm."""
    values, strains = [], []
    step = 16
    for k0 in range(0, mask.shape[0], step):
        k1 = min(k0 + step, mask.shape[0])
        if not mask[k0:k1].any():
            continue
        lo, hi = max(k0 - 1, 0), min(k1 + 1, mask.shape[0])
        origin = geometry.index_to_lps(np.array([[0.0, 0.0, lo]]))[0]
        slab = ImageGeometry((geometry.size[0], geometry.size[1], hi - lo), geometry.spacing, tuple(origin),
                             geometry.direction)
        inner = mask[k0:k1]
        strain = field_strain(np.asarray(u[lo:hi], dtype=float), slab)
        values.append(np.asarray(u[k0:k1][inner], dtype=float))
        strains.append({c: strain[c][k0 - lo:k1 - lo][inner] for c in COMPONENTS})
    return np.concatenate(values), {c: np.concatenate([s[c] for s in strains]) for c in COMPONENTS}


def resliced(ct: np.ndarray, mask: np.ndarray, geometry: ImageGeometry, slice_mm: float):
    """The EE pair at another slice spacing (same field of view): CT linear, mask nearest."""
    size = list(geometry.size)
    spacing = list(geometry.spacing)
    size[2] = int(round(size[2] * spacing[2] / slice_mm))
    spacing[2] = slice_mm
    g = ImageGeometry(tuple(size), tuple(spacing), geometry.origin, geometry.direction)

    def resample(array, interpolator, dtype):
        image = sitk.GetImageFromArray(array)
        image.SetSpacing(geometry.spacing)
        image.SetOrigin(geometry.origin)
        image.SetDirection(geometry.direction)
        out = sitk.Resample(image, g.size, sitk.Transform(), interpolator, g.origin, g.spacing, g.direction, 0, dtype)
        return sitk.GetArrayFromImage(out)

    return (resample(ct, sitk.sitkLinear, sitk.sitkInt16), resample(mask.astype(np.uint8), sitk.sitkNearestNeighbor,
                                                                     sitk.sitkUInt8).astype(bool), g)


# ------------------------------------------------------------------------------------ scoring

def versus_truth(strain: dict, truth: dict, keep: np.ndarray) -> dict:
    """Pearson r and RMS error of each strain component and of J over the lung voxels ``keep``."""
    return {c: {"r": pearson_r(truth[c][keep], strain[c][keep]),
                "rms": float(np.sqrt(np.mean((strain[c][keep] - truth[c][keep]) ** 2)))} for c in COMPONENTS}


def lung_surfaces(ee_mask: np.ndarray, ee: ImageGeometry, ei_mask: np.ndarray, ei: ImageGeometry) -> tuple:
    """The EE mask's surface points and triangles (LPS mm) and the EI mask's that every method's
    surface error is measured with (``surfaces.mask_surface``, twice the EE voxel)."""
    size = min(ee.spacing) * 2
    return (*surfaces.mask_surface(ee_mask, ee, size_mm=size), *surfaces.mask_surface(ei_mask, ei, size_mm=size))


def _inside(points: np.ndarray, grid: ImageGeometry, margin: float) -> np.ndarray:
    """(p,) whether points (p, 3) LPS mm lie at least ``margin`` voxels inside the grid."""
    ijk = grid.lps_to_index(points)
    return np.all((ijk >= margin) & (ijk <= np.asarray(grid.size) - 1 - margin), axis=1)


def surface_error(u: np.ndarray, ee: ImageGeometry, truth: "Truth") -> dict:
    """Hausdorff (% of the EE lung height) of the EE lung surface (``lung_surfaces``) moved by ``u``
    (k, j, i, 3) on the EE grid: against the EI mask's surface over the whole and over the real
    surface (``moved_surface_error``), and against the true EI surface (``true_surface_error``)."""
    ee_points, ee_triangles, ei_points, ei_triangles = truth.surfaces
    moved = ee_points + np.stack([_sample(u[..., a], ee, ee_points, None) for a in range(3)], -1)
    return (moved_surface_error(moved, ei_points, ei_triangles, truth.ei_geometry, truth.height_mm)
            | true_surface_error(moved, truth.true_surface, ee_triangles, truth.ei_geometry, truth.height_mm))


def true_surface_error(moved: np.ndarray, true_moved: np.ndarray, triangles: np.ndarray, ei: ImageGeometry,
                       height_mm: float) -> dict:
    """Hausdorff (% of the EE lung height) of the EE surface points moved by a method, (p, 3) LPS
    mm, against the same points moved by the true map, both as surfaces with the EE triangles:
    point-to-surface both ways, over the points the truth keeps within 1.5 slices of the EI
    grid's border. The EI mask, drawn on its own grid, loses a slice's worth of detail; this
    does not, so its floor is 0."""
    kept = _inside(true_moved, ei, 1.5)
    a = distance.point_to_surface_distance(moved[kept], true_moved, triangles)
    b = distance.point_to_surface_distance(true_moved[kept], moved, triangles)
    return {"hausdorff_percent_true": 100.0 * max(a.max(), b.max()) / height_mm,
            "mean_mm_true": float(np.concatenate([a, b]).mean())}


def moved_surface_error(moved: np.ndarray, ei_points: np.ndarray, ei_triangles: np.ndarray, ei: ImageGeometry,
                        height_mm: float) -> dict:
    """``surface_error`` of the EE surface points already moved, (p, 3) LPS mm: given the true map's
    own displacement, the floor of the surface columns (the EI mask is the EE mask pushed through
    the map and drawn on the EI grid, so even the truth does not land on its surface exactly)."""

    whole = distance.surface_errors(moved, ei_points, ei_triangles, characteristic_length_mm=height_mm)
    real_ei, real_moved = _inside(ei_points, ei, 1.5), _inside(moved, ei, 1.5)
    a = distance.directed_distances(moved[real_moved], ei_points[real_ei])
    b = distance.directed_distances(ei_points[real_ei], moved[real_moved])
    return {"hausdorff_percent_whole": whole["hausdorff_percent"],
            "hausdorff_percent_real": 100.0 * max(a.max(), b.max()) / height_mm,
            "mean_mm_real": float(np.concatenate([a, b]).mean()),
            "cut_fraction_ei": float(1 - real_ei.mean())}


# -------------------------------------------------------------------------------------- runs

def write_pair(folder: Path, ct, mask, geometry, breathing: BreathingMap, box: LungBox, seed: int) -> dict:
    """Write ee_ct, ee_mask, ei_ct and ei_mask into folder (kept for a rerun); returns paths."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = {n: folder / f"{n}.nii.gz" for n in ("ee_ct", "ee_mask", "ei_ct", "ei_mask")}
    if all(p.exists() for p in paths.values()):
        return paths
    t0 = time.perf_counter()
    ei_ct, ei_mask, g_ei = make_ei_scan(ct, mask, geometry, breathing, box, seed)
    write_image(paths["ee_ct"], ct.astype(np.int16), geometry)
    write_image(paths["ee_mask"], mask.astype(np.uint8), geometry)
    write_image(paths["ei_ct"], ei_ct, g_ei)
    write_image(paths["ei_mask"], ei_mask, g_ei)
    print(f"  made {folder.name} in {time.perf_counter() - t0:.0f} s", flush=True)
    return paths


@dataclasses.dataclass(frozen=True)
class Truth:
    """What every method is scored against, at the EE lung voxels (mask order)."""
    mask: np.ndarray  # (k, j, i) EE lung
    u: np.ndarray  # (n, 3) LPS mm
    strain: dict  # name -> (n,)
    surfaces: tuple  # ``lung_surfaces``: EE points and triangles, EI points and triangles
    true_surface: np.ndarray  # (p, 3) the EE surface points moved by the true map, LPS mm
    ei_geometry: ImageGeometry
    height_mm: float


def score(u_grid: np.ndarray, geometry: ImageGeometry, truth: Truth, covered: np.ndarray | None = None,
          strain: dict | None = None) -> dict:
    """A method's accuracy: u_grid (k, j, i, 3) LPS mm on the EE grid; strain (n,) per component
    at the lung voxels, or None for the central-difference strain of u_grid; covered: (n,) lung
    voxels where the method gives a result (the FE lung mask), all when None."""
    u, grid_strain = field_at_voxels(u_grid, geometry, truth.mask)
    strain = strain if strain is not None else grid_strain
    keep = np.ones(len(u), bool) if covered is None else covered
    return {"strain": versus_truth(strain, truth.strain, keep),
            "rms_J": float(np.sqrt(np.mean((strain["J"][keep] - truth.strain["J"][keep]) ** 2))),
            "displacement_rms_mm": float(np.sqrt(np.mean(np.sum((u[keep] - truth.u[keep]) ** 2, -1)))),
            "scored_fraction": float(keep.mean()),
            "surface": surface_error(u_grid, geometry, truth)}


def run_lungfereg(paths: dict, out: Path, logs: Path, *extra: str) -> tuple[dict, dict]:
    command = [sys.executable, "-m", "LungFERegLib.cli", "run", "--ee", paths["ee_mask"], "--ei", paths["ei_mask"],
               "--ct", paths["ee_ct"], "--ct-ei", paths["ei_ct"], "--out", out, "--overwrite", "--quiet", *extra]
    wall, peak = machine_info.timed_subprocess(command, logs / f"lungfereg{''.join(extra)}.log")
    summary = json.loads((out / "summary.json").read_text())
    return {"time_s": wall, "peak_gb": peak, "command": shlex.join(map(str, command))}, summary


def fe_fields(out: Path, mask: np.ndarray) -> tuple[np.ndarray, dict, np.ndarray]:
    """The run's displacement (k, j, i, 3), its strain volumes at the EE lung voxels (n,) and which
    of those its lung mask covers (n,) (the strain volumes are 0 outside it)."""
    u, _ = read_image(out / "displacement.nii.gz")
    strain = {c: read_image(out / f"strain_{c}.nii.gz")[0][mask].astype(float) for c in TENSOR_COMPONENTS}
    strain["J"] = read_image(out / "jacobian.nii.gz")[0][mask].astype(float)
    return u, strain, read_mask(out / "lung_mask.nii.gz")[0][mask]


def run_niftyreg(bindir: Path, paths: dict, setting: str, work: Path, logs: Path, threads: int,
                 rescore: bool = False) -> tuple[dict, np.ndarray] | None:
    """reg_f3d with the named ``NIFTYREG_SETTINGS`` on one pair; its control-point grid is kept per
    setting (``cpp_<setting>.nii.gz``, a few MB, with the run's time and peak in ``cpp_<setting>.json``).
    rescore: take the kept grid instead of running reg_f3d (a new score without a rerun, its time
    the kept run's); None when there is none. Returns ({time_s, peak_gb, command}, u (k, j, i, 3)
    LPS mm on the EE grid)."""
    settings = NIFTYREG_SETTINGS[setting]
    cpp, record, disp = work / f"cpp_{setting}.nii.gz", work / f"cpp_{setting}.json", work / "disp.nii.gz"
    if rescore:
        if not (cpp.exists() and record.exists()):
            return None
        run = json.loads(record.read_text()) | {"rescored": True}
        if run.get("settings") != settings:
            raise SystemExit(f"{cpp} was made with reg_f3d settings {run.get('settings')}, not {setting}'s {settings}")
    else:
        command = [bindir / "reg_f3d", "-ref", paths["ee_ct"], "-flo", paths["ei_ct"], "-cpp", cpp,
                   "-res", work / "res.nii.gz", "-omp", str(threads), *settings]
        wall, peak = machine_info.timed_subprocess(command, logs / f"reg_f3d_{'_'.join(settings) or 'default'}.log")
        run = {"time_s": wall, "peak_gb": peak, "command": shlex.join(map(str, command)), "settings": settings}
    wall_disp, _ = machine_info.timed_subprocess([bindir / "reg_transform", "-ref", paths["ee_ct"], "-disp", cpp, disp],
                                                 logs / "reg_transform.log")
    if not rescore:
        run["time_s"] += wall_disp
        record.write_text(json.dumps(run))
    u, _ = read_displacement_field(disp)
    return run, u


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--maps", default=",".join(MAPS))
    parser.add_argument("--slice-mm", type=float, default=None, help="reslice the EE pair to this slice spacing first")
    parser.add_argument("--skip-niftyreg", action="store_true")
    parser.add_argument("--skip-lungfereg", action="store_true", help="run only reg_f3d (e.g. a sweep of its settings)")
    parser.add_argument("--niftyreg-settings", default="default,lung",
                        help=f"comma-separated names of NIFTYREG_SETTINGS: {', '.join(NIFTYREG_SETTINGS)}")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--work", type=Path, default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--report", type=Path, default=REPO / "benchmarks" / "results" / "real_ct.md")
    parser.add_argument("--fe-variant", action="append", default=[], metavar="ARGS",
                        help="also run `lungfereg run ARGS` (e.g. '--hilum translate'; repeatable)")
    parser.add_argument("--rescore-niftyreg", action="store_true",
                        help="score the reg_f3d control grids an earlier run kept in --work instead of running reg_f3d")
    parser.add_argument("--append", action="store_true",
                        help="keep the rows of the report's .json for maps not run now (a long benchmark in parts)")
    args = parser.parse_args(argv)
    unknown = set(args.niftyreg_settings.split(",")) - set(NIFTYREG_SETTINGS)
    if args.rescore_niftyreg and args.skip_niftyreg:
        parser.error("--rescore-niftyreg scores kept reg_f3d grids, which --skip-niftyreg skips; give one of them")
    if unknown:
        parser.error(f"unknown --niftyreg-settings {', '.join(sorted(unknown))}; known: {', '.join(NIFTYREG_SETTINGS)}")
    work = args.work or Path(tempfile.mkdtemp(prefix="real_ct_"))
    ct, g = read_image(POPI / "popi_phase00_ct.nii.gz")
    mask, _ = read_mask(POPI / "popi_phase00_lung_mask.nii.gz")
    if args.slice_mm:
        ct, mask, g = resliced(ct, mask, g, args.slice_mm)
    box = LungBox.of(mask, g)
    bindir = None
    if not args.skip_niftyreg:
        venv = REPO.parent / "niftyreg-venv"
        bindir = find_niftyreg(venv) or build_niftyreg(venv)
    kept = json.loads(args.report.with_suffix(".json").read_text()) if args.append else []
    rows = list(kept)  # a map's kept row stays in the report until its new row replaces it
    earlier = {r["map"]: r for r in kept}  # with --append a map keeps the methods not run now (same pair)
    for name in args.maps.split(","):
        breathing = MAPS[name]
        n = list(MAPS).index(name)  # the seed of a map's noise does not depend on which maps run
        folder = work / name
        paths = write_pair(folder / "pair", ct, mask, g, breathing, box, args.seed + n)
        ei_mask, g_ei = read_mask(paths["ei_mask"])
        u_true, strain_true = truth_at(g.index_to_lps(np.argwhere(mask)[:, ::-1].astype(float)), breathing, box)
        surfaces_ = lung_surfaces(mask, g, ei_mask, g_ei)
        true_surface = surfaces_[0] + breathing.displacement(surfaces_[0], box)
        truth = Truth(mask, u_true, strain_true, surfaces_, true_surface, g_ei, box.height)
        truth_surface = moved_surface_error(true_surface, *surfaces_[2:], g_ei, box.height)
        logs = folder / "logs"
        logs.mkdir(exist_ok=True)
        row = {"map": name, "benchmark_command": machine_info.report_lines("real_ct.py")[0].split("`")[1],
               "description": breathing.description, "grid": list(g.size), "spacing": list(g.spacing),
               "ei_grid": list(g_ei.size), "ei_spacing": list(g_ei.spacing), "lung_voxels": int(mask.sum()),
               "truth_mean_J": float(strain_true["J"].mean()),
               "truth_max_u_mm": float(np.sqrt((u_true ** 2).sum(-1)).max()), "truth_surface": truth_surface}
        variants = {} if args.skip_lungfereg else ({"lungfereg": ()} | ({"lungfereg --no-fit-hu-offset": ("--no-fit-hu-offset",)} if breathing.hu_offset else {})
                    | {f"lungfereg {v}": tuple(shlex.split(v)) for v in args.fe_variant})
        for method, extra in variants.items():
            run, summary = run_lungfereg(paths, folder / ("fe" + "".join(extra)), logs, *extra)
            u, strain, covered = fe_fields(folder / ("fe" + "".join(extra)), mask)
            row[method] = {**run, **score(u, g, truth, covered, strain),
                           "inverted_elements": summary.get("mesh", {}).get("inverted_elements"),
                           "fine": summary.get("options", {}).get("fine"),
                           "summary_surface_error": summary.get("surface_error"),
                           "summary_mask_surface_error": summary.get("mask_surface_error"),
                           "field_of_view": summary.get("field_of_view"),
                           "ei_offset": {k: summary["loads"]["fine_info"].get(k) for k in ("ei_offset_HU", "ei_offset_suggested_HU")},
                           "timings_s": summary.get("timings_s")}
            print(f"  {name} {method}: {run['time_s']:.0f} s, {run['peak_gb']:.2f} GB, "
                  f"r(zz) {row[method]['strain']['zz']['r']:.3f}, u rms {row[method]['displacement_rms_mm']:.3f}", flush=True)
            del u, strain
        for setting in args.niftyreg_settings.split(",") if bindir else ():
            ran = run_niftyreg(bindir, paths, setting, folder, logs, args.threads, args.rescore_niftyreg)
            if ran is None:
                print(f"  {name} reg_f3d {setting}: no kept control grid in {folder} to rescore", flush=True)
                continue
            run, u = ran
            row[f"reg_f3d {setting}"] = {**run, **score(u, g, truth)}
            print(f"  {name} reg_f3d {setting}: {run['time_s']:.0f} s, {run['peak_gb']:.2f} GB, r(zz) "
                  f"{row[f'reg_f3d {setting}']['strain']['zz']['r']:.3f}, u rms "
                  f"{row[f'reg_f3d {setting}']['displacement_rms_mm']:.3f}", flush=True)
        row |= kept_methods(earlier.get(name, {}), row)
        rows = with_row(rows, row)
        write_report(args, rows, bindir)
    return 0


def with_row(rows: list[dict], row: dict) -> list[dict]:
    """rows with row in place of the row of its map, or added at the end when its map has none."""
    at = next((i for i, r in enumerate(rows) if r["map"] == row["map"]), len(rows))
    return [*rows[:at], row, *rows[at + 1:]]


def is_method(key: str) -> bool:
    """Whether a row's key holds a method's scores (``lungfereg ...`` or ``reg_f3d <setting>``)."""
    return key.startswith(("lungfereg", "reg_f3d "))


def kept_methods(earlier: dict, row: dict) -> dict:
    """The methods of a map's earlier row (``--append``) that row did not run now, marked earlier_run."""
    return {m: dict(v, earlier_run=True) for m, v in earlier.items() if is_method(m) and m not in row}


def report_methods(rows: list[dict]) -> list[str]:
    """The methods present in rows: ours in the order run, then reg_f3d in the order of NIFTYREG_SETTINGS
    (a setting no longer named there last)."""
    present = dict.fromkeys(m for r in rows for m in r if is_method(m))
    ours = [m for m in present if m.startswith("lungfereg")]
    named = [f"reg_f3d {n}" for n in NIFTYREG_SETTINGS]
    return [*ours, *(m for m in named if m in present), *(m for m in present if m.startswith("reg_f3d ") and m not in named)]


def settings_line(methods: list[str]) -> str:
    """The reg_f3d settings in the report with their arguments, e.g. ``default` (none); `lung` `-ln 5 ...``."""
    names = [m.removeprefix("reg_f3d ") for m in methods if m.startswith("reg_f3d ")]
    return "; ".join(f"`{n}` " + (f"`{' '.join(NIFTYREG_SETTINGS[n])}`" if NIFTYREG_SETTINGS.get(n) else
                                  "(its defaults)" if n in NIFTYREG_SETTINGS else "(no longer named)") for n in names)


def _percent(value: float | None) -> str:
    """A table cell: value with two decimals, or '–' for a score a kept row has not got."""
    return "–" if value is None else f"{value:.2f}"


def write_report(args, rows: list[dict], bindir: Path | None) -> None:
    methods = report_methods(rows)
    lines = [f"# The image step on a real clinical CT (POPI) with known breathing maps{' at ' + str(args.slice_mm) + ' mm slices' if args.slice_mm else ''}",
             "", f"- date: {datetime.date.today()}", *machine_info.report_lines("real_ct.py")[1:],
             *[f"- command: `{c}`" for c in dict.fromkeys(r.get("benchmark_command", "") for r in rows) if c],
             f"- NiftyReg: {bindir or 'not run now'}; `-omp {args.threads}`; settings: {settings_line(methods) or 'none'}"
             + ("; rows marked * are kept from an earlier run on the same pair (`--append`)"
                if any(r[m].get("earlier_run") for r in rows for m in r if is_method(m)) else "")
             + ("; rows marked † score a reg_f3d control grid kept from an earlier run (`--rescore-niftyreg`), with "
                "that run's time" if any(r[m].get("rescored") for r in rows for m in r if is_method(m)) else ""),
             "- scored inside the EE lung against the truth; surface: Hausdorff % of the EE lung height, against the EI "
             "mask's surface (real: its cut by the field of view left out; whole) and against the EE surface moved by "
             "the true map (true: point-to-surface both ways, the cut left out); r '–': the "
             "map's true component is 0 everywhere (r undefined)",
             "", "| map | method | r(ε_xx) | r(ε_yy) | r(ε_zz) | r(ε_xy) | r(ε_xz) | r(ε_yz) | RMS(ε_zz) | RMS(J) | u RMS (mm) | HD real % | HD whole % | HD true % | inverted | time (s) | peak (GB) |",
             "|---|---|" + "---|" * 15]
    for r in rows:
        for m in methods:
            if m not in r:
                continue
            s = r[m]
            rs = " | ".join("–" if not np.isfinite(s["strain"][c]["r"]) else f"{s['strain'][c]['r']:.3f}"
                            for c in TENSOR_COMPONENTS)
            lines.append(f"| {r['map']} | {m}{'*' if s.get('earlier_run') else ''}{'†' if s.get('rescored') else ''} | {rs} | {s['strain']['zz']['rms']:.4f} | {s['rms_J']:.4f} | "
                         f"{s['displacement_rms_mm']:.3f} | {s['surface']['hausdorff_percent_real']:.2f} | "
                         f"{s['surface']['hausdorff_percent_whole']:.2f} | "
                         f"{_percent(s['surface'].get('hausdorff_percent_true'))} | {s.get('inverted_elements', 'n/a')} | "
                         f"{s['time_s']:.0f} | {s['peak_gb']:.2f} |")
    lines += ["", "Pairs:", ""] + [f"- `{r['map']}`: {r['description']}; grid {r['grid']} at "
                                    f"{[round(v, 3) for v in r['spacing']]} mm, {r['lung_voxels']} lung voxels, "
                                    f"true mean J {r['truth_mean_J']:.3f}, max |u| {r['truth_max_u_mm']:.1f} mm"
                                    + (f"; the true map itself scores HD {r['truth_surface']['hausdorff_percent_real']:.2f} % "
                                       f"real, {r['truth_surface']['hausdorff_percent_whole']:.2f} % whole (the floor of "
                                       "those columns)" if "truth_surface" in r else "")
                                    for r in rows]
    lines += ["", "Stage times of `lungfereg run` (s):", ""]
    for r in rows:
        t = r.get("lungfereg", {}).get("timings_s") or {}
        if t:
            lines.append(f"- `{r['map']}`: " + ", ".join(f"{k} {v:.1f}" for k, v in t.items()))
    args.report.parent.mkdir(parents=True, exist_ok=True)
    args.report.write_text("\n".join(lines) + "\n")
    args.report.with_suffix(".json").write_text(json.dumps(rows, indent=1, default=str))


if __name__ == "__main__":
    raise SystemExit(main())
