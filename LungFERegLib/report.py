"""The picture report of one run: ``report.png``, and ``report.html`` beside it (``report_page``).

report.png is drawn with matplotlib's Agg backend (no display needed), ``FIGURE_WIDTH_IN`` wide
at ``DPI`` (2000 px, text of 9-20 pt); its height follows the lung's proportions, the maps at
most ``MAX_MAPS_HEIGHT_IN`` tall (measured: 2000 x 2532 px and 1.4 MB, report.html 1.9 MB, with
the POPI CT of 512 x 512 x 141 voxels under the maps; 0.9 MB over a mask). From the top:

- maps of J, ε_zz, ε_xx and ε_yy (columns) on three planes through the lung (rows: axial,
  coronal, sagittal), drawn semi-transparently over the EE CT in grey (lung window
  ``LUNG_WINDOW_HU``) when the run had one, else over the lung mask; the lung outline (the
  output lung mask) in black on every plane, the world direction at each edge, a mm scale bar,
  and one colour bar per quantity, its limits over all lung voxels (not one plane);
- histograms of the strain components, of J and of the surface distance; the boundary regions;
- the coarse loads; the predicted EI surface coloured by its distance to the EI surface (with
  the landmarks when the run had them); recovered vs true ε_zz and J (a phantom's extras), or
  the timings and the key numbers.

Planes and frames. Each world (LPS) axis x, y, z is matched with one numpy axis of the output
grid, (k, j, i): the one-to-one matching with the largest sum of |cos| between the grid axes'
directions and the world axes (``grid_axes_of_world``; two world axes never share a grid axis,
also at 45 degrees). The axial plane is the grid plane normal to the axis matched with z, the
coronal with y, the sagittal with x. Each plane is a slice of the grid's own voxels, with no
resampling, and its axes are transposed and flipped so that it follows the radiological
convention: the axial plane seen from the feet and the coronal from the front (the patient's
right on the picture's left; anterior, resp. superior, up), the sagittal from the patient's
left (anterior on the left, superior up). Its pixels are drawn at their size in mm (matplotlib
``extent`` from the grid spacings, ``aspect="equal"``), so every plane has its physical
proportions whatever the voxel size. On a grid whose direction is a signed permutation this is
exact; on an oblique grid the planes are the grid's, tilted against the world planes by at most
the obliquity angle that the picture's title then states, and the letters at the edges name the
world direction closest to each edge.

The planes cut the lung's centre (the centroid of the lung voxels) unless the centroid's plane
holds less than half the largest cross-section of the lung along that axis (the sagittal plane
between two lungs): then the plane of the largest cross-section. Each picture is cropped to the
lung's bounding box with a margin. Only the three planes are read from the volumes
(``GriddedCellFields.plane``), so the report costs about the same on any grid size.
"""

from __future__ import annotations

import itertools
import logging
import math
import time
from dataclasses import dataclass, replace
from io import BytesIO
from pathlib import Path
from typing import Callable, Union

import numpy as np

from .field_of_view import cut_description
from .io import atomic_file
from .regions import REGION_NAMES

log = logging.getLogger(__name__)

#: The EE CT under the maps: an array (k, j, i) on the output grid, or a function (start, stop)
#: -> the box ``array[k0:k1, j0:j1, i0:i1]`` of it, start = (k0, j0, i0), stop = (k1, j1, i1)
#: (``io.read_image_box`` of its file), so that only the box around the lung is read.
CTSource = Union[np.ndarray, Callable[[tuple, tuple], np.ndarray]]

#: Width (in) and resolution of report.png: 2000 px wide.
FIGURE_WIDTH_IN = 20.0
DPI = 100
#: The three rows of maps together are at most this tall (in); a taller lung is drawn smaller.
MAX_MAPS_HEIGHT_IN = 13.0
#: Grey window of the EE CT under the maps (HU), from air and lung to soft tissue.
LUNG_WINDOW_HU = (-1000.0, 200.0)
#: A background image whose smallest value on the planes is above this is not taken for a CT in
#: HU, and is windowed from its 1st to its 99th percentile instead.
HU_AIR_BELOW = -500.0
#: Opacity of the maps over the CT (over a mask they are opaque).
OVERLAY_ALPHA = 0.7
#: Margin around the lung's bounding box in each picture: this share of the lung's largest
#: extent, at least ``MIN_MARGIN_MM``.
MARGIN_FRACTION, MIN_MARGIN_MM = 0.06, 3.0

#: The maps, one column each: (field of ``grid_strain``, column title, colour-bar label); colours
#: from ``colour_scale``.
MAP_FIELDS = (
    ("J", "J = det F (volume ratio)", "J = det F, local volume EI / EE (dimensionless)"),
    ("zz", "ε_zz (inferior–superior)", "ε_zz, linear strain along z (dimensionless)"),
    ("xx", "ε_xx (right–left)", "ε_xx, linear strain along x (dimensionless)"),
    ("yy", "ε_yy (anterior–posterior)", "ε_yy, linear strain along y (dimensionless)"),
)

#: Each view: (world axis normal to it, (world axis, sign) pointing right in the picture,
#: (world axis, sign) pointing up). World axes are LPS: 0 = x (+ toward the patient's left),
#: 1 = y (+ posterior), 2 = z (+ superior). Radiological convention (module docstring).
VIEW_AXES = {
    "axial": (2, (0, +1), (1, -1)),     # seen from the feet: R on the left, anterior up
    "coronal": (1, (0, +1), (2, +1)),   # seen from the front: R on the left, superior up
    "sagittal": (0, (1, +1), (2, +1)),  # seen from the patient's left: anterior on the left, superior up
}
#: Letters of the world directions: (negative end, positive end) of LPS x, y, z.
DIRECTION_LETTERS = (("R", "L"), ("A", "P"), ("I", "S"))
#: Sizes of the layout (in).
_LEFT, _RIGHT, _GAP = 0.45, 0.3, 0.35
_TITLE, _HEADER, _PANEL_TITLE, _COLOUR_BAR, _COLOUR_BAR_LABEL = 1.65, 0.35, 0.3, 0.18, 0.75
_LOWER_ROW, _LOWER_TITLE, _LOWER_LABELS, _BOTTOM, _LOWER_LEFT = 4.2, 0.5, 0.6, 0.2, 1.9  # room for the load names


@dataclass(frozen=True)
class View:
    """One plane of the maps: a slice of the output grid, drawn without resampling.

    name: "axial", "coronal" or "sagittal". normal_axis: the numpy axis (0 = k, 1 = j, 2 = i)
    cut at ``index``. col_axis, row_axis: the numpy axes drawn left to right and bottom to top,
    reversed when flip_cols / flip_rows. col_range, row_range: (first, end) index ranges of
    those axes kept (the lung's box and a margin). spacing_mm: (column, row) voxel size, mm.
    letters: world directions at the (left, right, bottom, top) edges. position_mm: LPS
    coordinate (mm) of the plane's voxel at the lung centre along the view's normal world axis.
    obliquity_deg: the largest angle between a grid axis and the world axis it stands for.
    """

    name: str
    normal_axis: int
    index: int
    col_axis: int
    row_axis: int
    flip_cols: bool
    flip_rows: bool
    col_range: tuple[int, int]
    row_range: tuple[int, int]
    spacing_mm: tuple[float, float]
    letters: tuple[str, str, str, str]
    position_mm: float
    obliquity_deg: float

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, columns) of the drawn picture."""
        return (self.row_range[1] - self.row_range[0], self.col_range[1] - self.col_range[0])

    @property
    def size_mm(self) -> tuple[float, float]:
        """(width, height) of the drawn picture, mm."""
        rows, cols = self.shape
        return (cols * self.spacing_mm[0], rows * self.spacing_mm[1])

    @property
    def extent_mm(self) -> tuple[float, float, float, float]:
        """(left, right, bottom, top) of the picture's outer pixel edges, mm from its lower left
        corner (matplotlib ``imshow(..., origin="lower", extent=...)``)."""
        width, height = self.size_mm
        return (0.0, width, 0.0, height)


def grid_axes_of_world(direction: np.ndarray) -> tuple[int, int, int]:
    """The numpy axis (0 = k, 1 = j, 2 = i) standing for each world axis x, y, z (LPS): the
    one-to-one matching of grid and world axes with the largest sum of |cos| between them.
    direction: 3x3, column n the LPS direction of index axis n (i, j, k), as ``ImageGeometry``."""
    cosines = np.abs(np.asarray(direction, dtype=float))  # [world axis, index axis]
    best = max(itertools.permutations(range(3)), key=lambda index_axes: sum(cosines[w, n] for w, n in
                                                                             enumerate(index_axes)))
    return tuple(2 - n for n in best)


def lung_planes(inside: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the planes cut and what they show, per numpy axis of the lung mask (k, j, i):
    (plane index: the lung's centroid, or the largest cross-section when the centroid's plane
    holds less than half of it; first index holding lung; last index holding lung)."""
    centre, first, last = (np.zeros(3, dtype=int) for _ in range(3))
    for axis in range(3):
        counts = inside.sum(axis=tuple(a for a in range(3) if a != axis), dtype=np.int64)
        held = np.flatnonzero(counts)
        if held.size == 0:
            raise ValueError("the lung mask of the output grid is empty")
        plane = int(round(float(np.dot(np.arange(counts.size), counts) / counts.sum())))
        if counts[plane] < 0.5 * counts.max():
            plane = int(np.argmax(counts))
        centre[axis], first[axis], last[axis] = plane, held[0], held[-1]
    return centre, first, last


def make_views(geometry, inside: np.ndarray) -> list[View]:
    """The axial, coronal and sagittal ``View`` of the lung mask ``inside`` (k, j, i) on
    ``geometry`` (``ImageGeometry``), in that order (module docstring: axes, flips, planes)."""
    direction = geometry.direction_matrix
    axes = grid_axes_of_world(direction)  # numpy axis per world axis
    spacing = np.asarray(geometry.spacing, dtype=float)[::-1]  # mm per numpy axis (k, j, i)
    shape = geometry.array_shape
    centre, first, last = lung_planes(inside)
    extent_mm = (last - first + 1) * spacing
    margin = np.ceil(max(MIN_MARGIN_MM, MARGIN_FRACTION * float(extent_mm.max())) / spacing).astype(int)
    lo, hi = np.maximum(first - margin, 0), np.minimum(last + margin + 1, shape)
    centre_lps = geometry.index_to_lps(centre[::-1][None, :].astype(float))[0]
    cosines = [abs(direction[w, 2 - axes[w]]) for w in range(3)]
    obliquity = float(np.degrees(np.arccos(np.clip(min(cosines), 0.0, 1.0))))

    def runs_against(axis: int, world: int, sign: int) -> bool:
        return bool(np.sign(direction[world, 2 - axis]) != sign)

    views = []
    for name, (normal, (col_world, col_sign), (row_world, row_sign)) in VIEW_AXES.items():
        col_axis, row_axis = axes[col_world], axes[row_world]
        letters = (DIRECTION_LETTERS[col_world][col_sign < 0], DIRECTION_LETTERS[col_world][col_sign > 0],
                   DIRECTION_LETTERS[row_world][row_sign < 0], DIRECTION_LETTERS[row_world][row_sign > 0])
        views.append(View(name, axes[normal], int(centre[axes[normal]]), col_axis, row_axis,
                          runs_against(col_axis, col_world, col_sign), runs_against(row_axis, row_world, row_sign),
                          (int(lo[col_axis]), int(hi[col_axis])), (int(lo[row_axis]), int(hi[row_axis])),
                          (float(spacing[col_axis]), float(spacing[row_axis])), letters,
                          float(centre_lps[normal]), obliquity))
    return views


def oriented(plane: np.ndarray, view: View) -> np.ndarray:
    """A grid plane as ``view`` draws it: (rows bottom to top, columns left to right), cropped.
    plane: the 2-D slice of the view's normal axis, its two axes in (k, j, i) order (as
    ``np.take`` and ``GriddedCellFields.plane`` give it)."""
    if view.col_axis < view.row_axis:
        plane = plane.T
    plane = plane[view.row_range[0]:view.row_range[1], view.col_range[0]:view.col_range[1]]
    return plane[::-1 if view.flip_rows else 1, ::-1 if view.flip_cols else 1]


def view_plane(volume: np.ndarray, view: View) -> np.ndarray:
    """The plane of ``view`` of a volume (k, j, i) on the output grid, as drawn (``oriented``)."""
    return oriented(np.take(volume, view.index, axis=view.normal_axis), view)


#: the lung voxels a map's colour scale and the histograms read: every k-th, about this many (the
#: percentiles and shares of a clinical lung's millions of voxels need no more)
SAMPLED_VOXELS = 1_000_000


def sampled_values(grid_strain, name: str) -> np.ndarray:
    """Field ``name`` of a ``resample.GriddedCellFields`` at every k-th lung voxel, about
    ``SAMPLED_VOXELS`` of them (all of a small lung)."""
    return grid_strain.inside_values(name, step=max(1, grid_strain.flat.size // SAMPLED_VOXELS))


def colour_scale(values: np.ndarray, name: str):
    """(colour map name, matplotlib ``Normalize``) of a map from the values (v,) of the lung
    voxels (all, or a systematic sample: ``sampled_values``), from their 2nd to their 98th
    percentile. J: viridis. A strain component: blue (< 0, shortening) to white (0) to red
    (> 0, stretch) when the range holds 0, centred on it
    (``TwoSlopeNorm``); else, as during inspiration when every voxel stretches, the sequential
    plasma, whose whole range then shows the regional differences."""
    from matplotlib.colors import Normalize, TwoSlopeNorm

    values = np.asarray(values)
    lo, hi = (float(v) for v in np.percentile(values, [2, 98])) if values.size else (0.0, 0.0)
    if hi <= lo:
        lo, hi = lo - 0.01, hi + 0.01
    if name == "J":
        return "viridis", Normalize(lo, hi)
    if lo < 0.0 < hi:
        return "RdBu_r", TwoSlopeNorm(0.0, lo, hi)
    return "plasma", Normalize(lo, hi)


def colour_bar_ticks(norm) -> np.ndarray:
    """Ticks of a colour bar: round values within the norm's range; with a ``TwoSlopeNorm`` on
    each side of its centre, which takes half the bar whatever its share of the range."""
    from matplotlib.ticker import MaxNLocator

    lo, hi = float(norm.vmin), float(norm.vmax)
    centre = getattr(norm, "vcenter", None)
    ranges = [(lo, hi, 6)] if centre is None else [(lo, centre, 3), (centre, hi, 3)]
    ticks = np.unique(np.concatenate([MaxNLocator(n).tick_values(a, b) for a, b, n in ranges]))
    span = 1e-9 * (hi - lo)
    return ticks[(ticks >= lo - span) & (ticks <= hi + span)]


def nice_length(mm: float) -> float:
    """The largest 1, 2 or 5 x 10^n mm not above ``mm`` (> 0): the scale bar's length."""
    power = 10.0 ** math.floor(math.log10(mm))
    return max(step * power for step in (1, 2, 5) if step * power <= mm)


@dataclass(frozen=True)
class _Layout:
    """Figure height and the map axes' boxes (in): scale (in per mm), map heights per view."""

    height_in: float
    panel_width_in: float
    scale_in_per_mm: float
    map_heights_in: tuple[float, ...]

    @property
    def maps_bottom_in(self) -> float:
        """Height above the figure's bottom where the maps' block (with its colour bars) ends."""
        return self.height_in - _TITLE - _HEADER - sum(h + _PANEL_TITLE for h in self.map_heights_in) \
            - _COLOUR_BAR - _COLOUR_BAR_LABEL


def _layout(views: list[View]) -> _Layout:
    """One scale (in per mm) for every plane, so that they compare by size: the widest picture
    fills a column, unless the three rows would be taller than ``MAX_MAPS_HEIGHT_IN``."""
    panel_width = (FIGURE_WIDTH_IN - _LEFT - _RIGHT - (len(MAP_FIELDS) - 1) * _GAP) / len(MAP_FIELDS)
    widths, heights = zip(*(view.size_mm for view in views))
    scale = min(panel_width / max(widths), MAX_MAPS_HEIGHT_IN / sum(heights))
    map_heights = tuple(scale * h for h in heights)
    lower = 2 * (_LOWER_ROW + _LOWER_TITLE + _LOWER_LABELS) + _BOTTOM
    height = _TITLE + _HEADER + sum(h + _PANEL_TITLE for h in map_heights) + _COLOUR_BAR + _COLOUR_BAR_LABEL + lower
    return _Layout(height, panel_width, scale, map_heights)


def _ct_window(planes: list[np.ndarray]) -> tuple[tuple[float, float], str]:
    """(low, high) grey window of the CT planes and its description: ``LUNG_WINDOW_HU`` for a CT
    in HU, else the planes' 1st to 99th percentile."""
    values = np.concatenate([p.ravel() for p in planes])
    if values.min() < HU_AIR_BELOW:
        return LUNG_WINDOW_HU, f"EE CT in grey ({LUNG_WINDOW_HU[0]:.0f} to {LUNG_WINDOW_HU[1]:.0f} HU)"
    lo, hi = (float(v) for v in np.percentile(values, [1, 99]))
    return (lo, hi if hi > lo else lo + 1.0), f"reference image in grey ({lo:.4g} to {hi:.4g}, not HU)"


def _draw_map(ax, view: View, background: np.ndarray, window: tuple[float, float], lung: np.ndarray,
              values: np.ndarray, cmap: str, norm, alpha: float, mm_per_inch: float) -> None:
    """One map: the grey background, the values inside the lung over it (opacity ``alpha``), the
    lung outline, the edge letters and a scale bar; drawn in mm with the physical aspect,
    ``mm_per_inch`` on the page."""
    from matplotlib import patheffects

    extent = view.extent_mm
    ax.imshow(background, cmap="gray", vmin=window[0], vmax=window[1], origin="lower", extent=extent,
              interpolation="nearest")
    ax.imshow(np.ma.masked_where(~lung, values), cmap=cmap, norm=norm, origin="lower",
              extent=extent, alpha=alpha, interpolation="nearest")
    if lung.any() and not lung.all():
        ax.contour(lung.astype(np.float32), levels=[0.5], colors="black", linewidths=0.9, origin="lower",
                   extent=extent)
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    outline = [patheffects.withStroke(linewidth=2.5, foreground="black")]
    for text, x, y, ha, va in zip(view.letters, (0.015, 0.985, 0.5, 0.5), (0.5, 0.5, 0.015, 0.985),
                                  ("left", "right", "center", "center"), ("center", "center", "bottom", "top")):
        ax.text(x, y, text, transform=ax.transAxes, ha=ha, va=va, color="yellow", fontsize=12,
                fontweight="bold", path_effects=outline)
    _scale_bar(ax, view.size_mm, mm_per_inch)


def _scale_bar(ax, size_mm: tuple[float, float], mm_per_inch: float) -> None:
    """A mm scale bar in the lower right corner of a map whose data coordinates are mm from its
    lower left corner (``View.extent_mm``), drawn ``mm_per_inch`` on the page: a black bar of a
    round length near 30 % of the width, labelled, on a light box."""
    from matplotlib.patches import Rectangle

    length = nice_length(0.3 * size_mm[0])
    pad, thick, label = (inches * mm_per_inch for inches in (0.06, 0.045, 0.2))
    x1, y0 = size_mm[0] - 2 * pad, 2 * pad
    ax.add_patch(Rectangle((x1 - length - pad, y0 - pad), length + 2 * pad, thick + label + 2 * pad,
                           facecolor="white", edgecolor="black", linewidth=0.6, alpha=0.8))
    ax.add_patch(Rectangle((x1 - length, y0), length, thick, facecolor="black", edgecolor="none"))
    ax.text(x1 - length / 2, y0 + thick + 0.2 * pad, f"{length:g} mm", ha="center", va="bottom", fontsize=9)


def views_box(views: list[View]) -> tuple[tuple[int, int, int], tuple[int, int, int]]:
    """(start, stop) (k, j, i) of the box that holds every view's picture: the views' common
    crop along each axis (``make_views`` crops all of them to one box)."""
    start, stop = [0, 0, 0], [0, 0, 0]
    for view in views:
        for axis, (first, end) in ((view.col_axis, view.col_range), (view.row_axis, view.row_range)):
            start[axis], stop[axis] = first, end
    return tuple(start), tuple(stop)


def ct_planes(ct: CTSource | None, views: list[View], shape: tuple[int, int, int]) -> list[np.ndarray] | None:
    """The CT's plane of each view, as drawn (``oriented``), from one box around the lung
    (``views_box``); None without a CT, or (warned) when it does not lie on the output grid of
    array shape ``shape`` (k, j, i)."""
    if ct is None:
        return None
    if not callable(ct) and tuple(np.shape(ct)) != tuple(shape):
        log.warning("report: the CT's array %s is not on the output grid %s; the maps are drawn over the lung mask",
                    np.shape(ct), tuple(shape))
        return None
    start, stop = views_box(views)
    box = ct(start, stop) if callable(ct) else ct[tuple(slice(a, b) for a, b in zip(start, stop))]
    expected = tuple(b - a for a, b in zip(start, stop))
    if np.shape(box) != expected:
        log.warning("report: the CT gave a box of %s voxels for %s (k, j, i) of the output grid; the maps are drawn "
                    "over the lung mask", np.shape(box), expected)
        return None
    planes = []
    for view in views:  # the view's index and ranges moved into the box
        normal, col, row = view.normal_axis, view.col_axis, view.row_axis
        moved = replace(view, index=view.index - start[normal],
                        col_range=(view.col_range[0] - start[col], view.col_range[1] - start[col]),
                        row_range=(view.row_range[0] - start[row], view.row_range[1] - start[row]))
        planes.append(view_plane(np.asarray(box), moved))
    return planes


def _draw_maps(fig, layout: _Layout, views: list[View], result, backgrounds: list[np.ndarray] | None) -> str:
    """The block of maps (rows: views; columns: ``MAP_FIELDS``) with its colour bars, over the
    CT planes ``backgrounds`` (``ct_planes``) or, when None, the lung mask. Returns the
    description of the background (for the title)."""
    from matplotlib.cm import ScalarMappable

    inside = result.grid_lung_mask
    names = [name for name, *_ in MAP_FIELDS]
    lungs = [view_plane(inside, view) for view in views]
    maps = [{name: oriented(plane, view) for name, plane in
             result.grid_strain.plane(view.normal_axis, view.index, names).items()} for view in views]
    on_ct = backgrounds is not None
    if on_ct:
        window, described = _ct_window(backgrounds)
    else:  # the lung light grey on white
        backgrounds = [np.where(lung, 0.85, 1.0) for lung in lungs]
        window, described = (0.0, 1.0), "EE lung mask in grey (no CT)"
    W, H = FIGURE_WIDTH_IN, layout.height_in
    top = H - _TITLE - _HEADER
    for column, (name, title, label) in enumerate(MAP_FIELDS):
        left = _LEFT + column * (layout.panel_width_in + _GAP)
        fig.text((left + layout.panel_width_in / 2) / W, (top + 0.1) / H, title, ha="center", va="bottom",
                 fontsize=15, fontweight="bold")
        cmap, norm = colour_scale(sampled_values(result.grid_strain, name), name)
        y = top
        for view, background, lung, values, height in zip(views, backgrounds, lungs, maps, layout.map_heights_in):
            y -= _PANEL_TITLE + height
            ax = fig.add_axes((left / W, y / H, layout.panel_width_in / W, height / H), label=f"map:{view.name}:{name}")
            _draw_map(ax, view, background, window, lung, values[name], cmap, norm,
                      OVERLAY_ALPHA if on_ct else 1.0, 1.0 / layout.scale_in_per_mm)
            world = "xyz"[VIEW_AXES[view.name][0]]
            ax.set_title(f"{view.name}, {world} = {view.position_mm:.1f} mm", fontsize=11)
        cax = fig.add_axes((left / W, (y - _COLOUR_BAR - 0.1) / H, layout.panel_width_in / W, _COLOUR_BAR / H),
                           label=f"colourbar:{name}")
        bar = fig.colorbar(ScalarMappable(norm, cmap), cax=cax, orientation="horizontal")
        bar.set_ticks(colour_bar_ticks(norm))
        bar.set_label(label, fontsize=11)
    return described


def _histograms(axes, result) -> None:
    """Strain components, J and surface distance: share (%) of the lung voxels / boundary nodes."""
    strain = result.grid_strain
    components = ("xx", "yy", "zz", "xy", "xz", "yz")
    values = {name: sampled_values(strain, name) for name in components}
    pooled = np.concatenate([v[::max(1, v.size // 200_000)] for v in values.values()])
    lo, hi = np.percentile(pooled, [0.5, 99.5]) if pooled.size else (-0.1, 0.1)
    for name in components:
        counts, edges = np.histogram(values[name], bins=80, range=(lo, hi))
        axes[0].stairs(100.0 * counts / max(values[name].size, 1), edges, label=f"ε_{name}", linewidth=1.4)
    axes[0].set_title("linear strain of the lung voxels\n(0.5–99.5 percentile range; world LPS axes)", fontsize=12)
    axes[0].set_xlabel("strain (dimensionless)")
    axes[0].set_ylabel("share of lung voxels (%)")
    axes[0].legend(fontsize=10, loc="best")

    J = sampled_values(strain, "J")
    lo, hi = np.percentile(J, [0.5, 99.5]) if J.size else (0.5, 1.5)
    counts, edges = np.histogram(J, bins=80, range=(lo, hi))
    axes[1].stairs(100.0 * counts / max(J.size, 1), edges, fill=True, color="tab:green", alpha=0.8)
    masks = result.summary.get("masks", {})
    mean_J = result.summary.get("strain", {}).get("J", {}).get("mean", float(J.mean()) if J.size else 1.0)
    axes[1].axvline(mean_J, color="black", lw=1.2, label=f"mean J {mean_J:.3f}")  # over every lung voxel
    if "volume_ratio" in masks:
        axes[1].axvline(masks["volume_ratio"], color="tab:red", lw=1.2, ls="--",
                        label=f"EI / EE mask volume {masks['volume_ratio']:.3f}")
    axes[1].set_title("Jacobian J = det F of the lung voxels\n(0.5–99.5 percentile range)", fontsize=12)
    axes[1].set_xlabel("J (dimensionless)")
    axes[1].set_ylabel("share of lung voxels (%)")
    axes[1].legend(fontsize=10, loc="best")

    real = getattr(result, "surface_node_real", None)
    distance = result.surface_distance_mm if real is None else result.surface_distance_mm[real]
    err = result.summary["surface_error"]
    cut = ", real surface" if cut_description(result.summary) else ""
    counts, edges = np.histogram(distance, bins=80)
    axes[2].stairs(100.0 * counts / max(distance.size, 1), edges, fill=True, color="tab:red", alpha=0.8)
    axes[2].axvline(err["hd95_mm"], color="black", lw=1.2, ls="--", label=f"HD95 {err['hd95_mm']:.2f} mm")
    axes[2].axvline(err["mean_mm"], color="black", lw=1.2, label=f"mean {err['mean_mm']:.2f} mm")
    axes[2].set_title(f"distance of the predicted EI surface to the EI surface\nHausdorff {err['hausdorff_mm']:.2f} mm "
                      f"({err['hausdorff_percent']:.2f} % of {err['characteristic_length_mm']:.0f} mm{cut})", fontsize=12)
    axes[2].set_xlabel("distance (mm)")
    axes[2].set_ylabel("share of boundary nodes (%)")
    axes[2].legend(fontsize=10, loc="best")


def _frontal(ax) -> None:
    """Axes of a frontal projection (x right = patient's left, z up), equal aspect, mm."""
    ax.set_xlabel("x (LPS mm): patient's right ← → left")
    ax.set_ylabel("z (LPS mm): inferior ← → superior")
    ax.set_aspect("equal", adjustable="datalim")


def _regions(ax, result) -> None:
    """The EE boundary facets by region, frontal projection."""
    centroids = result.ee_mesh.points[result.facets].mean(axis=1)
    for code, name in REGION_NAMES.items():
        sel = result.facet_regions == code
        if sel.any():
            ax.scatter(centroids[sel, 0], centroids[sel, 2], s=3, label=name, rasterized=True)
    ax.set_title("boundary regions of the EE lung\n(frontal projection, seen from the front)", fontsize=12)
    ax.legend(fontsize=10, markerscale=4, loc="upper left")  # loc="best" is slow on large meshes, and warns
    _frontal(ax)


def _loads(ax, result) -> None:
    loads = result.summary["loads"]["coarse"]
    names = list(loads)
    ax.barh(range(len(names)), [loads[n] for n in names], color="tab:purple")
    ax.set_yticks(range(len(names)), names, fontsize=9)
    ax.set_xlabel("kPa")
    ax.set_title("coarse loads (outward normal traction, kPa)", fontsize=12)


def _surface_error_view(fig, ax, result) -> None:
    """The predicted EI boundary nodes coloured by distance to the EI surface (largest on top),
    frontal projection; the landmarks (EI target, predicted) when the run had them."""
    points = result.ee_mesh.points
    boundary = result.boundary_nodes
    predicted = points[boundary] + result.displacement[boundary]
    order = np.argsort(result.surface_distance_mm)
    coloured = ax.scatter(predicted[order, 0], predicted[order, 2], c=result.surface_distance_mm[order], s=4,
                          cmap="viridis", rasterized=True)
    fig.colorbar(coloured, ax=ax, shrink=0.85, label="distance to the EI surface (mm)")
    title = "predicted EI surface by distance to the EI surface\n(frontal projection, largest on top)"
    if result.landmarks is not None:  # matched landmarks: EI target (x), predicted (o), joined
        used = result.landmarks.used
        target, predicted_points = result.landmarks.pairs.ei.points[used], result.landmark_residuals["predicted"][used]
        ax.plot(np.stack([target[:, 0], predicted_points[:, 0]]), np.stack([target[:, 2], predicted_points[:, 2]]),
                color="tab:cyan", lw=0.8)
        ax.scatter(target[:, 0], target[:, 2], marker="x", color="tab:cyan", s=24, label="landmark (EI)")
        ax.scatter(predicted_points[:, 0], predicted_points[:, 2], facecolors="none", edgecolors="tab:blue",
                   s=24, label="predicted")
        after = result.summary["landmarks"]["residual_after_mm"].get("mean", float("nan"))
        title = f"predicted EI surface by distance to the EI surface\nlandmarks: mean residual {after:.2f} mm"
        ax.legend(fontsize=9, loc="upper left")
    ax.set_title(title, fontsize=12)
    _frontal(ax)


def _recovered_vs_true(axes, result, extras: dict) -> None:
    """Phantom: recovered against true ε_zz and J over the voxels where the truth is defined."""
    truth = extras["truth_strain"]
    compared = extras.get("mask", result.grid_lung_mask)
    for ax, name in zip(axes, ("zz", "J")):
        t, r = truth[name][compared], result.grid_strain[name][compared]
        step = max(1, t.size // 20000)
        ax.scatter(t[::step], r[::step], s=2, alpha=0.3, rasterized=True)
        lo, hi = np.percentile(np.concatenate([t, r]), [1, 99])
        ax.plot([lo, hi], [lo, hi], "k--", lw=1)
        stats = extras.get("accuracy", {}).get(name, {})
        label = "ε_" + name if name != "J" else "J"
        ax.set_title(f"{label}: recovered vs true (r = {stats.get('pearson_r', float('nan')):.2f})", fontsize=12)
        ax.set_xlabel(f"true {label}")
        ax.set_ylabel(f"recovered {label}")


def _numbers(axes, summary: dict) -> None:
    """Without a truth: the timings and the key numbers, as text."""
    for ax in axes:
        ax.axis("off")
    timings = summary.get("timings_s", {})
    axes[0].text(0, 1, "timings (s)\n" + "\n".join(f"{k:<14} {v:7.2f}" for k, v in timings.items()),
                 va="top", family="monospace", fontsize=11, transform=axes[0].transAxes)
    masks, strain, mesh = summary.get("masks", {}), summary.get("strain", {}), summary.get("mesh", {})
    rows = []
    if "ee_volume_mm3" in masks:
        rows += [("EE lung", f"{masks['ee_volume_mm3'] / 1e3:.1f} mL"), ("EI lung", f"{masks['ei_volume_mm3'] / 1e3:.1f} mL"),
                 ("EI / EE", f"{masks['volume_ratio']:.3f}")]
    if "J" in strain:
        J = strain["J"]
        rows += [("J mean ± SD", f"{J['mean']:.3f} ± {J['std']:.3f}"), ("J min … max", f"{J['min']:.3f} … {J['max']:.3f}")]
    rows += [(f"mean ε_{c}", f"{strain[c]['mean']:+.4f}") for c in ("xx", "yy", "zz") if c in strain]
    if mesh:
        rows += [("mesh nodes", f"{mesh.get('nodes', 0)}"), ("mesh tets", f"{mesh.get('tets', 0)}"),
                 ("inverted tets", f"{mesh.get('inverted_elements', 0)}")]
    rows += [("fit", str(summary.get("options", {}).get("fine", "?")))]
    axes[1].text(0, 1, "key numbers\n" + "\n".join(f"{label:<14} {value}" for label, value in rows), va="top",
                 family="monospace", fontsize=11, transform=axes[1].transAxes)


def build_figure(result, extras: dict | None = None, ct: CTSource | None = None):
    """The report figure (a matplotlib ``Figure`` on an Agg canvas, not saved) of a
    ``pipeline.RegistrationResult``. ct: the EE CT (or any reference image) on the output grid
    (``CTSource``), drawn in grey under the maps; None, or a CT on another grid (warned), draws
    them over the lung mask. extras: optional {"truth_strain": dict of (k, j, i) arrays, "mask":
    (k, j, i) voxels where the truth is defined, "accuracy": dict} from a phantom, shown as
    recovered-vs-true panels."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure  # no pyplot: no global figure state, no GUI backend

    geometry = result.reference_geometry
    extras = extras or {}
    views = make_views(geometry, result.grid_lung_mask)
    layout = _layout(views)
    fig = Figure(figsize=(FIGURE_WIDTH_IN, layout.height_in))
    FigureCanvasAgg(fig)
    described = _draw_maps(fig, layout, views, result, ct_planes(ct, views, geometry.array_shape))

    summary = result.summary
    (ni, nj, nk), (si, sj, sk) = geometry.size, geometry.spacing
    oblique = views[0].obliquity_deg
    tilt = f" (oblique: its planes are up to {oblique:.1f}° from the world planes)" if oblique > 1.0 else ""
    mesh = summary.get("mesh", {})
    H = layout.height_in
    fig.text(0.5, 1 - 0.15 / H, "LungFEReg report", ha="center", va="top", fontsize=20, fontweight="bold")
    lines = [f"output grid {ni} × {nj} × {nk} voxels of {si:.3g} × {sj:.3g} × {sk:.3g} mm{tilt}.   Fit: "
             f"{summary.get('options', {}).get('fine', '?')}, mesh {mesh.get('nodes', 0)} nodes / "
             f"{mesh.get('tets', 0)} tets.",
             f"Maps over the {described}; black line: the EE lung outline; colours from the 2nd to the 98th "
             "percentile over all lung voxels.",
             "Planes through the lung in physical proportions, radiological convention: axial seen from the feet and "
             "coronal from the front (patient's right on the left), sagittal from the patient's left (anterior on the "
             "left).",
             "Strain components in world LPS axes (x: right → left, y: anterior → posterior, z: inferior → superior)."]
    fig.text(0.5, 1 - 0.55 / H, "\n".join(lines), ha="center", va="top", fontsize=12, linespacing=1.45)

    lower_top = layout.maps_bottom_in - _LOWER_TITLE
    grid = fig.add_gridspec(2, 4, left=_LOWER_LEFT / FIGURE_WIDTH_IN, right=1 - 0.35 / FIGURE_WIDTH_IN,
                            bottom=(_BOTTOM + _LOWER_LABELS) / H, top=lower_top / H, wspace=0.32,
                            hspace=(_LOWER_TITLE + _LOWER_LABELS) / _LOWER_ROW)
    axes = [[fig.add_subplot(grid[row, column]) for column in range(4)] for row in range(2)]
    _histograms(axes[0][:3], result)
    _regions(axes[0][3], result)
    _loads(axes[1][0], result)
    _surface_error_view(fig, axes[1][1], result)
    if extras.get("truth_strain") is not None:
        _recovered_vs_true(axes[1][2:], result, extras)
    else:
        _numbers(axes[1][2:], summary)
    return fig


def write_report(result, path: Path, extras: dict | None = None, ct: CTSource | None = None) -> Path:
    """Write report.png at ``path`` and report.html beside it (the same picture and the summary
    table, ``report_page``) for a ``RegistrationResult`` (``build_figure``: ``extras``, ``ct``).
    Both are made in memory first and then written each atomically, so an error leaves neither
    file, nor a partial one. Returns the PNG's path."""
    from . import report_page

    started = time.perf_counter()
    path = Path(path)
    fig = build_figure(result, extras, ct)
    buffer = BytesIO()
    fig.savefig(buffer, dpi=DPI, format="png")  # fixed layout: tight_layout would draw the figure twice
    png = buffer.getvalue()
    page = report_page.report_page(png, result.summary, grid=result.reference_geometry)
    with atomic_file(path) as tmp:
        Path(tmp).write_bytes(png)
    page_path = path.with_suffix(".html")
    with atomic_file(page_path) as tmp:
        Path(tmp).write_text(page, encoding="utf-8")
    log.info("report: %s (%.1f MB) and %s (%.1f MB) in %.1f s", path.name, len(png) / 1e6, page_path.name,
             len(page) / 1e6, time.perf_counter() - started)
    return path
