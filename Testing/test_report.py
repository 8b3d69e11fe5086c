"""The picture report (report.png) and its page (report.html): planes in physical proportions
on anisotropic, permuted and oblique grids, the right world axes and orientation, the CT under
the maps, and a page that needs nothing but itself.

The figure tests draw the report of one real run (the phantom on an oblique 0.8 x 0.8 x 2.5 mm
grid, a coarse mesh and no fine step: the report does not care about accuracy).
"""

from __future__ import annotations

import base64
import dataclasses
import html.parser
import logging
from io import BytesIO

import numpy as np
import pytest
from matplotlib.colors import TwoSlopeNorm
from matplotlib.image import imread

from LungFERegLib import io, phantom, pipeline, report, report_page
from LungFERegLib.geometry import ImageGeometry

from conftest import make_geometry, rotation

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: For each view, (world axis increasing to the right, +1 / -1), (world axis increasing upward, +1 / -1).
EXPECTED_ORIENTATION = {"axial": ((0, +1), (1, -1)), "coronal": ((0, +1), (2, +1)), "sagittal": ((1, +1), (2, +1))}
NORMAL = {"axial": 2, "coronal": 1, "sagittal": 0}


def signed_permutation(order, signs) -> np.ndarray:
    """Direction matrix whose index axis n (i, j, k) points along world axis order[n] with sign signs[n]."""
    d = np.zeros((3, 3))
    for n, (w, s) in enumerate(zip(order, signs)):
        d[w, n] = s
    return d


def ellipsoid_mask(geometry: ImageGeometry, centre, radii) -> np.ndarray:
    """Voxels (k, j, i) whose centres lie inside an axis-aligned ellipsoid (LPS mm)."""
    x = geometry.voxel_centres_lps()
    return np.sum(((x - np.asarray(centre)) / np.asarray(radii)) ** 2, axis=-1) <= 1.0


DIRECTIONS = {
    "lps": np.eye(3),
    "ras": np.diag([-1.0, -1.0, 1.0]),
    "i->z, j->-x, k->y": signed_permutation((2, 0, 1), (1, -1, 1)),
    "i->-y, j->z, k->-x": signed_permutation((1, 2, 0), (-1, 1, -1)),
    "oblique 20": rotation([1, 2, 3], 20.0),
}


# --------------------------------------------------------------------------- planes and axes (no run)

@pytest.mark.parametrize("name", list(DIRECTIONS))
def test_views_show_the_world_axes_in_radiological_orientation(name):
    """Fill a volume with the world coordinates of its voxel centres: on each drawn plane the
    coordinate of the view's horizontal world axis must grow (or fall) to the right by one column
    spacing per pixel, the vertical one upward, and the normal one stay (almost) constant, on
    permuted, flipped, anisotropic and oblique grids."""
    direction = DIRECTIONS[name]
    geometry = make_geometry((40, 34, 28), (0.8, 1.3, 2.5), (-20.0, 15.0, -30.0), direction)
    centres = geometry.voxel_centres_lps()
    inside = ellipsoid_mask(geometry, centres.reshape(-1, 3).mean(axis=0), (12.0, 10.0, 14.0))
    views = report.make_views(geometry, inside)
    assert [v.name for v in views] == ["axial", "coronal", "sagittal"]
    oblique = not np.allclose(np.abs(direction), np.round(np.abs(direction)))
    for view in views:
        (right_axis, right_sign), (up_axis, up_sign) = EXPECTED_ORIENTATION[view.name]
        right = report.view_plane(centres[..., right_axis], view) * right_sign
        up = report.view_plane(centres[..., up_axis], view) * up_sign
        normal = report.view_plane(centres[..., NORMAL[view.name]], view)
        assert right.shape == up.shape == view.shape
        assert np.all(np.diff(right, axis=1) > 0) and np.all(np.diff(up, axis=0) > 0)
        col_mm, row_mm = view.spacing_mm
        # the pixels' size is the grid spacing along the axes shown (projected on the world axis when oblique)
        tolerance = 0.35 * max(col_mm, row_mm) if oblique else 1e-9
        assert np.allclose(np.diff(right, axis=1), col_mm, atol=tolerance)
        assert np.allclose(np.diff(up, axis=0), row_mm, atol=tolerance)
        if not oblique:
            assert np.ptp(normal) < 1e-9 and np.ptp(np.diff(right, axis=0)) < 1e-9
            assert view.obliquity_deg < 1e-6
        else:
            assert 5.0 < view.obliquity_deg < 25.0
        letters = dict(zip(("left", "right", "bottom", "top"), view.letters))
        assert (letters["left"], letters["right"]) == {"axial": ("R", "L"), "coronal": ("R", "L"),
                                                       "sagittal": ("A", "P")}[view.name]
        assert (letters["bottom"], letters["top"]) == {"axial": ("P", "A"), "coronal": ("I", "S"),
                                                       "sagittal": ("I", "S")}[view.name]
        # the plane's world position: the normal coordinate of its voxel at the lung centre
        assert np.min(np.abs(normal - view.position_mm)) < 1e-6



def test_the_same_lungs_on_an_lps_and_a_ras_grid_give_the_same_pictures():
    """The phantom's lungs on a grid with the LPS axes and on one with the RAS axes (the same
    voxel centres, i and j reversed): every plane must be drawn pixel for pixel the same, at the
    same world position."""
    lps = phantom.make_phantom(seed=0, direction="lps")
    ras = phantom.make_phantom(seed=0, direction="ras")
    assert not np.allclose(lps.geometry.direction, ras.geometry.direction)
    for a, b in zip(report.make_views(lps.geometry, lps.ee_mask), report.make_views(ras.geometry, ras.ee_mask)):
        assert (a.name, a.size_mm, a.letters) == (b.name, b.size_mm, b.letters)
        assert a.position_mm == pytest.approx(b.position_mm, abs=1e-9)
        np.testing.assert_array_equal(report.view_plane(lps.ee_mask, a), report.view_plane(ras.ee_mask, b))
        # the true strain is analytic in world coordinates (the CT's noise is drawn in array order)
        zz = report.view_plane(lps.truth_strain["zz"], a)
        assert np.ptp(zz) > 0.1  # a plane that varies, so a flip would show
        np.testing.assert_allclose(zz, report.view_plane(ras.truth_strain["zz"], b), atol=1e-9)

@pytest.mark.parametrize("name", list(DIRECTIONS))
def test_each_world_axis_gets_the_grid_axis_along_it(name):
    direction = DIRECTIONS[name]
    axes = report.grid_axes_of_world(direction)
    for world, axis in enumerate(axes):
        index_axis = 2 - axis  # numpy axis 0 = k is index axis 2
        assert abs(direction[world, index_axis]) == pytest.approx(np.abs(direction[world]).max())


def test_two_world_axes_never_share_a_grid_axis_at_45_degrees():
    """A grid turned 45 degrees about z ties x and y; the old per-axis argmax gave both the i axis."""
    c = np.sqrt(0.5)
    direction = np.array([[c, -c, 0.0], [c, c, 0.0], [0.0, 0.0, 1.0]])  # 45 degrees about z, exact ties
    axes = report.grid_axes_of_world(direction)
    assert sorted(axes) == [0, 1, 2] and axes[2] == 0  # z is the k axis (numpy axis 0)
    assert {np.argmax(np.abs(direction[w])) for w in (0, 1)} == {0}  # what per-axis argmax would pick


def test_planes_cut_the_lung_centre_and_a_lung_when_the_centre_lies_between_two():
    geometry = make_geometry((60, 30, 40), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0), np.eye(3))
    right = ellipsoid_mask(geometry, (14.0, 15.0, 18.0), (8.0, 9.0, 12.0))
    left = ellipsoid_mask(geometry, (44.0, 14.0, 21.0), (9.0, 10.0, 14.0))
    centre, first, last = report.lung_planes(right | left)
    i_counts = (right | left).sum(axis=(0, 1))
    assert i_counts[round(np.argwhere(right | left)[:, 2].mean())] == 0  # the centroid's sagittal plane holds no lung
    assert centre[2] == np.argmax(i_counts)  # so the plane of the largest cross-section is taken
    k_all = np.argwhere(right | left)[:, 0]
    assert centre[0] == round(k_all.mean())  # the axial plane cuts the centroid
    assert (first[2], last[2]) == tuple(np.flatnonzero(i_counts)[[0, -1]])
    with pytest.raises(ValueError, match="empty"):
        report.lung_planes(np.zeros((4, 5, 6), bool))


def test_colour_scale_centres_strain_on_zero_only_when_the_range_holds_it():
    rng = np.random.default_rng(0)
    mixed = rng.normal(0.05, 0.05, 50_000)
    cmap, norm = report.colour_scale(mixed, "zz")
    assert cmap == "RdBu_r" and isinstance(norm, TwoSlopeNorm) and norm.vcenter == 0.0
    assert norm.vmin == pytest.approx(np.percentile(mixed, 2)) and norm.vmax == pytest.approx(np.percentile(mixed, 98))
    stretched = rng.uniform(0.02, 0.12, 50_000)
    cmap, norm = report.colour_scale(stretched, "xx")
    assert cmap == "plasma" and not isinstance(norm, TwoSlopeNorm) and norm.vmin > 0
    cmap, norm = report.colour_scale(1.0 + stretched, "J")
    assert cmap == "viridis" and norm.vmin == pytest.approx(np.percentile(1.0 + stretched, 2))
    ticks = report.colour_bar_ticks(TwoSlopeNorm(0.0, -0.03, 0.4))
    assert ticks.min() < 0 < ticks.max() and 0.0 in ticks and np.all((ticks >= -0.03) & (ticks <= 0.4))
    assert [report.nice_length(v) for v in (7.3, 19.9, 20.0, 120.0, 0.7)] == [5.0, 10.0, 20.0, 100.0, 0.5]


# --------------------------------------------------------------------------- the figure of a real run

@pytest.fixture(scope="module")
def run():
    """(result, EE CT) of the phantom on an oblique grid with 0.8 x 0.8 x 2.5 mm voxels."""
    case = phantom.make_phantom(seed=0, spacing=(0.8, 0.8, 2.5), direction="oblique")
    options = pipeline.RegistrationOptions(mesh_size_mm=2.0, fine="none")
    result = pipeline.register(case.ee_mask, case.geometry, case.ei_mask, case.geometry, options,
                               fixed_mask=case.fixed_mask, fixed_geometry=case.geometry,
                               reference_geometry=case.geometry)
    return result, case.ee_ct


@pytest.fixture(scope="module")
def figure(run):
    result, ct = run
    fig = report.build_figure(result, ct=ct)
    fig.canvas.draw()
    return fig


def map_axes(fig) -> dict[tuple[str, str], object]:
    return {tuple(ax.get_label().split(":")[1:]): ax for ax in fig.axes if ax.get_label().startswith("map:")}


def test_maps_are_drawn_in_physical_proportions_on_an_anisotropic_oblique_grid(run, figure):
    """Each plane's image covers (columns x spacing, rows x spacing) mm of the grid axis along
    its world axes, and its axes box on the canvas has that aspect, not the voxel counts' (which
    differ by 2.5 / 0.8 on the coronal and sagittal planes)."""
    result, _ = run
    geometry = result.reference_geometry
    d = geometry.direction_matrix
    assert not np.allclose(d, np.eye(3)) and max(geometry.spacing) / min(geometry.spacing) > 3
    spacing_of_world = [geometry.spacing[int(np.argmax(np.abs(d[w])))] for w in range(3)]  # unambiguous at 20 deg
    axes = map_axes(figure)
    assert set(axes) == {(v, q) for v in EXPECTED_ORIENTATION for q, *_ in report.MAP_FIELDS}
    for (view, quantity), ax in axes.items():
        (right_axis, _), (up_axis, _) = EXPECTED_ORIENTATION[view]
        background, overlay = ax.get_images()
        rows, cols = background.get_array().shape
        left, right, bottom, top = background.get_extent()
        assert (right - left) == pytest.approx(cols * spacing_of_world[right_axis])
        assert (top - bottom) == pytest.approx(rows * spacing_of_world[up_axis])
        assert overlay.get_extent() == background.get_extent()
        box = ax.get_window_extent()
        assert box.width / box.height == pytest.approx((right - left) / (top - bottom), abs=0.02)
        if view != "axial":  # z is drawn at 2.5 mm per voxel, x and y at 0.8
            assert abs(box.width / box.height - cols / rows) > 0.5
    # one scale for all planes: mm per pixel on the canvas is the same in every map
    scales = {round(ax.get_window_extent().width / np.ptp(ax.get_xlim()), 3) for ax in axes.values()}
    assert len(scales) == 1


def test_maps_lie_over_the_ct_plane_of_their_view(run, figure):
    result, ct = run
    views = {v.name: v for v in report.make_views(result.reference_geometry, result.grid_lung_mask)}
    for (view, quantity), ax in map_axes(figure).items():
        background, overlay = ax.get_images()
        np.testing.assert_array_equal(background.get_array(), report.view_plane(ct, views[view]))
        lung = report.view_plane(result.grid_lung_mask, views[view])
        values = overlay.get_array()
        assert np.array_equal(~np.ma.getmaskarray(values), lung)  # the values inside the lung only
        np.testing.assert_allclose(values.compressed(), report.view_plane(result.grid_strain[quantity], views[view])[lung])
        assert ax.collections, "the lung outline"


def test_the_ct_read_around_the_lung_from_its_file_gives_the_same_planes(run, tmp_path, caplog):
    result, ct = run
    geometry = result.reference_geometry
    path = io.write_image(tmp_path / "ct.nii.gz", ct, geometry)
    views = report.make_views(geometry, result.grid_lung_mask)
    start, stop = report.views_box(views)
    assert all(0 <= a < b <= n for a, b, n in zip(start, stop, geometry.array_shape))
    assert np.prod(np.subtract(stop, start)) < ct.size  # less than the whole grid is read
    asked = []

    def reader(start, stop):
        asked.append((start, stop))
        return io.read_image_box(path, start, stop)

    from_file = report.ct_planes(reader, views, geometry.array_shape)
    from_array = report.ct_planes(ct, views, geometry.array_shape)
    assert len(asked) == 1 and len(from_file) == 3
    for view, a, b in zip(views, from_file, from_array):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, report.view_plane(ct, view))
    with caplog.at_level(logging.WARNING, logger="LungFERegLib.report"):
        assert report.ct_planes(ct[:, :-1], views, geometry.array_shape) is None
        assert report.ct_planes(lambda start, stop: ct[:2, :2, :2], views, geometry.array_shape) is None
    assert "not on the output grid" in caplog.text and "gave a box" in caplog.text


def test_without_a_ct_the_maps_lie_over_the_mask_and_are_opaque(run):
    result, _ = run
    fig = report.build_figure(result)
    for (view, quantity), ax in map_axes(fig).items():
        background, overlay = ax.get_images()
        assert set(np.unique(background.get_array())) <= {0.85, 1.0}
        assert overlay.get_alpha() == 1.0
    on_ct = map_axes(report.build_figure(result, ct=run[1]))
    assert all(ax.get_images()[1].get_alpha() == report.OVERLAY_ALPHA for ax in on_ct.values())


# --------------------------------------------------------------------------- the files

class _Page(html.parser.HTMLParser):
    """Tags, every URL-like attribute, and the cells of each table row of an HTML page."""

    def __init__(self):
        super().__init__()
        self.tags, self.urls, self.rows, self._row, self._cell = [], [], [], None, None

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        self.urls += [value for name, value in attrs if name in ("src", "href", "data", "action", "srcset")]
        if tag == "tr":
            self._row = []
        elif tag in ("td", "th"):
            self._cell = ""

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._row is not None:
            self._row.append(self._cell)
            self._cell = None
        elif tag == "tr":
            self.rows.append(self._row)
            self._row = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell += data


def test_report_png_and_self_contained_html(run, tmp_path):
    result, ct = run
    summary = {**result.summary, "inputs": {"ee": "/data/a<b>&c.nii.gz", "ei": "/data/ei.nii.gz"}}
    summary["masks"] = {**summary["masks"], "ee_inside_ei_fraction": 0.6}  # below the overlap warning
    result = dataclasses.replace(result, summary=summary)
    png_path = report.write_report(result, tmp_path / "report.png", ct=ct)
    png = png_path.read_bytes()
    assert png[:8] == PNG_SIGNATURE
    picture = imread(BytesIO(png))
    assert picture.shape[1] == report.FIGURE_WIDTH_IN * report.DPI and picture.shape[0] > 1500
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.html", "report.png"]  # no temporary left

    text = (tmp_path / "report.html").read_text(encoding="utf-8")
    page = _Page()
    page.feed(text)
    page.close()
    assert page.tags[:3] == ["html", "head", "meta"] and "script" not in page.tags and "link" not in page.tags
    assert len(page.urls) == 1 and page.urls[0].startswith("data:image/png;base64,")
    assert "http" not in text.replace(page.urls[0], "").lower().replace("html", "")  # no address of any kind
    assert base64.b64decode(page.urls[0].split(",", 1)[1], validate=True) == png
    assert "/data/a&lt;b&gt;&amp;c.nii.gz" in text and "a<b>" not in text
    assert "Only 60 % of the EE lung lies inside the EI lung" in text
    cells = {row[0]: row[1:] for row in page.rows if row}

    def value(label: str, column: int = 0) -> float:
        return float(cells[label][column])

    masks, error, strain = summary["masks"], summary["surface_error"], summary["strain"]
    assert value("EE lung (mask)") == pytest.approx(masks["ee_volume_mm3"] / 1e3, rel=1e-3)
    assert value("EI / EE") == pytest.approx(masks["volume_ratio"], rel=1e-3)
    assert value("Hausdorff (mm)") == pytest.approx(error["hausdorff_mm"], rel=1e-3)
    assert value("HD95 (mm)") == pytest.approx(error["hd95_mm"], rel=1e-3)
    for name, label in (("J", "J"), ("zz", "ε_zz"), ("xx", "ε_xx")):
        for column, key in enumerate(("mean", "std", "min", "max")):
            assert value(label, column) == pytest.approx(strain[name][key], rel=2e-3, abs=1e-6)
    assert cells["fine step"] == [summary["options"]["fine"]]
    assert value("total") == pytest.approx(summary["timings_s"]["total"], rel=1e-2)


def test_a_failing_page_leaves_neither_file(run, tmp_path, monkeypatch):
    result, _ = run

    def broken(*args, **kwargs):
        raise RuntimeError("no page today")

    monkeypatch.setattr(report_page, "report_page", broken)
    with pytest.raises(RuntimeError, match="no page today"):
        report.write_report(result, tmp_path / "report.png")
    assert list(tmp_path.iterdir()) == []
