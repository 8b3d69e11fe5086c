"""Slicer-free checks of every RAS<->LPS conversion and array layout the Slicer module relies on.

Independent references: SimpleITK (LPS geometry, DisplacementFieldTransform) and plain VTK
(vtkGridTransform reading the same vtkImageData the module hands to Slicer).
"""

from __future__ import annotations

import numpy as np
import pytest
import SimpleITK as sitk
import vtk
from vtk.util import numpy_support

from LungFERegLib import io, slicer_adapter as sa, strain
from LungFERegLib.geometry import TENSOR_COMPONENTS, lps_to_ras_tensor

from conftest import make_geometry, rotation

FLIP = np.diag([-1.0, -1.0, 1.0])


def _sitk_point_ras(image: sitk.Image, ijk) -> np.ndarray:
    lps = np.array(image.TransformContinuousIndexToPhysicalPoint([float(v) for v in ijk]))
    return FLIP @ lps


# --- points, vectors, tensors ---------------------------------------------------------------------

def test_points_round_trip_and_flip():
    rng = np.random.default_rng(1)
    p = rng.normal(size=(7, 3)) * 50
    ras = sa.points_lps_to_ras(p)
    np.testing.assert_allclose(ras[:, 0], -p[:, 0])
    np.testing.assert_allclose(ras[:, 1], -p[:, 1])
    np.testing.assert_allclose(ras[:, 2], p[:, 2])
    np.testing.assert_allclose(sa.points_ras_to_lps(ras), p)
    assert ras is not p  # never modifies the input
    # vectors transform like point differences
    np.testing.assert_allclose(sa.points_lps_to_ras(p[1] - p[0]), ras[1] - ras[0])


def test_strain_components_equal_rotation_by_frame_flip():
    rng = np.random.default_rng(2)
    g = rng.normal(scale=0.1, size=(4, 5, 3, 3))  # grad u in LPS
    measures_lps = strain.strain_measures(g, green_lagrange=True)
    # the same deformation described in RAS axes: grad u' = P grad u P
    measures_ras = strain.strain_measures(lps_to_ras_tensor(g), green_lagrange=True)
    converted = sa.strain_to_ras(measures_lps)
    assert set(converted) == set(measures_lps)
    for name in measures_lps:
        np.testing.assert_allclose(converted[name], measures_ras[name], atol=1e-12, err_msg=name)
    flipped = {n for n in measures_lps if not np.allclose(converted[n], measures_lps[n])}
    assert flipped == {"xz", "yz", "E_xz", "E_yz"}
    back = sa.strain_to_lps(converted)
    for name in measures_lps:
        np.testing.assert_allclose(back[name], measures_lps[name])


# --- IJK-to-RAS <-> geometry ----------------------------------------------------------------------

@pytest.mark.parametrize("direction", [np.eye(3), FLIP, rotation([1, 2, 3], 25.0), rotation([0, 1, 1], -40.0)])
def test_ijk_to_ras_matches_simpleitk(direction):
    geometry = make_geometry((13, 9, 6), (0.7, 1.3, 2.1), (10.0, -20.0, 35.0), direction)
    image = io.array_to_image(np.zeros(geometry.array_shape, np.float32), geometry)
    m = sa.ijk_to_ras_from_geometry(geometry)
    for ijk in ([0, 0, 0], [12, 8, 5], [3.5, 2.25, 1.0]):
        ras = (m @ np.array([*ijk, 1.0]))[:3]
        np.testing.assert_allclose(ras, _sitk_point_ras(image, ijk), atol=1e-9)
    back = sa.geometry_from_ijk_to_ras(m, geometry.array_shape)
    assert back.same_grid(geometry, tol=1e-9)
    assert back.array_shape == geometry.array_shape


def test_geometry_from_ijk_to_ras_takes_numpy_kji_shape():
    # a Slicer volume with 5 slices of 4 rows of 3 columns: arrayFromVolume shape (5, 4, 3)
    m = np.diag([-0.5, -0.6, 2.0, 1.0])
    m[:3, 3] = [1.0, 2.0, 3.0]
    geometry = sa.geometry_from_ijk_to_ras(m, (5, 4, 3))
    assert geometry.size == (3, 4, 5)
    np.testing.assert_allclose(geometry.spacing, (0.5, 0.6, 2.0))
    np.testing.assert_allclose(geometry.origin, (-1.0, -2.0, 3.0))  # LPS
    np.testing.assert_allclose(geometry.direction_matrix, np.eye(3))  # RAS -x is LPS +x


@pytest.mark.parametrize("matrix, shape", [
    (np.eye(3), (2, 2, 2)),
    (np.diag([1.0, 0.0, 1.0, 1.0]), (2, 2, 2)),
    (np.array([[1, 1, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]), (2, 2, 2)),
    (np.eye(4), (0, 2, 2)),
])
def test_geometry_from_bad_matrix_raises_input_error(matrix, shape):
    with pytest.raises(io.InputError):
        sa.geometry_from_ijk_to_ras(matrix, shape)


def test_voxel_centres_ras_in_kji_order(any_geometry):
    centres = sa.voxel_centres_ras(any_geometry)
    assert centres.shape == (int(np.prod(any_geometry.array_shape)), 3)
    image = io.array_to_image(np.zeros(any_geometry.array_shape, np.float32), any_geometry)
    k, j, i = 4, 7, 11
    flat = np.ravel_multi_index((k, j, i), any_geometry.array_shape)
    np.testing.assert_allclose(centres[flat], _sitk_point_ras(image, [i, j, k]), atol=1e-9)


# --- grid transform -------------------------------------------------------------------------------

def _smooth_field(geometry, amplitude=2.0):
    x = geometry.voxel_centres_lps()
    c = x.reshape(-1, 3).mean(axis=0)
    d = (x - c) / 10.0
    return amplitude * np.stack([np.sin(d[..., 1]), 0.5 * d[..., 0] * d[..., 2], -np.cos(d[..., 0]) * 0.8],
                                axis=-1)


def test_known_lps_displacement_at_known_voxel_maps_to_ras_vector(any_geometry):
    u = np.zeros((*any_geometry.array_shape, 3))
    k, j, i = 6, 9, 13
    u[k, j, i] = [1.0, 2.0, -3.0]  # LPS: 1 mm left, 2 mm posterior, 3 mm inferior
    grid = sa.grid_transform_ras(u, any_geometry)
    np.testing.assert_allclose(grid.vectors_ras[k, j, i], [-1.0, -2.0, -3.0])
    assert grid.vectors_ras.shape == (*any_geometry.array_shape, 3)
    assert grid.vectors_ras.dtype == np.float64 and grid.vectors_ras.flags.c_contiguous
    assert grid.dimensions == any_geometry.size
    # the voxel's RAS centre is moved by the RAS vector
    image = io.array_to_image(np.zeros(any_geometry.array_shape, np.float32), any_geometry)
    p = _sitk_point_ras(image, [i, j, k])
    np.testing.assert_allclose(sa.apply_grid_transform_ras(p[None], grid)[0], p + [-1.0, -2.0, -3.0], atol=1e-9)
    # direction/origin reproduce the IJK-to-RAS matrix of the grid
    m = sa.ijk_to_ras_from_geometry(any_geometry)
    np.testing.assert_allclose(grid.direction_ras @ np.diag(grid.spacing), m[:3, :3], atol=1e-12)
    np.testing.assert_allclose(grid.origin_ras, m[:3, 3], atol=1e-12)
    np.testing.assert_allclose(grid.direction_matrix4()[:3, :3], grid.direction_ras)


def test_grid_transform_agrees_with_simpleitk_displacement_field(any_geometry):
    """Oriented RAS grid transform (as Slicer evaluates it) == ITK LPS displacement field transform."""
    u = _smooth_field(any_geometry)
    grid = sa.grid_transform_ras(u, any_geometry)
    field = io.array_to_image(u, any_geometry, is_vector=True)
    transform = sitk.DisplacementFieldTransform(sitk.Cast(field, sitk.sitkVectorFloat64))
    rng = np.random.default_rng(3)
    ijk = rng.uniform([2, 2, 2], np.asarray(any_geometry.size) - 3, size=(25, 3))
    x_lps = any_geometry.index_to_lps(ijk)
    expected_lps = np.array([transform.TransformPoint(p.tolist()) for p in x_lps])
    got_ras = sa.apply_grid_transform_ras(sa.points_lps_to_ras(x_lps), grid)
    np.testing.assert_allclose(sa.points_ras_to_lps(got_ras), expected_lps, atol=1e-6)


def test_displacement_grid_image_layout_matches_vtk_grid_transform():
    """The vtkImageData handed to Slicer holds vector (k, j, i) at VTK point (i, j, k)."""
    geometry = make_geometry((9, 7, 5), (0.9, 1.2, 1.6), (4.0, -3.0, 10.0), FLIP)  # RAS-axis grid
    u = _smooth_field(geometry, amplitude=1.5)
    grid = sa.grid_transform_ras(u, geometry)
    np.testing.assert_allclose(grid.direction_ras, np.eye(3))  # plain VTK grid needs identity
    image = sa.displacement_grid_image(grid)
    assert image.GetDimensions() == geometry.size
    assert image.GetNumberOfScalarComponents() == 3
    transform = vtk.vtkGridTransform()
    transform.SetDisplacementGridData(image)
    transform.SetInterpolationModeToLinear()
    rng = np.random.default_rng(4)
    ijk = rng.uniform([1, 1, 1], np.asarray(geometry.size) - 2, size=(20, 3))
    p_ras = sa.points_lps_to_ras(geometry.index_to_lps(ijk))
    got = np.array([transform.TransformPoint(p.tolist()) for p in p_ras])
    np.testing.assert_allclose(got, sa.apply_grid_transform_ras(p_ras, grid), atol=1e-5)
    back = numpy_support.vtk_to_numpy(image.GetPointData().GetScalars()).reshape(*geometry.array_shape, 3)
    np.testing.assert_allclose(back, grid.vectors_ras)


def test_displacement_from_mapped_points_round_trip(any_geometry):
    u = _smooth_field(any_geometry)
    grid = sa.grid_transform_ras(u, any_geometry)
    mapped = sa.apply_grid_transform_ras(sa.voxel_centres_ras(any_geometry), grid)
    np.testing.assert_allclose(sa.displacement_from_mapped_points_ras(mapped, any_geometry), u, atol=1e-9)
    with pytest.raises(io.InputError):
        sa.displacement_from_mapped_points_ras(mapped[:-1], any_geometry)


def test_grid_transform_rejects_wrong_shapes(any_geometry):
    with pytest.raises(io.InputError):
        sa.displacement_lps_to_grid_transform_ras(np.zeros((3, 4, 5)))
    with pytest.raises(io.InputError):
        sa.grid_transform_ras(np.zeros((2, 2, 2, 3)), any_geometry)


# --- markups mask ---------------------------------------------------------------------------------

def test_markups_mask_is_union_of_balls(any_geometry):
    centres_lps = any_geometry.voxel_centres_lps()
    pts_lps = any_geometry.index_to_lps([[5.2, 6.0, 4.1], [18.0, 12.5, 11.0]])
    radius = 3.0
    mask = sa.markups_ras_to_fixed_mask(sa.points_lps_to_ras(pts_lps), radius, any_geometry)
    distance = np.min(np.linalg.norm(centres_lps[..., None, :] - pts_lps, axis=-1), axis=-1)
    np.testing.assert_array_equal(mask, distance <= radius)
    assert 0 < mask.sum() < mask.size
    # a point far outside the grid selects nothing
    far = sa.markups_ras_to_fixed_mask(np.array([[1e4, 1e4, 1e4]]), 2.0, any_geometry)
    assert not far.any()


@pytest.mark.parametrize("points, radius", [(np.zeros((0, 3)), 2.0), (np.zeros((1, 3)), 0.0),
                                            (np.full((1, 3), np.nan), 2.0)])
def test_markups_mask_bad_input(any_geometry, points, radius):
    with pytest.raises(io.InputError):
        sa.markups_ras_to_fixed_mask(points, radius, any_geometry)


# --- segments, display, surfaces -------------------------------------------------------------------

def test_resolve_segment_id():
    ids, names = ["Segment_1", "Segment_2"], ["Left lung", "Right lung"]
    assert sa.resolve_segment_id("Segment_2", ids, names) == "Segment_2"
    assert sa.resolve_segment_id("left LUNG", ids, names) == "Segment_1"
    assert sa.resolve_segment_id("", ["only"], ["lung"]) == "only"
    for bad in ("", "trachea"):
        with pytest.raises(io.InputError):
            sa.resolve_segment_id(bad, ids, names)
    with pytest.raises(io.InputError):
        sa.resolve_segment_id("x", [], [])


def test_display_window_level_is_symmetric_about_centre():
    rng = np.random.default_rng(5)
    values = rng.normal(1.2, 0.1, size=(10, 10, 10))
    mask = np.zeros(values.shape, bool)
    mask[2:8, 2:8, 2:8] = True
    values[~mask] = 0.0
    window, level = sa.display_window_level(values, mask, centre=sa.strain_display_centre("J"))
    assert level == 1.0
    assert window / 2 == pytest.approx(np.percentile(np.abs(values[mask] - 1.0), 99.0))
    assert sa.strain_display_centre("zz") == 0.0
    assert sa.display_window_level(np.zeros(5))[0] > 0  # never a zero window



def test_von_mises_is_shown_from_zero_and_signed_outputs_about_their_neutral_value():
    rng = np.random.default_rng(3)
    stress = rng.uniform(0.0, 2.0, (4, 5, 6))
    mask = np.zeros(stress.shape, bool)
    mask[1:3] = True
    stress[~mask] = 50.0  # outside the lung: must not set the range
    diverging, window, level = sa.volume_display("von_mises", stress, mask)
    assert not diverging and level - window / 2 == 0.0
    assert window == pytest.approx(np.percentile(stress[mask], 99))
    assert sa.volume_display("stress_mean", stress - 1.0, mask)[0]  # signed: diverging, about 0
    assert sa.volume_display("J", stress, mask)[2] == 1.0
    assert sa.volume_display("von_mises", np.zeros(3))[1] > 0  # never a zero window


def test_boundary_surface_arrays_reindex_and_values():
    points = np.arange(30, dtype=float).reshape(10, 3)
    facets = np.array([[7, 2, 5], [5, 2, 9]])
    boundary = np.array([2, 5, 7, 9])
    distance = np.array([0.2, 0.5, 0.7, 0.9])
    pts, tris, values = sa.boundary_surface_arrays(points, facets, distance, boundary)
    np.testing.assert_allclose(pts[tris], points[facets])
    np.testing.assert_allclose(values[tris], np.array([[0.7, 0.2, 0.5], [0.5, 0.2, 0.9]]))
    _, _, none = sa.boundary_surface_arrays(points, facets)
    assert np.isnan(none).all()


def test_vtk_mesh_builders():
    points = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1.0]])
    tets = np.array([[0, 1, 2, 3], [1, 2, 3, 4]])
    grid = sa.tet_mesh_to_vtk(points, tets, {"displacement_mm": points * 0.1}, {"eps_zz": np.array([0.1, -0.2])})
    assert grid.GetNumberOfCells() == 2 and grid.GetCellType(0) == vtk.VTK_TETRA
    assert grid.GetCell(1).GetPointIds().GetId(3) == 4
    np.testing.assert_allclose(numpy_support.vtk_to_numpy(grid.GetCellData().GetArray("eps_zz")), [0.1, -0.2])
    assert grid.GetPointData().GetArray("displacement_mm").GetNumberOfComponents() == 3
    poly = sa.triangles_to_vtk(points, np.array([[0, 1, 2], [2, 3, 4]]), {"surface_error_mm": np.arange(5.0)})
    assert poly.GetNumberOfPolys() == 2
    assert poly.GetCell(1).GetPointIds().GetId(2) == 4
    np.testing.assert_allclose(numpy_support.vtk_to_numpy(poly.GetPoints().GetData()), points)


# --- tables and names -----------------------------------------------------------------------------

def test_summary_to_table_columns_flattens_nested_summary():
    summary = {
        "hausdorff_mm": {"max": 1.23456789, "p95": 0.5},
        "normalised_hausdorff_pct": 2.275,
        "loads": [{"name": "diaphragm", "pressure_kpa": 0.12}, {"name": "rib", "pressure_kpa": -0.03}],
        "n_tets": 12034,
        "mesh": {"n_below_10_deg": 0, "min_dihedral_deg": 18.7},
        "converged": True,
        "strain": {"zz": {"mean": 0.08, "std": 0.24}},
        "bounds_mm": [1.0, 2.5],
        "note": None,
        "timings_s": {"mesh": 1.5},
        "fine_info": {"spring_kPa_per_mm": 0.33, "ei_offset_HU": -3.0, "energy_uJ": [-1.5]},
    }
    columns, names = sa.summary_to_table_columns(summary)
    assert names == ["Quantity", "Value", "Unit"]
    assert all(c.shape == columns[0].shape for c in columns)
    rows = {q: (v, u) for q, v, u in zip(*columns)}
    assert rows["hausdorff_mm.max"] == ("1.23457", "mm")
    assert rows["hausdorff_mm.p95"] == ("0.5", "mm")
    assert rows["normalised_hausdorff_pct"] == ("2.275", "%")
    assert rows["loads[1].pressure_kpa"] == ("-0.03", "kPa")
    assert rows["loads[0].name"] == ("diaphragm", "")
    assert rows["n_tets"] == ("12034", "")
    assert rows["mesh.n_below_10_deg"] == ("0", "")  # a count, not an angle
    assert rows["mesh.min_dihedral_deg"] == ("18.7", "deg")
    assert rows["converged"] == ("true", "")
    assert rows["strain.zz.std"] == ("0.24", "")
    assert rows["bounds_mm"] == ("[1, 2.5]", "mm")
    assert rows["note"] == ("", "")
    assert rows["timings_s.mesh"] == ("1.5", "s")
    assert rows["fine_info.spring_kPa_per_mm"] == ("0.33", "kPa/mm")  # not "mm"
    assert rows["fine_info.ei_offset_HU"] == ("-3", "HU") and rows["fine_info.energy_uJ"] == ("[-1.5]", "uJ")
    assert len(rows) == 19
    with pytest.raises(io.InputError):
        sa.summary_to_table_columns([1, 2])


def test_output_names_are_unique_and_prefixed():
    names = sa.output_names("  my case ")
    assert len(set(names.values())) == len(names)
    assert all(v.startswith("my_case") for v in names.values())
    assert names["strain_zz"] == "my_case_eps_zz" and names["strain_J"] == "my_case_J"
    assert {f"strain_{c}" for c in (*TENSOR_COMPONENTS, "J", "e1", "E_xz")} <= set(names)
    assert sa.output_names("")["folder"] == "LungFEReg"


def test_requirements_parsing_and_missing():
    text = "# deps\nscikit-fem>=10.0\n\n-r other.txt\nnumpy>=1.0  # bundled\nsurely-not-a-real-dist-xyz==1\n"
    reqs = sa.parse_requirements(text)
    assert [name for name, _ in reqs] == ["scikit-fem", "numpy", "surely-not-a-real-dist-xyz"]
    missing = sa.missing_distributions(reqs)
    assert "surely-not-a-real-dist-xyz==1" in missing
    assert "numpy>=1.0" not in missing
    # environment markers: a package for another platform is never "missing" here
    marked = sa.parse_requirements('absent-dist-a>=1; sys_platform == "no-such-os"\n'
                                   'absent-dist-b>=1; python_version >= "3"\n')
    assert [name for name, _ in marked] == ["absent-dist-a", "absent-dist-b"]
    assert sa.missing_distributions(marked) == ['absent-dist-b>=1; python_version >= "3"']


def test_installed_but_too_old_distributions_count_as_missing():
    import importlib.metadata

    numpy_version = importlib.metadata.version("numpy")
    major = int(numpy_version.split(".")[0])
    reqs = sa.parse_requirements(f"numpy>={major + 100}.0\nnumpy>={major}.0\n"
                                 f'numpy>={major + 100}.0; sys_platform == "no-such-os"\n')
    # too old for the first line (pip must upgrade it), new enough for the second, other platform
    assert sa.missing_distributions(reqs) == [f"numpy>={major + 100}.0"]


def test_run_notes_tell_a_gui_user_what_the_log_warned_about():
    from LungFERegLib.fit.image_mismatch import OFFSET_WARNING_HU

    def summary(suggested, fitted=None, inverted=0):
        return {"loads": {"fine_info": {"ei_offset_suggested_HU": suggested, "ei_offset_HU": fitted}},
                "mesh": {"inverted_elements": inverted}}

    assert sa.run_notes(summary(0.5)) == []
    assert sa.run_notes({"loads": {"fine_info": {}}, "mesh": {"inverted_elements": 0}}) == []  # no image step
    (note,) = sa.run_notes(summary(-16.2))
    assert "+16 HU" in note and "Fit an HU offset" in note
    assert sa.run_notes(summary(-(OFFSET_WARNING_HU - 0.1))) == []
    assert sa.run_notes(summary(-29.0, fitted=-29.0)) == []  # fitted: nothing left to advise
    (note,) = sa.run_notes(summary(0.0, inverted=3))
    assert note.startswith("3 elements are inverted")
    assert sa.run_notes({**summary(0.0), "masks": {"ee_inside_ei_fraction": 0.97}}) == []
    (note,) = sa.run_notes({**summary(0.0), "masks": {"ee_inside_ei_fraction": 0.6}})
    assert note.startswith("Only 60 % of the EE lung lies inside the EI lung")


def test_field_spacing_from_the_gui():
    assert sa.field_spacing_from_gui(0.0, "image", True) is None  # 0: automatic, whatever the fine step
    assert sa.field_spacing_from_gui(20.0, "pressure-field", True) == 20.0
    with pytest.raises(io.InputError, match="fine step is 'auto' \\(auto chooses the image step because an EI CT"):
        sa.field_spacing_from_gui(20.0, "auto", True)
    with pytest.raises(io.InputError, match="fine step is 'auto' \\(auto chooses distance-hyperelastic"):
        sa.field_spacing_from_gui(20.0, "auto", False)  # masks only, auto is no longer the pressure field
    with pytest.raises(io.InputError, match="fine step is 'springs': set the fine step to pressure-field"):
        sa.field_spacing_from_gui(20.0, "springs", False)


def test_far_power_from_the_gui():
    """The far-point power reaches a hyperelastic step (auto without an EI CT is one); with another
    step the box's default or 0 means none, any other value is refused, naming the fix."""
    from LungFERegLib.pipeline import HYPERELASTIC_FAR_POWER

    assert sa.far_power_from_gui(6.0, "distance-hyperelastic", True) == 6.0
    assert sa.far_power_from_gui(0.0, "hyperelastic", False) == 0.0
    assert sa.far_power_from_gui(2.0, "auto", False) == 2.0  # auto from masks: distance-hyperelastic
    assert sa.far_power_from_gui(HYPERELASTIC_FAR_POWER, "pressure-field", False) is None
    assert sa.far_power_from_gui(0.0, "auto", True) is None  # auto with an EI CT: the image step
    with pytest.raises(io.InputError, match="power of 6 is set but the fine step is 'image' \\(auto chooses it"):
        sa.far_power_from_gui(6.0, "auto", True)
    with pytest.raises(io.InputError, match="fine step is 'springs': set the fine step to hyperelastic or "
                                            "distance-hyperelastic, or the power back to 4"):
        sa.far_power_from_gui(6.0, "springs", False)


def test_hyperelastic_iterations_from_the_gui():
    assert sa.hyperelastic_iterations_from_gui(0, "springs") is None  # 0: automatic, whatever the fine step
    assert sa.hyperelastic_iterations_from_gui(16, "hyperelastic") == 16
    assert sa.hyperelastic_iterations_from_gui(16, "auto", False) == 16  # auto from masks: distance-hyperelastic
    with pytest.raises(io.InputError, match="fine step is 'image' \\(auto chooses it because an EI CT"):
        sa.hyperelastic_iterations_from_gui(16, "auto", True)
    with pytest.raises(io.InputError, match="fine step is 'springs': set the fine step to hyperelastic"):
        sa.hyperelastic_iterations_from_gui(16, "springs")


def test_regional_moduli_from_the_gui_text():
    from LungFERegLib.pipeline import parse_regional_moduli

    assert parse_regional_moduli(" 1=0.5, 2=3;4=1e1  7=2 ") == ((1, 0.5), (2, 3.0), (4, 10.0), (7, 2.0))
    assert parse_regional_moduli("1 = 0.5 2= 3") == ((1, 0.5), (2, 3.0))  # spaces around "=", as typed
    assert parse_regional_moduli("") == ()
    for bad in ("2:5", "a=1", "2=", "1=0.5 3"):
        with pytest.raises(io.InputError, match="is not LABEL=KPA"):
            parse_regional_moduli(bad)
    assert sa.regional_moduli_from_gui(True, "2=10") == ((2, 10.0),)
    assert sa.regional_moduli_from_gui(False, "  ") == ()
    with pytest.raises(io.InputError, match="no regional moduli are given"):
        sa.regional_moduli_from_gui(True, "")
    with pytest.raises(io.InputError, match="no stiffness map is selected"):
        sa.regional_moduli_from_gui(False, "1=0.5")


# --- landmarks from and to markups ----------------------------------------------------------------

def test_landmarks_from_markups_are_lps_with_labels_and_unit_weights():
    ras = np.array([[10.0, -20.0, 30.0], [-1.5, 2.5, -3.5]])
    landmarks = sa.landmarks_from_markups_ras(ras, ["carina", "B1"], "EE points")
    assert np.array_equal(landmarks.points, np.array([[-10.0, 20.0, 30.0], [1.5, -2.5, -3.5]]))
    assert landmarks.labels == ("carina", "B1") and np.array_equal(landmarks.weights, [1.0, 1.0])
    assert "EE points" in landmarks.source


@pytest.mark.parametrize("points, defined, match", [
    (np.zeros((0, 3)), None, "no control points"),
    (np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]), [True, False], "point 2 .*has no position"),
    (np.array([[0.0, np.nan, 0.0], [1.0, 1.0, 1.0]]), None, "point 1 .*has no position"),
    (np.array([[1.0, 2.0, 3.0], [1.0, 2.0, 3.0]]), None, "points 1 and 2 are at the same position"),
])
def test_landmarks_from_markups_refuse_what_cannot_be_a_landmark(points, defined, match):
    labels = [f"P{n}" for n in range(len(points))]
    with pytest.raises(io.InputError, match=match):
        sa.landmarks_from_markups_ras(points, labels, "EE points", defined)


def test_landmark_pairs_of_different_counts_name_both_lists():
    ee = sa.landmarks_from_markups_ras(np.eye(3), ["a", "b", "c"], "EE points")
    ei = sa.landmarks_from_markups_ras(np.eye(3)[:2], ["a", "b"], "EI points")
    with pytest.raises(io.InputError, match=r"'EE points' has 3 points and the EI .*'EI points' 2.*same order"):
        sa.landmark_pairs_from_markups(ee, ei)
    pairs = sa.landmark_pairs_from_markups(ee, sa.landmarks_from_markups_ras(2 * np.eye(3), ["a", "b", "c"], "EI"))
    assert np.allclose(pairs.motion_mm, sa.points_ras_to_lps(np.eye(3)))


def test_predicted_landmarks_are_the_used_ones_in_ras():
    from types import SimpleNamespace

    ee = sa.landmarks_from_markups_ras(np.eye(3), ["a", "b", "c"], "EE")
    placed = SimpleNamespace(used=np.array([True, False, True]), pairs=SimpleNamespace(ee=ee))
    predicted_lps = np.array([[1.0, 2.0, 3.0], [np.nan] * 3, [4.0, 5.0, 6.0]])
    points, labels = sa.predicted_landmarks_ras(placed, {"predicted": predicted_lps})
    assert labels == ["a", "c"]
    assert np.array_equal(points, [[-1.0, -2.0, 3.0], [-4.0, -5.0, 6.0]])


def test_landmark_note_gives_counts_and_residuals():
    assert sa.landmark_note({}) is None
    note = sa.landmark_note({"landmarks": {"count": 5, "used": 4, "skipped": 1, "skipped_indices": [3],
                                           "residual_before_mm": {"mean": 6.0, "max": 9.5},
                                           "residual_after_mm": {"mean": 1.25, "max": 2.0}}})
    assert note == ("Landmarks: 4 of 5 used (1 outside the EE lung skipped: 3); residual mean 6.00 -> 1.25 mm, "
                    "max 9.50 -> 2.00 mm.")


def test_frame_output_names():
    names = sa.output_names("run 1")
    assert names["frames_browser"] == "run_1_frames" and names["frames_J"] == "run_1_frames_J"
    assert names["frames_zz"] == "run_1_frames_eps_zz" and names["landmarks_predicted"].startswith("run_1_")
    assert len(set(names.values())) == len(names)
