"""Matched landmarks: the files (CSV LPS/RAS, Slicer .mrk.json and .fcsv), their refusals, point
location in the mesh, and the fit term on a phantom with known truth, through the library and the
command line."""

from __future__ import annotations

import csv
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from LungFERegLib import phantom, pipeline
from LungFERegLib.cli import main
from LungFERegLib.io import InputError
from LungFERegLib.landmarks import pair_landmarks, read_landmark_pairs, read_landmarks
from LungFERegLib.resample import locate_points
from test_regions_fitting import ellipsoid_mesh

POINTS = np.array([[-12.5, 30.25, 7.0], [4.0, -2.5, -11.75], [0.125, 8.0, 3.5]])  # LPS mm


def write_csv(path: Path, points: np.ndarray, header: str = "x,y,z,label", extra=None) -> Path:
    rows = [header] + [",".join([f"{v:.17g}" for v in p] + [f"p{i}"] + ([str(extra[i])] if extra else []))
                       for i, p in enumerate(points)]
    path.write_text("\n".join(rows) + "\n")
    return path


def write_mrk_json(path: Path, points: np.ndarray, system: str | None) -> Path:
    markup = {"type": "Fiducial", "controlPoints": [{"label": f"p{i}", "position": list(map(float, p))}
                                                     for i, p in enumerate(points)]}
    if system:
        markup["coordinateSystem"] = system
    path.write_text(json.dumps({"@schema": "https://raw.githubusercontent.com/Slicer/Slicer/main/Modules/Loadable/"
                                "Markups/Resources/Schema/markups-schema-v1.0.0.json#", "markups": [markup]}))
    return path


def write_fcsv(path: Path, points: np.ndarray, system: str) -> Path:
    lines = ["# Markups fiducial file version = 4.13", f"# CoordinateSystem = {system}",
             "# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID"]
    lines += [f"{i},{p[0]},{p[1]},{p[2]},0,0,0,1,1,1,0,p{i},,,2,0" for i, p in enumerate(points)]  # 5.x's extra columns
    path.write_text("\n".join(lines) + "\n")
    return path


RAS = np.array([-1.0, -1.0, 1.0])


def test_every_format_and_frame_reads_the_same_lps_points(tmp_path):
    files = {
        "csv lps": (write_csv(tmp_path / "a.csv", POINTS), "lps"),
        "csv ras": (write_csv(tmp_path / "b.csv", POINTS * RAS, header="label_unused,z,y,x"[0:0] or "x,y,z,label"),
                    "ras"),
        "mrk.json lps": (write_mrk_json(tmp_path / "c.mrk.json", POINTS, "LPS"), "ras"),  # the file's own frame wins
        "mrk.json ras": (write_mrk_json(tmp_path / "d.mrk.json", POINTS * RAS, "RAS"), "lps"),
        "mrk.json none": (write_mrk_json(tmp_path / "e.mrk.json", POINTS * RAS, None), "ras"),
        "fcsv lps": (write_fcsv(tmp_path / "f.fcsv", POINTS, "LPS"), "ras"),
        "fcsv ras": (write_fcsv(tmp_path / "g.fcsv", POINTS * RAS, "RAS"), "lps"),
        "fcsv 0 (old RAS)": (write_fcsv(tmp_path / "h.fcsv", POINTS * RAS, "0"), "lps"),
    }
    for name, (path, frame) in files.items():
        read = read_landmarks(path, frame)
        np.testing.assert_allclose(read.points, POINTS, atol=1e-9, err_msg=name)
        assert read.labels == ("p0", "p1", "p2"), name
    # columns in any order, with weights
    reordered = tmp_path / "r.csv"
    reordered.write_text("weight,z,label,x,y\n" + "\n".join(f"{w},{p[2]},q{i},{p[0]},{p[1]}"
                                                             for i, (p, w) in enumerate(zip(POINTS, (1, 2, 0.5)))))
    read = read_landmarks(reordered)
    np.testing.assert_allclose(read.points, POINTS)
    np.testing.assert_allclose(read.weights, [1, 2, 0.5])


@pytest.mark.parametrize("content, message", [
    ("", "no landmarks in the file"),
    ("x,y,z\n", "no landmarks in the file"),
    ("x,y\n1,2\n", "has no column z"),
    ("x,y,z\n1,2,3\n4,5\n", "row 3 has 2 columns, the header 3"),
    ("x,y,z\n1,2,abc\n", "row 2: z = 'abc' is not a number"),
    ("x,y,z\n1,nan,3\n", "row 2: y = 'nan' is not a finite number"),
    ("x,y,z,weight\n1,2,3,-1\n", "row 2: weight -1 must be positive"),
    ("x,y,z\n1,2,3\n4,5,6\n1,2,3\n", "landmarks 1 and 3 are the same point"),
])
def test_bad_landmark_files_are_refused_naming_the_file_and_row(tmp_path, content, message):
    path = tmp_path / "bad.csv"
    path.write_text(content)
    with pytest.raises(InputError, match=message) as caught:
        read_landmarks(path)
    assert str(path) in str(caught.value)


def test_pairs_need_the_same_count_and_markups_files_must_be_markups(tmp_path):
    ee = read_landmarks(write_csv(tmp_path / "ee.csv", POINTS))
    ei = read_landmarks(write_csv(tmp_path / "ei.csv", POINTS[:2]))
    with pytest.raises(InputError, match="has 3 landmarks and .*ei.csv 2"):
        pair_landmarks(ee, ei)
    (tmp_path / "x.mrk.json").write_text('{"something": []}')
    with pytest.raises(InputError, match="not a Slicer markups file"):
        read_landmarks(tmp_path / "x.mrk.json")
    with pytest.raises(InputError, match="landmark file not found"):
        read_landmarks(tmp_path / "missing.csv")


def test_points_are_located_in_their_tets_with_exact_barycentric_weights():
    mesh = ellipsoid_mesh()
    rng = np.random.default_rng(0)
    points = rng.uniform(-26, 26, size=(400, 3))
    tets, weights = locate_points(mesh, points)
    inside = tets >= 0
    np.testing.assert_allclose(np.einsum("la,lai->li", weights[inside], mesh.points[mesh.tets[tets[inside]]]),
                               points[inside], atol=1e-9)
    assert np.all(weights[inside] >= -1e-9)
    # the exhaustive search (every point tried in every tet) finds the same points inside
    exhaustive, _ = locate_points(mesh, points, candidates=1)
    np.testing.assert_array_equal(exhaustive >= 0, inside)
    radius = np.linalg.norm(points / [20.0, 15.0, 25.0], axis=1)
    assert np.all(inside[radius < 0.9]) and not np.any(inside[radius > 1.1])


@pytest.fixture(scope="module")
def truth_case():
    """The seed-0 phantom and 40 interior landmark pairs from its analytic map: 12 to fit, 28 held out."""
    case = phantom.make_phantom(seed=0)
    g = case.geometry
    depth = ndimage.distance_transform_edt(case.ee_mask, sampling=g.spacing[::-1])
    deep = np.argwhere(depth > 3.0)
    pick = deep[np.random.default_rng(1).choice(len(deep), 40, replace=False)]
    X = g.index_to_lps(pick[:, ::-1].astype(float))
    return case, X, X + phantom.truth_displacement_at(X, case.parameters)


def held_out_error(result, X, Y) -> float:
    tets, weights = locate_points(result.ee_mesh, X)
    assert np.all(tets >= 0)
    u = np.einsum("la,lai->li", weights, result.displacement[result.ee_mesh.tets[tets]])
    return float(np.linalg.norm(X + u - Y, axis=1).mean())


def test_interior_landmarks_bring_held_out_points_closer_to_the_truth(truth_case, tmp_path):
    """The surface fixes where the boundary goes, not how the tissue slides: twelve interior pairs
    taken from the truth pull the interior toward it, and the error at 28 other interior points
    drops (measured: 0.94 -> 0.27 mm)."""
    case, X, Y = truth_case
    g = case.geometry
    options = pipeline.RegistrationOptions(mesh_size_mm=1.5)  # the default radius: 5 % of the lung height
    plain = pipeline.register(case.ee_mask, g, case.ei_mask, g, replace(options, fine="hyperelastic"),
                              fixed_mask=case.fixed_mask)
    pairs = read_landmark_pairs(write_csv(tmp_path / "ee.csv", X[:12]), write_csv(tmp_path / "ei.csv", Y[:12]))
    pulled = pipeline.register(case.ee_mask, g, case.ei_mask, g, options, fixed_mask=case.fixed_mask, landmarks=pairs)
    assert pulled.summary["options"]["fine"] == "hyperelastic"  # "auto" with landmarks and no CTs
    assert pulled.summary["landmarks"]["radius_mm"] == pytest.approx(0.06 * pulled.summary["surface_error"][
        "characteristic_length_mm"])
    before, after = held_out_error(plain, X[12:], Y[12:]), held_out_error(pulled, X[12:], Y[12:])
    assert after < 0.75 * before, (before, after)
    record = pulled.summary["landmarks"]
    assert record["used"] == 12 and record["skipped"] == 0 and record["weight"] == options.landmark_weight
    assert record["residual_after_mm"]["mean"] < 0.6 * record["residual_before_mm"]["mean"]
    np.testing.assert_allclose(record["residual_before_mm"]["max"], np.linalg.norm(Y[:12] - X[:12], axis=1).max())
    # the summary measures the points as read from the files (6 decimals)
    assert held_out_error(pulled, X[:12], Y[:12]) == pytest.approx(record["residual_after_mm"]["mean"], abs=1e-5)


def test_the_same_points_in_every_format_give_the_same_fit_and_outside_points_are_skipped(truth_case, tmp_path):
    """CSV in LPS, CSV in RAS, .mrk.json and .fcsv: one fit, to the last bit. An EE landmark just
    outside the mesh is left out by its index; one far outside both lungs is refused."""
    case, X, Y = truth_case
    g = case.geometry
    options = pipeline.RegistrationOptions(mesh_size_mm=2.0, fine="springs")
    outside = X.mean(axis=0, keepdims=True) + [150.0, 0.0, 0.0]  # far from both lungs: another frame
    near = X[:1] + 0.0
    ee_points = np.vstack([X[:5], near])
    ei_points = np.vstack([Y[:5], Y[:1]])
    lung_box_edge = np.argwhere(case.ee_mask).min(axis=0)
    just_out = g.index_to_lps(np.array([lung_box_edge[::-1] - [0.0, 0.0, 2.0]]).astype(float))
    ee_points[-1], ei_points[-1] = just_out[0], just_out[0]
    fits = {}
    for name, (ee_file, ei_file, frame) in {
        "csv": (write_csv(tmp_path / "ee.csv", ee_points), write_csv(tmp_path / "ei.csv", ei_points), "lps"),
        "csv ras": (write_csv(tmp_path / "ee_ras.csv", ee_points * RAS), write_csv(tmp_path / "ei_ras.csv", ei_points * RAS),
                    "ras"),
        "mrk.json": (write_mrk_json(tmp_path / "ee.mrk.json", ee_points * RAS, "RAS"),
                     write_mrk_json(tmp_path / "ei.mrk.json", ei_points * RAS, "RAS"), "lps"),
        "fcsv": (write_fcsv(tmp_path / "ee.fcsv", ee_points, "LPS"), write_fcsv(tmp_path / "ei.fcsv", ei_points, "LPS"),
                 "lps"),
    }.items():
        fits[name] = pipeline.register(case.ee_mask, g, case.ei_mask, g, options, fixed_mask=case.fixed_mask,
                                       landmarks=read_landmark_pairs(ee_file, ei_file, frame))
    reference = fits.pop("csv")
    for name, result in fits.items():
        np.testing.assert_allclose(result.displacement, reference.displacement, atol=1e-9, err_msg=name)
    assert reference.summary["landmarks"]["skipped_indices"] == [6] and reference.summary["landmarks"]["used"] == 5
    far = write_csv(tmp_path / "far_ee.csv", np.vstack([X[:2], outside]))
    with pytest.raises(InputError, match=r"landmark 3 \(p2\) lies .* mm outside the EE lung .*--landmarks-frame"):
        pipeline.register(case.ee_mask, g, case.ei_mask, g, options, fixed_mask=case.fixed_mask,
                          landmarks=read_landmark_pairs(far, write_csv(tmp_path / "far_ei.csv", np.vstack([Y[:2], outside]))))


def test_run_with_landmarks_writes_their_residuals_and_refuses_bad_pairs(truth_case, tmp_path, capsys):
    case, X, Y = truth_case
    phantom_dir = tmp_path / "ph"
    phantom.write_phantom(case, phantom_dir)
    ee, ei = write_csv(tmp_path / "ee.csv", X[:6]), write_csv(tmp_path / "ei.csv", Y[:6])
    args = ["run", "--ee", str(phantom_dir / "ee_mask.nii.gz"), "--ei", str(phantom_dir / "ei_mask.nii.gz"),
            "--fixed", str(phantom_dir / "fixed_mask.nii.gz"), "--mesh-size", "2", "--fine", "none", "--quiet"]
    assert main([*args, "--out", str(tmp_path / "R"), "--landmarks-ee", str(ee), "--landmarks-ei", str(ei),
                 "--landmark-weight", "50"]) == 0
    assert "landmarks: 6 used, 0 outside the EE mesh skipped" in capsys.readouterr().out
    summary = json.loads((tmp_path / "R" / "summary.json").read_text())
    assert summary["landmarks"]["used"] == 6 and summary["options"]["landmark_weight"] == 50.0
    assert "landmarks.csv" in summary["files"]
    with open(tmp_path / "R" / "landmarks.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 6 and all(r["used"] == "1" for r in rows)
    after = np.array([float(r["residual_after_mm"]) for r in rows])
    assert after.mean() == pytest.approx(summary["landmarks"]["residual_after_mm"]["mean"], rel=1e-4)
    predicted = np.array([[float(r[f"predicted_{a}"]) for a in "xyz"] for r in rows])
    np.testing.assert_allclose(np.linalg.norm(predicted - Y[:6], axis=1), after, atol=1e-3)
    # refusals: exit 2, one line naming the problem, and no output folder
    short = write_csv(tmp_path / "short.csv", Y[:5])
    for extra, message in ((["--landmarks-ee", str(ee)], "give both --landmarks-ee and --landmarks-ei"),
                           (["--landmarks-ee", str(ee), "--landmarks-ei", str(short)], "has 6 landmarks and"),
                           (["--landmarks-ee", str(ee), "--landmarks-ei", str(ei), "--landmark-weight", "0"],
                            "--landmark-weight must be a positive number")):
        assert main([*args, "--out", str(tmp_path / "bad"), *extra]) == 2
        assert message in capsys.readouterr().err
        assert not (tmp_path / "bad").exists()


def test_a_landmark_with_a_radius_moves_a_weighted_mean_of_its_own_lungs_tissue(tmp_path):
    """landmark_term(radius): each landmark's three rows are a Gaussian partition of unity over the
    nodes of its own lung within 2 R, so a rigid shift moves it by exactly the shift, and nodes of
    the other lung never enter."""
    from LungFERegLib.landmarks import landmark_term, place_landmarks
    from LungFERegLib.mesh import boundary_facets, node_components
    from test_regions_fitting import two_lungs

    mesh = two_lungs()
    lung = node_components(mesh.n_nodes, mesh.tets)[1]
    centres = np.array([mesh.points[lung == c].mean(axis=0) for c in range(lung.max() + 1)])
    motion = np.array([[1.0, 2.0, 3.0], [-1.0, 0.5, 0.0]])
    pairs = read_landmark_pairs(write_csv(tmp_path / "ee.csv", centres), write_csv(tmp_path / "ei.csv", centres + motion))
    facets, _ = boundary_facets(mesh.tets)
    placed = place_landmarks(mesh, pairs, mesh.points[np.unique(facets)], mesh.points[np.unique(facets)])
    wide = landmark_term(mesh, placed, 3.0, radius_mm=40.0)  # wider than either lung: only its own lung counts
    rows = wide.matrix.tocsr()
    np.testing.assert_allclose(np.asarray(rows.sum(axis=1)).ravel(), 1.0)
    for l in range(2):
        touched = np.unique(rows[3 * l].indices // 3)
        assert set(lung[touched]) == {lung[mesh.tets[placed.tets[l], 0]]}
    shift = np.array([0.3, -0.2, 0.1])
    np.testing.assert_allclose(wide.residuals(np.broadcast_to(shift, mesh.points.shape)).reshape(2, 3), shift - motion)
    np.testing.assert_allclose(wide.weights, 3.0)
    point = landmark_term(mesh, placed, 3.0)  # radius 0: the interpolated point itself
    assert point.matrix.getnnz() == 2 * 3 * 4


def test_a_landmarks_mean_is_over_the_tissue_volume_not_the_nodes_of_a_graded_mesh(tmp_path):
    """On a mesh graded along x (nodes crowded toward x = 0, as a graded mesh crowds them near the
    surface), a landmark's Gaussian mean of a linear displacement field is the field at the
    landmark: each node weighs its share of the volume. Counting nodes alike (the weights before)
    pulls the mean toward the crowded side, here by a millimetre."""
    from LungFERegLib.landmarks import landmark_term, place_landmarks
    from LungFERegLib.mesh import TetMesh, boundary_facets
    from test_mechanics import box_mesh

    box = box_mesh((24, 12, 12), (1.0, 1.0, 1.0))
    points = box.points * [80.0, 40.0, 40.0]
    points[:, 0] = 80.0 * box.points[:, 0] ** 2  # spacing from 0.14 mm at x = 0 to 6.5 mm at x = 80
    mesh = TetMesh(points, box.tets)
    centre = np.array([[20.0, 20.0, 20.0]])  # spacing along x 1.5 mm at x = 4 to 4.5 mm at x = 36
    pairs = read_landmark_pairs(write_csv(tmp_path / "ee.csv", centre), write_csv(tmp_path / "ei.csv", centre))
    facets, _ = boundary_facets(mesh.tets)
    placed = place_landmarks(mesh, pairs, mesh.points[np.unique(facets)], mesh.points[np.unique(facets)])
    term = landmark_term(mesh, placed, 1.0, radius_mm=8.0)
    gradient = np.array([[0.10, -0.05, 0.02], [0.03, 0.08, 0.0], [-0.02, 0.01, 0.12]])
    field = (mesh.points - centre) @ gradient.T + [1.0, -2.0, 0.5]
    mean = term.residuals(field).reshape(3)  # motion 0: the mean itself
    np.testing.assert_allclose(mean, [1.0, -2.0, 0.5], atol=0.01)  # within 0.0045
    rows = term.matrix.tocsr()[0]  # the x row: which nodes, and the kernel alone as the old weights
    nodes = rows.indices // 3
    kernel = np.exp(-0.5 * np.sum((mesh.points[nodes] - centre) ** 2, axis=1) / 8.0**2)
    by_count = kernel @ field[nodes] / kernel.sum()
    assert np.abs(by_count - [1.0, -2.0, 0.5]).max() > 0.08, by_count  # 0.108: the mean 1.1 mm off, at x = 18.9
