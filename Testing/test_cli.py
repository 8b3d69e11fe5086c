"""The ``lungfereg`` command line against its contract (issue 2), end to end on the phantom.

Every test calls ``LungFERegLib.cli.main([...])`` in-process on files written by
``lungfereg phantom``. The expensive runs (phantom, one ``run``, one run with the EI mask on
another grid, one ``demo``) happen once per module. The main phantom lies on an oblique grid with
anisotropic voxels, so the displacement field, the strain images and the meshes are checked on a
grid whose axes are not the LPS axes.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk
from scipy.spatial import cKDTree

from LungFERegLib import io, mesh_io
from LungFERegLib.cli import main
from LungFERegLib.geometry import TENSOR_COMPONENTS, ImageGeometry
from LungFERegLib.mesh import boundary_facets

MESH_SIZE = "2"
MAIN_GRID = ["--direction", "oblique", "--spacing", "0.6", "0.7", "0.8"]
OTHER_GRID = ["--direction", "lps", "--spacing", "0.7", "0.7", "0.7"]
CHECKER = Path(__file__).resolve().parents[1].parent / "shared" / "tools" / "check_run_output.py"
CONTRACT_FILES = (["summary.json", "displacement.nii.gz", "lung_mask.nii.gz", "jacobian.nii.gz",
                   "mesh_ee.vtu", "mesh_ei_predicted.vtu", "surface_error.vtp", "report.png", "report.html"]
                  + [f"strain_{c}.nii.gz" for c in TENSOR_COMPONENTS])


def folder_hashes(folder: Path) -> dict[str, str]:
    """SHA-256 of every file below folder, keyed by relative path."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def run_args(phantom: Path, out: Path, *extra: str, ei: Path | None = None) -> list[str]:
    return ["run", "--ee", str(phantom / "ee_mask.nii.gz"), "--ei", str(ei or phantom / "ei_mask.nii.gz"),
            "--out", str(out), "--ct", str(phantom / "ee_ct.nii.gz"),
            "--fixed", str(phantom / "fixed_mask.nii.gz"), "--mesh-size", MESH_SIZE, "--quiet", *extra]


@pytest.fixture(scope="module")
def phantom_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cli") / "phantom"
    assert main(["phantom", str(out), *MAIN_GRID]) == 0
    return out


@pytest.fixture(scope="module")
def run_dir(phantom_dir: Path, tmp_path_factory) -> tuple[Path, dict[str, str], dict[str, str]]:
    """One ``lungfereg run``; returns (output folder, input hashes before, input hashes after)."""
    before = folder_hashes(phantom_dir)
    out = tmp_path_factory.mktemp("run") / "R"
    assert main(run_args(phantom_dir, out)) == 0
    return out, before, folder_hashes(phantom_dir)


@pytest.fixture(scope="module")
def summary(run_dir) -> dict:
    return json.loads((run_dir[0] / "summary.json").read_text())


# --------------------------------------------------------------------------- 1. the contract

def test_every_run_option_has_help_with_units():
    import argparse

    from LungFERegLib.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    run = sub.choices["run"]
    options = {a.dest: a for a in run._actions if a.option_strings and a.dest != "help"}
    assert {"ee", "ei", "out", "ct", "fixed", "ee_label", "ei_label", "mesh_size", "E", "nu", "fine"} <= set(options)
    for name, action in options.items():
        assert action.help and len(action.help) > 10, name
    assert "mm" in options["mesh_size"].help and "kPa" in options["E"].help and "0.5" in options["nu"].help
    assert options["nu"].default == 0.3 and options["fine"].default == "auto"
    assert options["hilum"].default == "auto" and options["hilum"].choices == ("auto", "fixed", "translate", "deform")
    # the closing advice of run --help names only real options and values, and parses as a run
    recipe = re.search(r"(--mesher gmsh .*)\n", run.epilog).group(1).split()
    parsed = run.parse_args(["--ee", "a.nii", "--ei", "b.nii", "--out", "o", *recipe, "--hilum", "deform"])
    assert (parsed.mesher, parsed.fine, parsed.hyperelastic_far_power) == ("gmsh", "hyperelastic", 4.0)
    flags = set(re.findall(r"--[a-z][a-z-]+", run.epilog))
    assert flags and flags <= {s for a in run._actions for s in a.option_strings}, flags
    for value in re.findall(r"--hilum (\w+)", run.epilog):
        assert value in options["hilum"].choices


def test_hilum_field_spacing_and_material_options_reach_the_registration_options():
    from LungFERegLib.arguments import options_from_args as _options_from
    from LungFERegLib.cli import build_parser

    args = build_parser().parse_args(["run", "--ee", "a.nii", "--ei", "b.nii", "--out", "o", "--hilum", "translate",
                                      "--field-spacing", "12.5", "--material", "neo-hookean"])
    assert _options_from(args).hilum == "translate" and _options_from(args).field_spacing_mm == 12.5
    assert _options_from(args).material == "neo-hookean"
    deform = build_parser().parse_args(["run", "--ee", "a", "--ei", "b", "--out", "o", "--hilum", "deform",
                                        "--fine", "hyperelastic"])
    assert _options_from(deform).hilum == "deform"
    far = build_parser().parse_args(["run", "--ee", "a", "--ei", "b", "--out", "o", "--hyperelastic-far-power", "4"])
    assert _options_from(far).hyperelastic_far_power == 4.0
    assert _options_from(build_parser().parse_args(["run", "--ee", "a", "--ei", "b", "--out", "o"])).field_spacing_mm is None


def test_regional_stiffness_from_a_label_file(phantom_dir, tmp_path, capsys):
    """--stiffness-map with --regional-E: the label map is read on its own grid (here the EE CT's),
    the summary records the region and the map among the inputs, the folder meets the contract;
    a map of non-integer values and a malformed LABEL=KPA are refused with exit status 2."""
    from LungFERegLib.io import geometry_of_file, read_image, write_image
    from LungFERegLib.mesh_io import read_vtu

    ct, geometry = read_image(phantom_dir / "ee_ct.nii.gz")
    z = geometry.voxel_centres_lps()[..., 2]
    labels = phantom_dir.parent / "stiffness_labels.nii.gz"
    write_image(labels, np.where(z > np.median(z), 4, 0).astype(np.int16), geometry)
    out = tmp_path / "R"
    assert main(run_args(phantom_dir, out, "--fine", "none", "--stiffness-map", str(labels),
                         "--regional-E", "4=5", "0=2.5")) == 0
    summary = json.loads((out / "summary.json").read_text())
    regional = summary["options"]["regional_E_kPa"]
    assert regional["4"]["E_kPa"] == 5.0 and regional["4"]["tets"] > 0
    assert regional["4"]["tets"] + regional["0"]["tets"] >= summary["mesh"]["tets"]  # tets on the cut count twice
    assert regional["4"]["volume_fraction"] + regional["0"]["volume_fraction"] == pytest.approx(1.0, abs=1e-12)
    assert summary["inputs"]["stiffness_map"] == str(labels)
    mesh, _, cells = read_vtu(out / "mesh_ee.vtu")  # each tet's modulus: its volume mean
    corner_z = mesh.points[mesh.tets][..., 2]
    above = corner_z.min(axis=1) > np.median(z) + float(np.linalg.norm(geometry.spacing))
    below = corner_z.max(axis=1) < np.median(z) - float(np.linalg.norm(geometry.spacing))
    assert np.all(cells["youngs_modulus_kPa"][above] == 5.0) and np.all(cells["youngs_modulus_kPa"][below] == 2.5)
    assert {"stress_mean", "von_mises", "stress_xz"} <= set(cells)
    mean_stress, _ = read_image(out / "stress_mean.nii.gz")
    von_mises, _ = read_image(out / "stress_von_mises.nii.gz")
    lung, _ = read_image(out / "lung_mask.nii.gz")
    assert np.all(von_mises[lung > 0] >= 0) and np.all(mean_stress[lung == 0] == 0) and np.any(mean_stress[lung > 0] != 0)
    if CHECKER.exists():
        proc = subprocess.run([sys.executable, str(CHECKER), str(out), str(phantom_dir / "ee_ct.nii.gz")],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stdout + proc.stderr
    assert geometry_of_file(labels).same_grid(geometry)
    code = main(run_args(phantom_dir, tmp_path / "bad", "--stiffness-map", str(phantom_dir / "ee_ct.nii.gz"),
                         "--regional-E", "4=5"))
    assert code == 2 and "not a label image" in capsys.readouterr().err and not (tmp_path / "bad").exists()
    with pytest.raises(SystemExit) as exit_info:
        main(run_args(phantom_dir, tmp_path / "bad", "--stiffness-map", str(labels), "--regional-E", "4:5"))
    assert exit_info.value.code == 2 and "is not LABEL=KPA" in capsys.readouterr().err


def test_shared_checker_accepts_the_run_folder(run_dir, phantom_dir):
    if not CHECKER.exists():
        pytest.skip(f"{CHECKER} not found (the shared tools are not next to the repository)")
    proc = subprocess.run([sys.executable, str(CHECKER), str(run_dir[0]), str(phantom_dir / "ee_ct.nii.gz")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_run_folder_and_files_follow_the_umask(run_dir):
    """A shared lab server: colleagues read the results when the umask lets them. tempfile makes
    0600 files and 0700 folders whatever the umask; the run must give every file and folder the
    mode a plain open/mkdir would."""
    out = run_dir[0]
    mask = io.current_umask()
    modes = {p.relative_to(out): p.stat().st_mode & 0o777 for p in (out, *out.rglob("*"))}
    wrong = {str(p): oct(m) for p, m in modes.items()
             if m != (0o777 if (out / p).is_dir() else 0o666) & ~mask}
    assert len(modes) > 20 and not wrong, f"umask {oct(mask)}: {wrong}"


def test_every_contract_file_exists(run_dir, summary):
    out = run_dir[0]
    for name in CONTRACT_FILES:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert (out / "report.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert set(summary["files"]) == {p.name for p in out.iterdir()}
    # the temporary folder was renamed into place, nothing else is left next to it
    assert [p.name for p in out.parent.iterdir()] == ["R"]



def test_the_report_page_beside_the_picture_needs_no_other_file(run_dir, summary):
    """report.html of a ``lungfereg run``: its one picture is report.png inlined, it refers to
    no file and no address, and it shows the run's numbers."""
    import base64

    out = run_dir[0]
    text = (out / "report.html").read_text(encoding="utf-8")
    urls = re.findall(r"""(?:src|href|srcset|data|action)\s*=\s*["']?([^"' >]+)""", text, flags=re.I)
    assert len(urls) == 1 and urls[0].startswith("data:image/png;base64,")
    assert base64.b64decode(urls[0].split(",", 1)[1], validate=True) == (out / "report.png").read_bytes()
    assert "<script" not in text.lower() and "<link" not in text.lower()
    cells = dict(re.findall(r"<tr><td>([^<]*)</td><td class=n>([^<]*)</td>", text))
    assert float(cells["Hausdorff (mm)"]) == pytest.approx(summary["surface_error"]["hausdorff_mm"], rel=1e-3)
    assert float(cells["total"]) == pytest.approx(summary["timings_s"]["total"], rel=1e-2)
    assert "report.html" in summary["files"]

def test_summary_keys_and_values(summary):
    assert summary["frame"] == "LPS"
    mesh = summary["mesh"]
    assert mesh["nodes"] > 0 and mesh["tets"] > mesh["nodes"]
    assert mesh["inverted_elements"] == 0
    assert 0.0 < mesh["min_dihedral_deg"] < 70.6
    assert 0.9 < summary["masks"]["ee_inside_ei_fraction"] <= 1.0  # breathing: EE mostly inside EI (0.97)
    err = summary["surface_error"]
    for key in ("hausdorff_mm", "hausdorff_percent", "hd95_mm", "mean_mm", "characteristic_length_mm"):
        assert np.isfinite(err[key]) and err[key] >= 0, key
    assert err["hausdorff_percent"] == pytest.approx(100 * err["hausdorff_mm"] / err["characteristic_length_mm"])
    assert err["mean_mm"] <= err["hd95_mm"] <= err["surface_hausdorff_mm"] + 1e-9
    assert 35.0 < err["characteristic_length_mm"] < 45.0  # the phantom's EE lung height (40-43 mm nominal)
    for c in (*TENSOR_COMPONENTS, "J"):
        stats = summary["strain"][c]
        assert np.isfinite(stats["mean"]) and stats["std"] >= 0, c
        assert stats["min"] <= stats["mean"] <= stats["max"], c
    assert summary["strain"]["J"]["mean"] > 1.1  # inspiration: the lung gains volume
    loads = summary["loads"]
    assert "kPa" in loads["unit"]
    assert loads["coarse"] and all(np.isfinite(v) for v in loads["coarse"].values())
    timings = summary["timings_s"]
    stages = {k: v for k, v in timings.items() if k != "total"}
    assert {"meshing", "coarse_fit", "fine_fit", "resampling"} <= set(stages)
    assert sum(stages.values()) <= timings["total"] + 0.01 * len(stages)


def test_displacement_is_a_vector_image_on_the_ct_grid(run_dir, phantom_dir):
    ct = sitk.ReadImage(str(phantom_dir / "ee_ct.nii.gz"))
    field = sitk.ReadImage(str(run_dir[0] / "displacement.nii.gz"))
    assert field.GetNumberOfComponentsPerPixel() == 3
    assert field.GetPixelID() in (sitk.sitkVectorFloat32, sitk.sitkVectorFloat64)
    assert _same_grid(field, ct)
    for name in ("lung_mask", "jacobian", *(f"strain_{c}" for c in TENSOR_COMPONENTS)):
        image = sitk.ReadImage(str(run_dir[0] / f"{name}.nii.gz"))
        assert image.GetNumberOfComponentsPerPixel() == 1, name
        assert _same_grid(image, ct), name
    # the displacement is defined everywhere (nearest lung value outside), and finite
    u = sitk.GetArrayFromImage(field)
    assert np.all(np.isfinite(u)) and np.abs(u).max() < 20.0


def _same_grid(a: sitk.Image, b: sitk.Image) -> bool:
    return (a.GetSize() == b.GetSize() and np.allclose(a.GetSpacing(), b.GetSpacing(), atol=1e-6)
            and np.allclose(a.GetOrigin(), b.GetOrigin(), atol=1e-4)
            and np.allclose(a.GetDirection(), b.GetDirection(), atol=1e-6))


def test_strain_images_are_zero_outside_the_lung_mask(run_dir):
    lung, _ = io.read_image(run_dir[0] / "lung_mask.nii.gz")
    lung = lung.astype(bool)
    assert lung.sum() > 10_000
    for name in ("jacobian", *(f"strain_{c}" for c in TENSOR_COMPONENTS)):
        values, _ = io.read_image(run_dir[0] / f"{name}.nii.gz")
        assert np.all(values[~lung] == 0), name
        assert np.any(values[lung] != 0), name
    jac, _ = io.read_image(run_dir[0] / "jacobian.nii.gz")
    assert np.all(jac[lung] > 0)


def test_lung_mask_is_the_ee_lung_and_displacement_outside_is_the_nearest_lung_value(run_dir, phantom_dir):
    """Outside the lung, up to FILL_MARGIN_MM beyond its bounding box, the displacement is the value
    of the nearest lung voxel; further out, that of the nearest voxel of the widened box."""
    from LungFERegLib.pipeline import FILL_MARGIN_MM

    lung, geometry = io.read_image(run_dir[0] / "lung_mask.nii.gz")
    lung = lung.astype(bool)
    ee, _ = io.read_mask(phantom_dir / "ee_mask.nii.gz")
    assert 2 * np.sum(lung & ee) / (lung.sum() + ee.sum()) > 0.95  # Dice of the mesh voxels vs the EE mask
    u, _ = io.read_image(run_dir[0] / "displacement.nii.gz")
    centres = geometry.voxel_centres_lps()
    tree = cKDTree(centres[lung])
    inside_u = u[lung]
    rng = np.random.default_rng(1)
    outside = np.flatnonzero(~lung.ravel())
    pick = rng.choice(outside, 200, replace=False)
    points = centres.reshape(-1, 3)[pick]
    distance, _ = tree.query(points)
    assert distance.max() > 5.0  # samples reach far from the lung
    margin = int(np.ceil(FILL_MARGIN_MM / min(geometry.spacing)))
    occupied = np.argwhere(lung)
    lo, hi = np.maximum(occupied.min(axis=0) - margin, 0), np.minimum(occupied.max(axis=0) + margin, lung.shape)
    kji = np.stack(np.unravel_index(pick, lung.shape), axis=1)
    beyond = 0
    for point, d, value, index in zip(points, distance, u.reshape(-1, 3)[pick], kji):
        clamped = np.clip(index, lo, hi)
        if np.any(clamped != index):  # beyond the widened box: the value of its nearest box voxel
            beyond += 1
            np.testing.assert_array_equal(value, u[tuple(clamped)])
            continue
        candidates = tree.query_ball_point(point, d + 1e-4)  # all equally near lung voxels (mm)
        assert np.any(np.all(np.abs(inside_u[candidates] - value) <= 1e-6, axis=1)), (point, d)
    assert 0 < beyond < len(pick)  # both rules are exercised


def test_meshes_match_the_summary(run_dir, summary):
    mesh, point_data, cell_data = mesh_io.read_vtu(run_dir[0] / "mesh_ee.vtu")
    assert mesh.n_tets == summary["mesh"]["tets"] and mesh.n_nodes == summary["mesh"]["nodes"]
    assert point_data["displacement"].shape == (mesh.n_nodes, 3)
    for name in (*TENSOR_COMPONENTS, "J", "region"):
        assert cell_data[name].shape[0] == mesh.n_tets, name
    predicted, _, _ = mesh_io.read_vtu(run_dir[0] / "mesh_ei_predicted.vtu")
    np.testing.assert_allclose(predicted.points, mesh.points + point_data["displacement"], atol=1e-5)
    # the per-node surface error map lives on the deformed EE boundary
    points, triangles, pdata, _ = mesh_io.read_vtp(run_dir[0] / "surface_error.vtp")
    boundary = np.unique(boundary_facets(mesh.tets)[0])
    assert len(points) == len(boundary)
    np.testing.assert_allclose(points, predicted.points[boundary], atol=1e-5)
    err = summary["surface_error"]
    assert pdata["distance_mm"].max() <= err["surface_hausdorff_mm"] + 1e-6
    np.testing.assert_allclose(pdata["distance_percent"], 100 * pdata["distance_mm"] / err["characteristic_length_mm"],
                               rtol=1e-6)


def _barycentric_in_mesh(points: np.ndarray, corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Brute force: for each point (p, 3) the index of a tet (corners (m, 4, 3)) containing it and
    its barycentric weights (p, 4)."""
    edges = np.transpose(corners[:, 1:] - corners[:, :1], (0, 2, 1))  # (m, 3, 3)
    inverse = np.linalg.inv(edges)
    local = np.einsum("mab,pmb->pma", inverse, points[:, None, :] - corners[None, :, 0])
    weights = np.concatenate([1 - local.sum(axis=2, keepdims=True), local], axis=2)  # (p, m, 4)
    tet = np.argmax(weights.min(axis=2), axis=1)
    return tet, weights[np.arange(len(points)), tet]


def test_displacement_field_is_the_itk_transform_of_the_mesh_displacement(run_dir):
    """displacement.nii.gz as an ITK DisplacementFieldTransform maps EE points X to X + u(X)."""
    image = sitk.ReadImage(str(run_dir[0] / "displacement.nii.gz"))
    transform = sitk.DisplacementFieldTransform(sitk.Cast(image, sitk.sitkVectorFloat64))
    lung, geometry = io.read_image(run_dir[0] / "lung_mask.nii.gz")
    mesh, point_data, _ = mesh_io.read_vtu(run_dir[0] / "mesh_ee.vtu")
    u = point_data["displacement"]
    assert np.abs(u).max() > 1.0  # a real breathing motion, not a zero field

    # at voxel centres in the lung the transform returns the P1 (barycentric) mesh displacement
    rng = np.random.default_rng(0)
    k, j, i = np.nonzero(lung)
    pick = rng.choice(len(k), 25, replace=False)
    centres = geometry.index_to_lps(np.column_stack([i[pick], j[pick], k[pick]]))
    tet, weights = _barycentric_in_mesh(centres, mesh.points[mesh.tets])
    inside = weights.min(axis=1) > -1e-9
    assert inside.mean() > 0.9  # voxels of the output lung mask lie in the mesh
    expected = np.einsum("pn,pnc->pc", weights[inside], u[mesh.tets[tet[inside]]])
    moved = np.array([transform.TransformPoint(tuple(p)) for p in centres[inside]])
    np.testing.assert_allclose(moved - centres[inside], expected, atol=1e-4)

    # at interior mesh nodes, whose 2x2x2 voxel neighbourhood is lung, X + u(X) within 0.05 mm
    interior = np.setdiff1d(np.arange(mesh.n_nodes), np.unique(boundary_facets(mesh.tets)[0]))
    ijk = geometry.lps_to_index(mesh.points[interior])
    low = np.floor(ijk).astype(int)
    in_grid = np.all((low >= 0) & (low + 1 < np.asarray(geometry.size)), axis=1)
    nodes, low = interior[in_grid], low[in_grid]
    surrounded = np.ones(len(nodes), bool)
    for d in np.ndindex(2, 2, 2):
        c = low + np.asarray(d)
        surrounded &= lung[c[:, 2], c[:, 1], c[:, 0]] > 0
    nodes = nodes[surrounded]
    assert len(nodes) > 50
    moved = np.array([transform.TransformPoint(tuple(p)) for p in mesh.points[nodes]])
    error = np.linalg.norm(moved - (mesh.points[nodes] + u[nodes]), axis=1)
    # trilinear interpolation of a piecewise-linear field misses the kinks at the nodes by a small
    # fraction of a voxel times the jump of the gradient: measured median 0.005 mm, max 0.06 mm
    message = f"max {error.max():.3f} mm, 99th pct {np.percentile(error, 99):.4f} mm, median {np.median(error):.4f} mm"
    assert np.percentile(error, 99) <= 0.05 and error.max() <= 0.1, message


# --------------------------------------------------------------------------- 2. atomic output

def test_inputs_are_not_modified(run_dir):
    _, before, after = run_dir
    assert before == after and len(before) >= 10


def _only_line(stderr: str) -> str:
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1, stderr
    return lines[0]


def test_existing_non_empty_output_folder_is_refused_and_untouched(phantom_dir, tmp_path, capsys):
    out = tmp_path / "R"
    out.mkdir()
    (out / "keep.txt").write_text("earlier results")
    (out / "sub").mkdir()
    (out / "sub" / "data.bin").write_bytes(b"\x00\x01")
    before = folder_hashes(out)
    assert main(run_args(phantom_dir, out)) == 2
    line = _only_line(capsys.readouterr().err)
    assert "not empty" in line and "--overwrite" in line and str(out.name) in line
    assert folder_hashes(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["R"]


def test_overwrite_replaces_an_old_output_folder_atomically(phantom_dir, tmp_path, summary):
    out = tmp_path / "R"
    out.mkdir()
    (out / "stale.txt").write_text("from an older run")
    assert main(run_args(phantom_dir, out, "--overwrite", "--fine", "none")) == 0
    assert not (out / "stale.txt").exists()
    assert all((out / name).is_file() for name in CONTRACT_FILES)
    new = json.loads((out / "summary.json").read_text())
    assert new["options"]["fine"] == "none" and new["mesh"]["tets"] == summary["mesh"]["tets"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["R"]  # no .old or .partial folder left


@pytest.mark.skipif(os.name == "nt", reason="abandoned folders are detected by POSIX process ids only")
def test_folders_left_by_a_killed_run_are_removed_by_the_next(phantom_dir, tmp_path):
    """A run killed outright (SIGKILL, the out-of-memory killer) cannot clean up its hidden
    temporary folder; the next run to the same --out removes it, and only it: not a live run's,
    another host's, or one without an owner file."""
    import signal
    import socket

    from LungFERegLib.io import OWNER_FILE

    out = tmp_path / "R"
    code = ("import os, sys\nfrom LungFERegLib.io import prepare_output_folder\n"
            "tmp = prepare_output_folder(sys.argv[1], False, [])\n"
            "(tmp / 'strain_zz.nii.gz').write_bytes(b'half written')\n"
            "os.kill(os.getpid(), 9)\n")
    assert subprocess.run([sys.executable, "-c", code, str(out)]).returncode == -signal.SIGKILL
    assert len(list(tmp_path.glob(".R.partial-*"))) == 1
    kept = {".R.partial-live": f"{socket.gethostname()} {os.getpid()}\n", ".R.partial-foreign": "elsewhere 1\n",
            ".R.partial-unowned": None}
    for name, owner in kept.items():
        (tmp_path / name).mkdir()
        if owner is not None:
            (tmp_path / name / OWNER_FILE).write_text(owner)
    assert main(run_args(phantom_dir, out, "--fine", "none")) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["R", *kept])
    assert not (out / OWNER_FILE).exists()
    assert OWNER_FILE not in json.loads((out / "summary.json").read_text())["files"]


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="process identities need Linux /proc")
def test_owner_identities_tell_reused_pids_reboots_and_containers_apart(tmp_path):
    """On Linux an owner file also names the writer's boot, pid namespace and start time: a
    folder whose pid now belongs to a later process, or written before this machine booted, is
    removed; one written in another pid namespace (another container) is kept unless untouched for
    over a day (a container since restarted), one from another boot but after this one began
    (another machine with this host name on a shared disk) is kept, and so is a live writer's. The start time is the real one: boot time + ticks is when the process
    was spawned."""
    import socket
    import time

    from LungFERegLib.io import OWNER_FILE, boot_time, process_identity, remove_abandoned_folders

    spawned = time.time()
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        start_ticks = int(process_identity(child.pid).split("/")[2])
        assert abs(boot_time() + start_ticks / os.sysconf("SC_CLK_TCK") - spawned) < 2.0
    finally:
        child.kill()
        child.wait()
    host, pid, ours = socket.gethostname(), os.getpid(), process_identity(os.getpid())
    boot, namespace, start = ours.split("/")
    owners = {"live": f"{host} {pid} {ours}", "reused-pid": f"{host} {pid} {boot}/{namespace}/{int(start) + 1}",
              "before-reboot": f"{host} {pid} another-boot/{namespace}/{start}",
              "other-machine": f"{host} {pid} another-boot/{namespace}/{start}",
              "other-container": f"{host} 4194000 {boot}/4026530000/{start}",
              "restarted-container": f"{host} 4194000 {boot}/4026530000/{start}",
              "dead-old-format": f"{host} 4194000"}
    for name, owner in owners.items():
        (tmp_path / f".R.partial-{name}").mkdir()
        (tmp_path / f".R.partial-{name}" / OWNER_FILE).write_text(owner + "\n")
    (tmp_path / ".R.partial-restarted-container" / "mesh_ee.vtu").write_text("half-written")

    def age(name, seconds_ago):  # every entry of the folder, so its newest mtime
        folder = tmp_path / f".R.partial-{name}"
        for entry in (*folder.iterdir(), folder):
            os.utime(entry, (time.time() - seconds_ago, time.time() - seconds_ago))

    age("before-reboot", time.time() - boot_time() + 60.0)
    age("restarted-container", 1.5 * 24 * 3600)  # a day and a half untouched
    removed = remove_abandoned_folders(tmp_path / "R")
    assert sorted(p.name for p in removed) == [".R.partial-before-reboot", ".R.partial-dead-old-format",
                                               ".R.partial-restarted-container", ".R.partial-reused-pid"]
    assert sorted(p.name for p in tmp_path.iterdir()) == [".R.partial-live", ".R.partial-other-container",
                                                           ".R.partial-other-machine"]


def test_a_running_case_keeps_its_owner_file_fresh(phantom_dir, tmp_path, monkeypatch):
    """run_case touches its temporary folder's owner file from the progress callback (every
    OWNER_HEARTBEAT_S), so another container never takes a long run's folder for abandoned."""
    import time

    from LungFERegLib import io
    from LungFERegLib.pipeline import RegistrationOptions
    from LungFERegLib.runner import CaseInputs, run_case

    beat = io.owner_heartbeat(tmp_path, interval_s=3600.0)
    (tmp_path / io.OWNER_FILE).write_text("x")
    os.utime(tmp_path / io.OWNER_FILE, (1.0e9, 1.0e9))
    beat()
    assert (tmp_path / io.OWNER_FILE).stat().st_mtime == 1.0e9  # not due yet
    monkeypatch.setattr(io, "OWNER_HEARTBEAT_S", 0.0)
    out, ages = tmp_path / "R", []

    def watch(fraction, message):
        if message.startswith("coarse fit"):  # long after the folder was made
            owner = next(tmp_path.glob(".R.partial-*")) / io.OWNER_FILE
            ages.append(time.time() - owner.stat().st_mtime)
            os.utime(owner, (1.0e9, 1.0e9))  # looks ancient until the next beat

    run_case(CaseInputs(phantom_dir / "ee_mask.nii.gz", phantom_dir / "ei_mask.nii.gz",
                        fixed=phantom_dir / "fixed_mask.nii.gz"), out,
             RegistrationOptions(mesh_size_mm=float(MESH_SIZE), fine="none"), progress=watch)
    assert len(ages) > 1 and max(ages[1:]) < 60.0 and (out / "summary.json").exists()


def test_a_failed_final_rename_puts_the_earlier_results_back(tmp_path, monkeypatch):
    """commit_output_folder moves an existing --out aside before moving the new folder in; when
    that second rename fails the earlier results go back in place, and nothing is marked for
    removal."""
    from LungFERegLib.io import OWNER_FILE, commit_output_folder, prepare_output_folder

    out = tmp_path / "R"
    out.mkdir()
    (out / "summary.json").write_text("earlier results")
    tmp = prepare_output_folder(out, True, [])
    (tmp / "summary.json").write_text("new results")
    real_rename = Path.rename

    def failing(self, target):
        if Path(self) == tmp:
            raise OSError(16, "Device or resource busy (simulated)")
        return real_rename(self, target)

    monkeypatch.setattr(Path, "rename", failing)
    with pytest.raises(OSError, match="simulated"):
        commit_output_folder(tmp, out)
    monkeypatch.setattr(Path, "rename", real_rename)
    assert (out / "summary.json").read_text() == "earlier results" and not (out / OWNER_FILE).exists()
    assert not list(tmp_path.glob(".R.old-*"))
    commit_output_folder(tmp, out)
    assert (out / "summary.json").read_text() == "new results" and not (out / OWNER_FILE).exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["R"]


@pytest.mark.parametrize("module, function, failing", [("outputs", "write_image", "strain_xy.nii.gz"),
                                                       ("mesh_io", "write_vtu", "mesh_ei_predicted.vtu")])
def test_a_failed_write_leaves_no_folder_and_exits_1(phantom_dir, tmp_path, monkeypatch, capsys, module, function,
                                                     failing):
    """The volumes and the meshes are written by a pool of threads while the report is drawn: an
    error in one of them still reaches the caller, after the others, and the partial folder is
    removed."""
    from LungFERegLib import mesh_io, outputs

    owner = {"outputs": outputs, "mesh_io": mesh_io}[module]
    real = getattr(owner, function)

    def full_disk(path, *args, **kwargs):
        if Path(path).name == failing:
            raise OSError(28, "No space left on device (simulated)")
        return real(path, *args, **kwargs)

    monkeypatch.setattr(owner, function, full_disk)
    out = tmp_path / "R"
    assert main(run_args(phantom_dir, out, "--fine", "none")) == 1
    message = capsys.readouterr().err
    assert "No space left on device (simulated)" in message and "--verbose" in message
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(OSError, match="simulated"):
        main(["--verbose", *run_args(phantom_dir, out, "--fine", "none")])
    assert list(tmp_path.iterdir()) == []


def test_cancel_during_a_run_leaves_no_folder(phantom_dir, tmp_path):
    from LungFERegLib.pipeline import Cancelled, RegistrationOptions
    from LungFERegLib.runner import CaseInputs, run_case

    def cancel(fraction: float, message: str) -> None:
        if message.startswith("resampling"):
            raise Cancelled("user cancelled")

    out = tmp_path / "R"
    with pytest.raises(Cancelled):
        run_case(CaseInputs(phantom_dir / "ee_mask.nii.gz", phantom_dir / "ei_mask.nii.gz", ct=phantom_dir / "ee_ct.nii.gz",
                            fixed=phantom_dir / "fixed_mask.nii.gz"), out,
                 RegistrationOptions(mesh_size_mm=float(MESH_SIZE), fine="none"), progress=cancel)
    assert list(tmp_path.iterdir()) == []


@pytest.fixture(scope="module")
def bad_inputs(phantom_dir, tmp_path_factory) -> dict[str, Path]:
    """Bad variants of the phantom's files (on the phantom's grid unless stated)."""
    folder = tmp_path_factory.mktemp("bad")
    ee, geometry = io.read_mask(phantom_dir / "ee_mask.nii.gz")
    io.write_image(folder / "empty_ei.nii.gz", np.zeros(geometry.array_shape, np.uint8), geometry)
    (folder / "garbage.nii.gz").write_bytes(b"this is not a NIfTI image\n" * 20)
    (folder / "mask.txt").write_text("0 1 0\n")
    fixed, _ = io.read_mask(phantom_dir / "fixed_mask.nii.gz")
    x = geometry.voxel_centres_lps()[..., 0]
    io.write_image(folder / "fixed_right_only.nii.gz", (fixed & (x < 0)).astype(np.uint8), geometry)
    far = ImageGeometry(geometry.size, geometry.spacing, tuple(np.asarray(geometry.origin) + 500.0),
                        geometry.direction)
    io.write_image(folder / "far_ct.nii.gz", np.zeros(far.array_shape, np.float32), far)
    ei, _ = io.read_mask(phantom_dir / "ei_mask.nii.gz")
    io.write_image(folder / "far_ei.nii.gz", ei.astype(np.uint8), far)  # a wrong origin: 500 mm off in x, y, z
    io.write_image(folder / "probability_ei.nii.gz", 0.9 * ei.astype(np.float32), geometry)
    return {"empty_ei": folder / "empty_ei.nii.gz", "garbage": folder / "garbage.nii.gz",
            "text": folder / "mask.txt", "fixed_right_only": folder / "fixed_right_only.nii.gz",
            "far_ct": folder / "far_ct.nii.gz", "far_ei": folder / "far_ei.nii.gz",
            "probability_ei": folder / "probability_ei.nii.gz"}


def _case_args(case: str, phantom: Path, out: Path, bad: dict[str, Path]) -> tuple[list[str], str]:
    """(argv, regex the error line must match) of one bad-input case."""
    if case == "nu_half":
        return run_args(phantom, out, "--nu", "0.5"), r"nu = 0\.5.*< 0\.5"
    if case == "nu_above":
        return run_args(phantom, out, "--nu", "0.7"), r"nu = 0\.7"
    if case == "empty_ei":
        return run_args(phantom, out, ei=bad["empty_ei"]), r"empty_ei\.nii\.gz: mask is empty"
    if case == "not_an_image":
        return run_args(phantom, out, ei=bad["garbage"]), r"garbage\.nii\.gz: cannot be read as an image"
    if case == "not_an_image_suffix":
        return run_args(phantom, out, ei=bad["text"]), r"mask\.txt: not a supported image file"
    if case == "missing_file":
        return run_args(phantom, out, ei=phantom / "no_such_mask.nii.gz"), r"no_such_mask\.nii\.gz: file not found"
    if case == "unknown_label":
        return run_args(phantom, out, "--ei-label", "7"), r"ei_mask\.nii\.gz: mask is empty \(no voxels with label 7\)"
    if case == "fixed_one_lung":
        args = run_args(phantom, out)
        args[args.index("--fixed") + 1] = str(bad["fixed_right_only"])
        return args, r"fixed-region mask does not touch lung component"
    if case == "mesh_size_negative":
        return run_args(phantom, out, "--mesh-size", "-1"), r"mesh size must be positive"
    if case == "ct_not_an_image":
        args = run_args(phantom, out)
        args[args.index("--ct") + 1] = str(bad["garbage"])
        return args, r"garbage\.nii\.gz: cannot be read as an image"
    if case == "ct_far_from_the_lung":
        args = run_args(phantom, out, "--fine", "none")
        args[args.index("--ct") + 1] = str(bad["far_ct"])
        return args, r"reference grid \(--ct\) holds only 0 % of the EE lung"
    if case == "ei_in_another_frame":
        return run_args(phantom, out, ei=bad["far_ei"]), (r"EE and EI masks are not in one patient frame: only 0 % "
                                                          r"of the EE lung .*\(\+\d{3}, \+\d{3}, \+\d{3}\) mm LPS")
    if case == "ct_given_as_mask":
        return run_args(phantom, out, ei=phantom / "ei_ct.nii.gz"), r"ei_ct\.nii\.gz: holds negative values .*--ct"
    if case == "probability_map_as_mask":
        return run_args(phantom, out, ei=bad["probability_ei"]), r"probability_ei\.nii\.gz: holds non-integer values"
    if case == "image_fine_without_ei_ct":
        return run_args(phantom, out, "--fine", "image"), r"--fine image needs .*--ct-ei"
    if case == "out_is_the_input_folder":
        return run_args(phantom, phantom, "--overwrite"), r"output folder contains the input"
    raise AssertionError(case)


@pytest.mark.parametrize("case", ["nu_half", "nu_above", "empty_ei", "not_an_image", "not_an_image_suffix",
                                  "missing_file", "unknown_label", "fixed_one_lung", "mesh_size_negative",
                                  "ct_not_an_image", "ct_far_from_the_lung", "ei_in_another_frame",
                                  "ct_given_as_mask", "probability_map_as_mask",
                                  "out_is_the_input_folder", "image_fine_without_ei_ct"])
def test_bad_input_exits_2_with_one_line_and_leaves_nothing(case, phantom_dir, bad_inputs, tmp_path, capsys):
    parent = tmp_path / "runs"
    parent.mkdir()
    out = parent / "R"
    argv, pattern = _case_args(case, phantom_dir, out, bad_inputs)
    before = folder_hashes(phantom_dir)
    assert main(argv) == 2
    line = _only_line(capsys.readouterr().err)
    assert line.startswith("lungfereg run: error:")
    assert re.search(pattern, line), line
    if case != "out_is_the_input_folder":
        assert not out.exists()
    assert list(parent.iterdir()) == []  # no temporary folder left either
    assert folder_hashes(phantom_dir) == before
    assert not any(p.name.startswith(".") for p in phantom_dir.parent.iterdir())


# --------------------------------------------------------------------------- 3. EI mask on another grid

@pytest.fixture(scope="module")
def other_grid_run(phantom_dir, tmp_path_factory) -> tuple[Path, Path]:
    """The same physical phantom (same seed) on a different grid provides the EI mask and the fixed
    mask. The EI file is a label image: lung = 2, plus an unrelated structure = 1 (a block in a
    corner of the grid) that ``--ei-label 2`` must leave out."""
    base = tmp_path_factory.mktemp("other")
    other = base / "phantom_other"
    assert main(["phantom", str(other), *OTHER_GRID]) == 0
    ei, geometry = io.read_mask(other / "ei_mask.nii.gz")
    labels = 2 * ei.astype(np.uint8)
    labels[:8, :8, :8] = 1
    io.write_image(other / "ei_labels.nii.gz", labels, geometry)
    out = base / "R"
    args = run_args(phantom_dir, out, "--ei-label", "2", ei=other / "ei_labels.nii.gz")
    args[args.index("--fixed") + 1] = str(other / "fixed_mask.nii.gz")
    assert main(args) == 0
    return other, out


def test_ei_mask_on_a_different_grid_works(other_grid_run, phantom_dir, summary):
    other, out = other_grid_run
    ee_grid = io.geometry_of_file(phantom_dir / "ei_mask.nii.gz")
    ei_grid = io.geometry_of_file(other / "ei_mask.nii.gz")
    assert not np.allclose(ee_grid.spacing, ei_grid.spacing)
    assert not np.allclose(ee_grid.origin, ei_grid.origin, atol=0.1)
    assert not np.allclose(ee_grid.direction, ei_grid.direction, atol=0.01)
    other_summary = json.loads((out / "summary.json").read_text())
    assert other_summary["masks"]["ei_components"] == 2  # the label-1 block is not part of the lung
    assert other_summary["regions"]["fixed_source"] == "mask" and other_summary["regions"]["fixed"] > 0
    # outputs stay on the --ct grid
    assert _same_grid(sitk.ReadImage(str(out / "displacement.nii.gz")),
                      sitk.ReadImage(str(phantom_dir / "ee_ct.nii.gz")))
    assert other_summary["mesh"]["tets"] == summary["mesh"]["tets"]  # same EE mask, same mesh
    a, b = summary["surface_error"], other_summary["surface_error"]
    # measured: mean 0.253 vs 0.255 mm, HD95 0.84 vs 0.93 mm, mean eps_zz 0.1539 vs 0.1543
    assert abs(a["mean_mm"] - b["mean_mm"]) <= 0.05, (a, b)
    assert abs(a["hd95_mm"] - b["hd95_mm"]) <= 0.25, (a, b)
    assert b["hd95_mm"] <= 1.2
    assert abs(summary["strain"]["zz"]["mean"] - other_summary["strain"]["zz"]["mean"]) <= 0.01
    assert abs(summary["strain"]["J"]["mean"] - other_summary["strain"]["J"]["mean"]) <= 0.02


# ----------------------------------------------------------- 3b. the two CTs on different grids

THICK_SLICE_GRID = ["--direction", "ras", "--spacing", "0.6", "0.6", "1.5"]


def _displacement_error_mm(out: Path, phantom: Path) -> float:
    """RMS of the run's displacement against the phantom's truth over the EE lung voxels (mm)."""
    u, _ = io.read_image(out / "displacement.nii.gz")
    truth, _ = io.read_image(phantom / "truth_displacement.nii.gz")
    lung, _ = io.read_mask(phantom / "ee_mask.nii.gz")
    return float(np.sqrt(np.mean(np.sum((u[lung] - truth[lung]) ** 2, axis=-1))))


def test_image_step_with_the_ei_ct_on_another_grid_and_slice_thickness(phantom_dir, tmp_path):
    """A clinical pair is rarely on one grid: the EI scan here is the same phantom on a RAS grid of
    1.5 mm slices (the EE scan: oblique, 0.6-0.8 mm). The image step reads each CT on its own grid;
    its displacement error against the truth stays close to that of the pair on one grid (measured
    0.222 and 0.242 mm), and the outputs stay on the --ct grid."""
    other = tmp_path / "thick"
    assert main(["phantom", str(other), *THICK_SLICE_GRID]) == 0
    same, apart = tmp_path / "same", tmp_path / "apart"
    assert main(run_args(phantom_dir, same, "--ct-ei", str(phantom_dir / "ei_ct.nii.gz"))) == 0
    assert main(run_args(phantom_dir, apart, "--ct-ei", str(other / "ei_ct.nii.gz"), ei=other / "ei_mask.nii.gz")) == 0
    ee_grid, ei_grid = (io.geometry_of_file(f / "ei_ct.nii.gz") for f in (phantom_dir, other))
    assert not ee_grid.same_grid(ei_grid) and max(ei_grid.spacing) == pytest.approx(1.5)
    assert json.loads((apart / "summary.json").read_text())["options"]["fine"] == "image"
    assert _same_grid(sitk.ReadImage(str(apart / "displacement.nii.gz")), sitk.ReadImage(str(phantom_dir / "ee_ct.nii.gz")))
    same_error, apart_error = _displacement_error_mm(same, phantom_dir), _displacement_error_mm(apart, phantom_dir)
    assert same_error < 0.5 and apart_error < 1.5 * same_error + 0.05, (same_error, apart_error)


# --------------------------------------------------------------------------- 9. demo

def test_demo_refuses_a_folder_that_is_not_a_demo_folder(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("mine")
    assert main(["demo", "--out", str(tmp_path), "--mesh-size", "2.5", "--quiet"]) == 2
    assert "not a demo folder" in _only_line(capsys.readouterr().err)
    assert [p.name for p in tmp_path.iterdir()] == ["notes.txt"]


def test_demo_writes_report_and_accuracy(tmp_path, capsys):
    out = tmp_path / "D"
    assert main(["demo", "--out", str(out), "--mesh-size", "2.5", "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "recovered vs true strain" in printed
    results = out / "results"
    report = results / "report.png"
    assert report.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and report.stat().st_size > 20_000
    accuracy = json.loads((results / "accuracy_vs_truth.json").read_text())
    assert accuracy["strain"]["zz"]["pearson_r"] > 0
    assert accuracy["strain"]["J"]["true_mean"] > 1.2  # the phantom's 34-41 % volume gain
    assert np.isfinite(accuracy["displacement"]["rms_mm"])
    if CHECKER.exists():
        proc = subprocess.run([sys.executable, str(CHECKER), str(results), str(out / "phantom" / "ee_ct.nii.gz")],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stdout + proc.stderr


def test_batch_and_the_run_layer_do_not_import_the_command_line():
    """The application layer is a stack: cli on top of batch, runner and arguments, none of which
    imports cli (the old cli <-> batch cycle)."""
    code = ("import sys; import LungFERegLib.batch, LungFERegLib.runner, LungFERegLib.arguments, LungFERegLib.compare; "
            "print([m for m in sys.modules if m == 'LungFERegLib.cli'])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_the_old_run_case_forwards_its_files_as_case_inputs(tmp_path, monkeypatch):
    from LungFERegLib import cli, runner

    calls = []
    monkeypatch.setattr(runner, "run_case", lambda *args, **kwargs: calls.append((args, kwargs)) or "result")
    with pytest.warns(DeprecationWarning, match="moved to LungFERegLib.runner.run_case"):
        assert cli.run_case(Path("ee"), Path("ei"), tmp_path, "options", ct=Path("ct"), fixed=Path("f"),
                            ee_label=2, overwrite=True, stiffness_map=Path("s")) == "result"
    (inputs, out, options), kwargs = calls[0]
    assert inputs == runner.CaseInputs(Path("ee"), Path("ei"), ct=Path("ct"), fixed=Path("f"), ee_label=2,
                                       stiffness_map=Path("s"))
    assert out == tmp_path and options == "options" and kwargs["overwrite"] is True
