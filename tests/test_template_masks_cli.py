"""``realy-build template-masks``: a template's automatic region masks as a folder (what the add-on's
"Automatic Masks" runs), the same masks synth, wrap and masks generate for that template."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from realy_build.cli import TEMPLATE_MASKS_OWNER, main
from realy_build.core.fileio import OUTPUT_MARKER
from realy_build.core.keypoints import format_points, read_keypoint_definition
from realy_build.core.layout import CAVITIES, REGIONS
from realy_build.core.obj import read_obj
from realy_build.template_masks import generate_template_masks, load_template_masks

ANCHORS = Path(__file__).resolve().parents[2] / "shared" / "anchors"
REALY_DATA = ANCHORS / "realy_data"
MESH, KEYPOINTS = REALY_DATA / "HIFI3D.obj", REALY_DATA / "HIFI3D.txt"

pytestmark = pytest.mark.skipif(not MESH.is_file(), reason=f"reference data not found at {REALY_DATA}")


@pytest.fixture(scope="module")
def hifi3d():
    """HIFI3D, its 85 keypoints and its masks generated in this process."""
    mesh = read_obj(MESH)
    points = read_keypoint_definition(KEYPOINTS, mesh.faces).evaluate(mesh.vertices, mesh.faces)
    return mesh, points, generate_template_masks(mesh, points)


def _same(a, b) -> None:
    assert set(a.regions) == set(REGIONS) == set(b.regions)
    assert set(a.cavities) == set(CAVITIES) == set(b.cavities)
    for name in REGIONS:
        np.testing.assert_array_equal(a.regions[name], b.regions[name])
    for name in CAVITIES:
        np.testing.assert_array_equal(a.cavities[name], b.cavities[name])


def _run(capsys, *argv) -> tuple[int, str, str]:
    code = main(["template-masks", *map(str, argv)])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def test_written_masks_equal_generated_ones_and_a_rerun_replaces_them(hifi3d, tmp_path, capsys):
    mesh, points, expected = hifi3d
    out = tmp_path / "masks"
    code, stdout, stderr = _run(capsys, "--mesh", MESH, "--keypoints", KEYPOINTS, "--out", out,
                                "--plot", out / "masks.png")
    assert code == 0, stderr
    assert stderr == ""
    loaded = load_template_masks(out, n_vertices=mesh.n_vertices, faces=mesh.faces)
    _same(loaded, expected)
    sizes = {r: len(v) for r, v in expected.regions.items()}
    assert all(500 < n < 5000 for n in sizes.values()), sizes  # HIFI3D: nose 1664 ... forehead 3109
    assert f"nose {sizes['nose']}, mouth {sizes['mouth']}" in stdout and str(out) in stdout
    assert (out / OUTPUT_MARKER).read_text().strip() == TEMPLATE_MASKS_OWNER
    assert (out / "masks.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["masks"]  # no staging left beside it

    # the same keypoints as 'x y z' rows (what the add-on writes): projected onto the surface, the
    # same masks; the folder (this command's own) is replaced as a whole, the old figure with it
    xyz = tmp_path / "keypoints.txt"
    xyz.write_text(format_points(points))
    code, stdout, stderr = _run(capsys, "--mesh", MESH, "--keypoints", xyz, "--out", out)
    assert code == 0, stderr
    _same(load_template_masks(out, n_vertices=mesh.n_vertices), expected)
    assert not (out / "masks.png").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keypoints.txt", "masks"]


@pytest.mark.parametrize("count", [70, 20])
def test_a_wrong_keypoint_count_is_one_line_and_nothing_is_written(hifi3d, tmp_path, capsys, count):
    mesh, points, _ = hifi3d
    kp = tmp_path / "kp.txt"
    kp.write_text(format_points(np.vstack([points, points])[:count]))
    out = tmp_path / "masks"
    code, stdout, stderr = _run(capsys, "--mesh", MESH, "--keypoints", kp, "--out", out, "--plot",
                                tmp_path / "fig.png")
    assert code == 2
    assert stdout == ""
    assert stderr.count("\n") == 1 and stderr.startswith("realy-build template-masks: error: ")
    assert str(kp) in stderr and str(count) in stderr and "Traceback" not in stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kp.txt"]


def test_a_folder_it_did_not_write_is_left_alone(tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    code, stdout, stderr = _run(capsys, "--mesh", MESH, "--keypoints", KEYPOINTS, "--out", out)
    assert code == 2 and stdout == ""
    assert stderr.count("\n") == 1 and "not an output of realy-build template-masks" in stderr
    assert os.listdir(out) == ["notes.txt"] and (out / "notes.txt").read_text() == "keep me"
    # an output holding an input, and a figure that is not a PNG, are refused before any work
    code, _, stderr = _run(capsys, "--mesh", MESH, "--keypoints", KEYPOINTS, "--out", REALY_DATA)
    assert code == 2 and ("--out is the input" in stderr or "--out contains the input" in stderr)
    code, _, stderr = _run(capsys, "--mesh", MESH, "--keypoints", KEYPOINTS, "--out", tmp_path / "m",
                           "--plot", tmp_path / "fig.jpg")
    assert code == 2 and "--plot must name a .png file" in stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine"]
