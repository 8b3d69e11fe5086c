"""Mesh fields onto rotated anisotropic grids, nearest-inside fill, and grid sampling."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from LungFERegLib.geometry import ImageGeometry
from LungFERegLib.io import InputError
from LungFERegLib.mesh import TetMesh, tet_signed_volumes
from LungFERegLib import fem
from LungFERegLib.resample import fill_outside_nearest, locate_voxels, mesh_to_grid, nodal_average, sample_field
from LungFERegLib.strain import linear_strain

BOX_LO = np.array([-7.3, -5.1, -4.2])
BOX_HI = np.array([6.2, 5.7, 3.9])
AFFINE_A = np.array([[0.1, 0.02, -0.03], [0.01, -0.05, 0.04], [0.2, 0.0, 0.15]])
AFFINE_B = np.array([1.0, -2.0, 0.5])


def box_mesh(lo, hi, cells) -> TetMesh:
    """Structured box of hexahedra, each split into 6 positive tets around its main diagonal."""
    axes = [np.linspace(lo[a], hi[a], cells[a] + 1) for a in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    node = np.arange(grid.shape[0]).reshape([c + 1 for c in cells])
    nx, ny, nz = cells
    # hex corner c = di + 2 dj + 4 dk
    corners = np.stack([node[di:di + nx, dj:dj + ny, dk:dk + nz].ravel()
                        for dk in (0, 1) for dj in (0, 1) for di in (0, 1)], axis=1)
    paths = [(1, 3), (1, 5), (2, 3), (2, 6), (4, 5), (4, 6)]
    tets = np.concatenate([corners[:, [0, a, b, 7]] for a, b in paths])
    negative = tet_signed_volumes(grid, tets) < 0
    tets[negative] = tets[negative][:, [0, 2, 1, 3]]
    return TetMesh(points=grid, tets=tets)


def centred_grid(direction: np.ndarray, size=(30, 26, 20), spacing=(0.7, 0.9, 1.2)) -> ImageGeometry:
    centre_ijk = (np.asarray(size) - 1) / 2.0 + np.array([0.23, -0.31, 0.17])  # off-symmetric
    a = direction @ np.diag(spacing)
    origin = -a @ centre_ijk
    return ImageGeometry(tuple(size), tuple(spacing), tuple(origin), tuple(direction.ravel()))


GRIDS = {
    "oblique": Rotation.from_euler("xyz", [25, -40, 70], degrees=True).as_matrix(),
    "flip_xy": np.diag([-1.0, -1.0, 1.0]),
    "reflected": np.diag([1.0, 1.0, -1.0]) @ Rotation.from_euler("zyx", [15, 5, -30], degrees=True).as_matrix(),
}


def analytic_inside(centres: np.ndarray) -> np.ndarray:
    return np.all((centres >= BOX_LO) & (centres <= BOX_HI), axis=-1)


@pytest.mark.parametrize("name", list(GRIDS))
def test_affine_field_and_cell_value_round_trip(name, monkeypatch):
    from LungFERegLib import resample

    monkeypatch.setattr(resample, "INTERPOLATION_CHUNK", 37)  # many chunks, a ragged last one
    mesh = box_mesh(BOX_LO, BOX_HI, (9, 8, 6))
    geometry = centred_grid(GRIDS[name])
    centres = geometry.voxel_centres_lps()
    displacement = mesh.points @ AFFINE_A.T + AFFINE_B
    cell_value = np.full(mesh.n_tets, 3.25)
    calls = []
    inside, point_grids, cell_grids = mesh_to_grid(
        mesh, geometry, {"u": displacement, "x": mesh.points[:, 0]}, {"c": cell_value},
        progress=lambda fraction, message: calls.append(fraction))
    assert calls[-1] == 1.0 and calls == sorted(calls)
    expected_inside = analytic_inside(centres)
    assert 0 < expected_inside.sum() < expected_inside.size  # the box is partly inside the grid
    # voxel centres within 1e-9 mm of the box faces could go either way: none here
    margin = np.min(np.abs(np.concatenate([centres - BOX_LO, BOX_HI - centres], axis=-1)), axis=-1)
    assert margin.min() > 1e-6
    np.testing.assert_array_equal(inside, expected_inside)
    assert point_grids["u"].shape == geometry.array_shape + (3,)
    np.testing.assert_allclose(point_grids["u"][inside], centres[inside] @ AFFINE_A.T + AFFINE_B, atol=1e-6)
    np.testing.assert_allclose(point_grids["x"][inside], centres[inside][:, 0], atol=1e-6)
    assert np.all(point_grids["u"][~inside] == 0)
    assert np.all(cell_grids["c"][inside] == 3.25) and np.all(cell_grids["c"][~inside] == 0)


def test_locate_voxels_gives_containing_tet_and_valid_barycentrics():
    mesh = box_mesh(BOX_LO, BOX_HI, (5, 4, 3))
    geometry = centred_grid(GRIDS["oblique"], size=(24, 20, 16), spacing=(0.9, 1.1, 1.3))
    tet_index, barycentric = locate_voxels(mesh, geometry)
    inside = tet_index >= 0
    w = barycentric[inside]
    assert np.all(w >= -1e-9) and np.allclose(w.sum(axis=1), 1.0)
    corners = mesh.points[mesh.tets[tet_index[inside]]]  # (v, 4, 3)
    np.testing.assert_allclose(np.einsum("va,vad->vd", w, corners), geometry.voxel_centres_lps()[inside], atol=1e-9)
    # a per-tet field that differs between neighbours: each voxel gets its own tet's value
    ids = np.arange(mesh.n_tets, dtype=float)
    _, _, cells = mesh_to_grid(mesh, geometry, cell_fields={"id": ids, "pair": np.stack([ids, -ids], axis=1)},
                               cell_dtype=np.float32)
    np.testing.assert_array_equal(cells["id"][inside], tet_index[inside])
    # the compact mapping: volumes built on lookup, 0 outside, inside values without a volume
    assert set(cells) == {"id", "pair"} and len(cells) == 2 and "id" in cells
    assert cells["id"].dtype == np.float32 and cells["pair"].shape == inside.shape + (2,)
    assert np.all(cells["id"][~inside] == 0) and np.all(cells["pair"][~inside] == 0)
    np.testing.assert_array_equal(np.sort(cells.inside_values("id")), np.sort(cells["id"][inside]))
    np.testing.assert_array_equal(cells["pair"][inside][:, 1], -cells["pair"][inside][:, 0])



@pytest.mark.parametrize("recover", [False, True])
def test_a_plane_of_the_compact_fields_equals_that_plane_of_the_volume(recover, monkeypatch):
    """``GriddedCellFields.plane`` (the report's slices, no volume built) against the built volume,
    along each numpy axis, through the middle and at the edges of the grid (planes with and without
    inside voxels), for a scalar and a 2-component field; the same for ``GriddedNodeFields`` (the
    recovered, interpolated fields), whose lookups go in chunks."""
    from LungFERegLib import resample

    monkeypatch.setattr(resample, "INTERPOLATION_CHUNK", 53)
    mesh = box_mesh(BOX_LO, BOX_HI, (5, 4, 3))
    geometry = centred_grid(GRIDS["oblique"], size=(24, 20, 16), spacing=(0.9, 1.1, 1.3))
    ids = np.arange(mesh.n_tets, dtype=float)
    _, _, cells = mesh_to_grid(mesh, geometry, cell_fields={"id": ids + 1, "pair": np.stack([ids, -ids], axis=1)},
                               cell_dtype=np.float32, recover_cell_fields=recover)
    assert isinstance(cells, resample.GriddedNodeFields) == recover
    volumes = {name: cells[name] for name in ("id", "pair")}
    nonempty = 0
    for axis in range(3):
        for index in (0, volumes["id"].shape[axis] // 2, volumes["id"].shape[axis] - 1):
            planes = cells.plane(axis, index, ["id", "pair"])
            for name, volume in volumes.items():
                expected = np.take(volume, index, axis=axis)
                assert planes[name].dtype == np.float32
                np.testing.assert_array_equal(planes[name], expected)
            nonempty += bool(planes["id"].any())
    assert 3 <= nonempty < 9  # the middle planes cut the box, some edge planes miss it


@pytest.mark.parametrize("recover", [False, True])
def test_located_voxels_given_once_are_the_ones_used_and_a_step_samples_the_inside(recover):
    """mesh_to_grid with ``located`` (the pipeline locates the CT voxels once, for the image step
    and the outputs) uses those voxels and does not look again: given every other inside voxel,
    its inside mask is that half and its values there are those of its own lookup.
    ``inside_values(name, step)`` is every step-th inside voxel's value of the full lookup (the
    report's sample)."""
    from LungFERegLib import resample

    mesh = box_mesh(BOX_LO, BOX_HI, (5, 4, 3))
    geometry = centred_grid(GRIDS["oblique"], size=(24, 20, 16), spacing=(0.9, 1.1, 1.3))
    u = mesh.points @ np.array([[0.1, 0.0, 0.2], [0.0, -0.1, 0.0], [0.3, 0.0, 0.05]]).T
    cell = {"id": np.arange(mesh.n_tets, dtype=float) + 1}
    own = mesh_to_grid(mesh, geometry, {"u": u}, cell, recover_cell_fields=recover)
    flat, tet, weights = resample.locate_inside(mesh, geometry)
    assert flat.size == own[0].sum() > 20
    half = (flat[::2], tet[::2], weights[::2])
    given = mesh_to_grid(mesh, geometry, {"u": u}, cell, recover_cell_fields=recover, located=half)
    expected_inside = np.zeros(own[0].size, dtype=bool)
    expected_inside[flat[::2]] = True
    np.testing.assert_array_equal(given[0].ravel(), expected_inside)
    np.testing.assert_array_equal(given[1]["u"][given[0]], own[1]["u"][given[0]])
    np.testing.assert_array_equal(given[2]["id"][given[0]], own[2]["id"][given[0]])
    every = own[2].inside_values("id")
    np.testing.assert_array_equal(own[2].inside_values("id", step=7), every[::7])


def quadratic_displacement(points: np.ndarray) -> np.ndarray:
    """A smooth displacement (n, 3) mm with a linearly varying strain, at LPS points (n, 3)."""
    x, y, z = points.T
    return np.stack([0.01 * x * x + 0.02 * y * z, 0.015 * y * y - 0.01 * x * z, 0.02 * z * z + 0.01 * x * y], axis=1)


def quadratic_strain(points: np.ndarray) -> np.ndarray:
    """The exact small strain (n, 3, 3) of ``quadratic_displacement`` at points (n, 3)."""
    x, y, z = points.T
    gradient = np.zeros((len(points), 3, 3))
    gradient[:, 0] = np.stack([0.02 * x, 0.02 * z, 0.02 * y], axis=1)
    gradient[:, 1] = np.stack([-0.01 * z, 0.03 * y, -0.01 * x], axis=1)
    gradient[:, 2] = np.stack([0.01 * y, 0.01 * x, 0.04 * z], axis=1)
    return linear_strain(gradient)


def test_the_nodal_average_keeps_a_constant_field_and_the_strain_of_an_affine_displacement():
    """On an oblique, anisotropic grid: the recovered strain of an affine displacement is its
    exact constant strain at every inside voxel, as the element strain is; the average of a
    constant is that constant at every node, and it weighs the tets by volume."""
    mesh = box_mesh(BOX_LO, BOX_HI, (5, 4, 3))
    strain = linear_strain(fem.displacement_gradient(mesh, mesh.points @ AFFINE_A.T + AFFINE_B)).reshape(-1, 9)
    np.testing.assert_allclose(nodal_average(mesh, strain), np.tile(linear_strain(AFFINE_A).ravel(), (mesh.n_nodes, 1)),
                               atol=1e-14)
    inside, _, cells = mesh_to_grid(mesh, centred_grid(GRIDS["reflected"]), cell_fields={"e": strain},
                                    recover_cell_fields=True)
    assert inside.sum() > 1000
    np.testing.assert_allclose(cells["e"][inside], np.tile(linear_strain(AFFINE_A).ravel(), (inside.sum(), 1)),
                               atol=1e-13)
    # one node shared by a big and a small tet: the average leans to the big one
    points = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, -3.0]])
    two = TetMesh(points, np.array([[0, 1, 2, 3], [0, 2, 1, 4]]))
    assert nodal_average(two, np.array([1.0, 5.0]))[0] == pytest.approx((1 * 1 + 5 * 3) / 4)


def test_the_recovered_strain_converges_faster_than_the_element_strain():
    """A quadratic displacement on a box mesh refined twice (each time every edge halved): the
    element strain's error at the voxel centres halves (first order), the recovered strain's is
    smaller at every size and falls faster (its boundary nodes keep it below second order)."""
    geometry = centred_grid(GRIDS["oblique"], size=(40, 36, 30), spacing=(0.4, 0.45, 0.35))
    centres = geometry.voxel_centres_lps()
    errors = []
    for n in (1, 2, 4):
        mesh = box_mesh(BOX_LO, BOX_HI, (4 * n, 4 * n, 3 * n))
        strain = linear_strain(fem.displacement_gradient(mesh, quadratic_displacement(mesh.points))).reshape(-1, 9)
        row = []
        for recover in (False, True):
            inside, _, cells = mesh_to_grid(mesh, geometry, cell_fields={"e": strain}, recover_cell_fields=recover)
            truth = quadratic_strain(centres[inside]).reshape(-1, 9)
            row.append(np.sqrt(np.mean((cells["e"][inside] - truth) ** 2)))
        errors.append(row)
    element, recovered = np.array(errors).T
    assert np.all(recovered < 0.7 * element)
    assert np.all(element[:-1] / element[1:] < 2.1)  # measured 2.00, 2.00
    assert np.all(recovered[:-1] / recovered[1:] > 2.5)  # measured 2.75, 2.80


def test_a_flat_tet_in_the_mesh_does_not_break_the_lookup():
    """A zero-volume tet (four nodes of one face plane) holds no voxel centre; the others are
    located as before."""
    mesh = box_mesh(BOX_LO, BOX_HI, (4, 4, 4))
    flat_tet = np.array([[0, 1, 2, 2]])
    with_flat = TetMesh(mesh.points, np.vstack([mesh.tets, flat_tet]))
    geometry = centred_grid(GRIDS["flip_xy"])
    inside, points, cells = mesh_to_grid(mesh, geometry, {"u": mesh.points}, {"id": np.arange(mesh.n_tets, dtype=float)})
    inside2, points2, cells2 = mesh_to_grid(with_flat, geometry, {"u": mesh.points},
                                            {"id": np.arange(with_flat.n_tets, dtype=float)})
    np.testing.assert_array_equal(inside2, inside)
    np.testing.assert_allclose(points2["u"], points["u"], atol=1e-9)
    assert np.all(cells2["id"][inside2] < mesh.n_tets)


def test_mesh_outside_grid_gives_empty_inside():
    mesh = box_mesh(BOX_LO + 500.0, BOX_HI + 500.0, (2, 2, 2))
    inside, point_grids, _ = mesh_to_grid(mesh, centred_grid(GRIDS["flip_xy"]), {"u": mesh.points})
    assert not inside.any() and np.all(point_grids["u"] == 0)


def test_mesh_to_grid_rejects_wrong_field_length():
    mesh = box_mesh(BOX_LO, BOX_HI, (2, 2, 2))
    with pytest.raises(InputError, match="point field"):
        mesh_to_grid(mesh, centred_grid(GRIDS["flip_xy"]), {"u": np.zeros((3, 3))})


@pytest.mark.parametrize("spacing", [(1.0, 1.0, 1.0), (0.6, 1.3, 2.1)])
def test_fill_outside_nearest_matches_brute_force(spacing):
    rng = np.random.default_rng(4)
    shape = (7, 9, 11)
    inside = rng.random(shape) < 0.08
    values = rng.normal(size=shape + (2,))
    filled = fill_outside_nearest(values, inside, spacing)
    k, j, i = np.indices(shape)
    mm = np.stack([i * spacing[0], j * spacing[1], k * spacing[2]], axis=-1).reshape(-1, 3)
    inside_mm = mm[inside.ravel()]
    distances = np.linalg.norm(mm[:, None] - inside_mm[None], axis=-1)  # (voxels, inside)
    nearest = distances.min(axis=1)
    # which inside voxel each filled value came from (values are distinct)
    source = np.argmax(np.all(filled.reshape(-1, 1, 2) == values[inside][None], axis=-1), axis=1)
    np.testing.assert_allclose(distances[np.arange(mm.shape[0]), source], nearest, atol=1e-9)
    np.testing.assert_array_equal(filled[inside], values[inside])
    geometry = ImageGeometry(shape[::-1], spacing, (0.0, 0.0, 0.0), tuple(np.diag([-1.0, -1.0, 1.0]).ravel()))
    scalar = fill_outside_nearest(values[..., 0], inside, geometry)  # a geometry works as well as its spacing
    np.testing.assert_array_equal(scalar, filled[..., 0])


def test_fill_outside_nearest_in_a_box_is_exact_inside_it_and_edge_padded_beyond():
    rng = np.random.default_rng(6)
    shape = (20, 24, 22)
    inside = np.zeros(shape, dtype=bool)
    inside[6:11, 8:14, 5:12] = rng.random((5, 6, 7)) < 0.3
    values = rng.normal(size=shape + (3,))
    spacing = (0.7, 0.9, 1.3)
    exact = fill_outside_nearest(values, inside, spacing)
    boxed = fill_outside_nearest(values, inside, spacing, box_margin=2)
    box = (slice(4, 13), slice(6, 16), slice(3, 14))  # the inside's bounding box widened by 2
    np.testing.assert_array_equal(boxed[box], fill_outside_nearest(values[box], inside[box], spacing))
    np.testing.assert_array_equal(boxed[inside], values[inside])
    np.testing.assert_array_equal(boxed[:4], np.broadcast_to(boxed[4:5], boxed[:4].shape))  # edge padding
    np.testing.assert_array_equal(boxed[:, :, 14:], np.broadcast_to(boxed[:, :, 13:14], boxed[:, :, 14:].shape))
    near = np.zeros(shape, dtype=bool)
    near[box] = True
    assert np.mean(boxed[near] == exact[near]) > 0.9  # within the box nearly every voxel finds the same source


def test_fill_outside_nearest_needs_an_inside_voxel():
    with pytest.raises(InputError, match="no inside voxels"):
        fill_outside_nearest(np.zeros((3, 3, 3)), np.zeros((3, 3, 3), dtype=bool))


@pytest.mark.parametrize("name", list(GRIDS))
def test_sample_field_reproduces_affine_field(name):
    geometry = centred_grid(GRIDS[name], size=(12, 10, 8), spacing=(0.7, 0.9, 1.2))
    centres = geometry.voxel_centres_lps()
    field = centres @ AFFINE_A.T + AFFINE_B
    rng = np.random.default_rng(5)
    ijk = rng.uniform(0, 1, size=(200, 3)) * (np.asarray(geometry.size) - 1)
    points = geometry.index_to_lps(ijk)
    np.testing.assert_allclose(sample_field(field, geometry, points), points @ AFFINE_A.T + AFFINE_B, atol=1e-9)
    np.testing.assert_allclose(sample_field(field[..., 2], geometry, points), (points @ AFFINE_A.T + AFFINE_B)[:, 2],
                               atol=1e-9)
    far = geometry.index_to_lps(np.array([[-1.0, 2.0, 2.0], [2.0, 2.0, geometry.size[2] + 0.5]]))
    assert np.isnan(sample_field(field, geometry, far)).all()
    edge = sample_field(field, geometry, far, outside="nearest")
    clamped = geometry.index_to_lps(np.array([[0.0, 2.0, 2.0], [2.0, 2.0, geometry.size[2] - 1.0]]))
    np.testing.assert_allclose(edge, clamped @ AFFINE_A.T + AFFINE_B, atol=1e-9)
