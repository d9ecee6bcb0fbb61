"""Template region masks on both templates (HIFI3D with 85 keypoints, menpo3d with 68)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from realy_build.core.errors import InputError
from realy_build.core.geometry import PointQuery, connected_components, vertex_adjacency
from realy_build.core.layout import CAVITIES, REGIONS
from realy_build.data import load_template
from realy_build.template_masks import (
    TemplateMasks,
    generate_template_masks,
    load_template_masks,
    plot_template_masks,
    save_template_masks,
)

ANCHORS = Path(__file__).resolve().parents[2] / "shared" / "anchors"

# keypoints whose nearest vertex must be an interior vertex of each region (iBUG indices; 68+ are
# REALY's extras, checked on templates that have them). The cheek no longer holds the mouth or eyes.
MUST_CONTAIN = {
    "nose": [*range(27, 36), 70, 71],
    "mouth": range(48, 60),
    "forehead": [*range(17, 27), *range(36, 48)],
    "cheek": [7, 8, 9, 76, 77],
}


def _template(name):
    if name == "hifi3d":
        d = ANCHORS / "realy_data"
        if not (d / "HIFI3D.obj").is_file():
            pytest.skip("shared anchors (realy_data) not available")
        return load_template("hifi3d", realy_data=d)
    d = ANCHORS / "menpo3d_data"
    if not (d / "template.ply").is_file():
        pytest.skip("shared anchors (menpo3d_data) not available")
    import os
    old = os.environ.get("REALY_MENPO3D_DATA")
    os.environ["REALY_MENPO3D_DATA"] = str(d)
    try:
        return load_template("menpo3d")
    finally:
        if old is None:
            del os.environ["REALY_MENPO3D_DATA"]
        else:
            os.environ["REALY_MENPO3D_DATA"] = old


_CACHE: dict = {}


def _components(vertex_mask: np.ndarray, faces: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Faces fully inside ``vertex_mask`` and a component label per vertex (-1 outside)."""
    fmask = vertex_mask[faces].all(axis=1)
    f = faces[fmask]
    labels = np.full(n, -1, dtype=np.int64)
    if f.size == 0:
        return fmask, labels
    _, lab = connected_components(f, n)
    used = np.unique(f)
    labels[used] = lab[used]
    return fmask, labels



@pytest.fixture(params=["hifi3d", "menpo3d"])
def built(request):
    if request.param not in _CACHE:
        t = _template(request.param)
        _CACHE[request.param] = (t, generate_template_masks(t.mesh, t.keypoints))
    return _CACHE[request.param]


def test_regions_present_and_connected(built):
    t, masks = built
    assert set(masks.regions) == set(REGIONS) and set(masks.cavities) == set(CAVITIES)
    n = t.mesh.n_vertices
    for name in REGIONS:
        idx = masks.regions[name]
        assert idx.size > 0.01 * n, name
        assert np.all(np.diff(idx) > 0), f"{name} not sorted/unique"
        _, labels = _components(masks.vertex_mask(name), t.mesh.faces, n)
        assert len(np.unique(labels[labels >= 0])) == 1, f"{name} is not one piece"
        assert (labels[idx] >= 0).all(), f"{name} has vertices outside its faces"
        assert masks.region_faces(name).sum() > idx.size  # a surface, not a strip
    # relative sizes: cheek and forehead are the large regions; nose and mouth are the small ones
    sizes = {k: len(v) for k, v in masks.regions.items()}
    assert min(sizes["cheek"], sizes["forehead"]) > max(sizes["nose"], sizes["mouth"])


def test_overlaps(built):
    """REALY's regions only slightly overlap: thin shared bands where they touch, nothing elsewhere."""
    _, masks = built
    r = {k: set(v.tolist()) for k, v in masks.regions.items()}
    # touching pairs share a band (at least one vertex ring) ...
    for a, b in (("cheek", "mouth"), ("cheek", "nose"), ("cheek", "forehead"), ("nose", "forehead")):
        assert len(r[a] & r[b]) >= 20, (a, b)
    # ... and only a band: the cheek no longer contains the mouth, nor a wide strip under the eyes
    assert len(r["cheek"] & r["mouth"]) < 0.25 * len(r["mouth"])
    assert len(r["forehead"] & r["cheek"]) < 0.05 * len(r["cheek"])
    assert len(r["nose"] & r["forehead"]) < 0.15 * len(r["nose"])  # at the bridge only
    assert len(r["nose"] & r["cheek"]) < 0.15 * len(r["nose"])  # beside the nose only
    # regions that do not touch do not overlap (a strip of cheek lies between the nose and the mouth)
    assert len(r["nose"] & r["mouth"]) == 0 and len(r["forehead"] & r["mouth"]) == 0


@pytest.mark.parametrize("pair", [("cheek", "mouth"), ("cheek", "nose"), ("cheek", "forehead"), ("nose", "forehead")])
def test_overlap_bands_are_thin(built, pair):
    """Every shared vertex lies next to both regions' own parts: a 2-3 mm band, not a shared area."""
    t, masks = built
    from scipy.spatial import cKDTree

    from realy_build.core.face import face_frame

    scale = face_frame(t.keypoints).scale  # outer eye-corner distance, about 90 mm
    a, b = masks.vertex_mask(pair[0]), masks.vertex_mask(pair[1])
    shared = t.mesh.vertices[a & b]
    for own in (a & ~b, b & ~a):
        dist, _ = cKDTree(t.mesh.vertices[own]).query(shared)
        assert dist.max() < 0.065 * scale, pair  # < ~6 mm (HIFI3D's edges are up to ~2.7 mm there)
        assert np.median(dist) < 0.035 * scale, pair  # typically one or two vertex rings


def test_cheek_is_an_annulus_around_the_mouth(built):
    """The cheek surrounds the mouth (chin below, the strip under the nose above) in one piece."""
    t, masks = built
    from realy_build.core.face import face_frame

    fr = face_frame(t.keypoints)
    vc = fr.to_canonical(t.mesh.vertices)
    kc = fr.to_canonical(t.keypoints)
    cheek, mouth = masks.vertex_mask("cheek"), masks.vertex_mask("mouth")
    # the mouth's middle (between the lip corners, inside the outer lip contour) is not cheek
    lips = kc[48:60]
    mid = (np.abs(vc[:, 0]) < 0.5 * np.abs(kc[54, 0] - kc[48, 0]) * 0.8) & \
          (vc[:, 1] < lips[:, 1].max()) & (vc[:, 1] > lips[:, 1].min()) & mouth
    assert mid.sum() > 50 and not (cheek & mid).any()
    # cheek above (between nose and upper lip), below (chin) and on both sides of the mouth
    centre = (np.abs(vc[:, 0]) < 0.05)
    assert (cheek & centre & (vc[:, 1] > kc[51, 1]) & (vc[:, 1] < kc[33, 1])).any()
    assert (cheek & centre & (vc[:, 1] < kc[57, 1])).any()
    assert (cheek & (vc[:, 0] < kc[48, 0] - 0.1)).any() and (cheek & (vc[:, 0] > kc[54, 0] + 0.1)).any()


def test_cavities_disjoint_from_regions(built):
    t, masks = built
    assert masks.cavities["eyeballs"].size > 0  # both templates model the eye opening
    for cav in masks.cavities.values():
        for reg in masks.regions.values():
            assert np.intersect1d(cav, reg).size == 0
        assert cav.size == 0 or cav.max() < t.mesh.n_vertices


def test_keypoints_interior(built):
    t, masks = built
    near, _ = PointQuery(t.mesh.vertices).nearest(t.keypoints)
    adj = vertex_adjacency(t.mesh.faces, t.mesh.n_vertices)
    for name, kps in MUST_CONTAIN.items():
        inside = masks.vertex_mask(name)
        for k in kps:
            if k >= len(t.keypoints):
                continue
            v = near[k]
            assert inside[v], f"{name}: keypoint {k} outside"
            assert inside[adj[v].indices].all(), f"{name}: keypoint {k} on the region boundary"


def test_region_geometry_in_face_frame(built):
    """Nose between the eyes and mouth, forehead above the cheek, all on the front of the face."""
    t, masks = built
    from realy_build.core.face import face_frame

    fr = face_frame(t.keypoints)
    vc = fr.to_canonical(t.mesh.vertices)
    kc = fr.to_canonical(t.keypoints)
    cy = {k: vc[v, 1].mean() for k, v in masks.regions.items()}
    assert cy["forehead"] > cy["nose"] > cy["mouth"] and cy["forehead"] > cy["cheek"]
    assert abs(vc[masks.regions["nose"], 0].mean()) < 0.05  # centred
    for name in REGIONS:
        assert np.percentile(vc[masks.regions[name], 2], 5) > kc[:17, 2].min() - 0.2  # no back of the head


def test_save_load_roundtrip(built, tmp_path):
    t, masks = built
    meta_path = save_template_masks(masks, tmp_path / "m")
    meta = json.loads(meta_path.read_text())
    assert meta["format"] == "realy-suite template masks v1" and meta["index_base"] == 0
    assert meta["n_vertices"] == t.mesh.n_vertices
    assert set(meta["regions"]) == set(REGIONS) and set(meta["cavities"]) == set(CAVITIES)
    first = (tmp_path / "m" / "nose.txt").read_text().splitlines()[0]
    assert int(first) == masks.regions["nose"][0]
    back = load_template_masks(tmp_path / "m", n_vertices=t.mesh.n_vertices, faces=t.mesh.faces)
    for kind in ("regions", "cavities"):
        a, b = getattr(masks, kind), getattr(back, kind)
        assert set(a) == set(b)
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])
    np.testing.assert_array_equal(back.region_faces("cheek"), masks.region_faces("cheek"))


def test_load_errors(tmp_path):
    masks = TemplateMasks({k: np.array([0, 1, 2]) for k in REGIONS},
                          {k: np.array([], dtype=np.int64) for k in CAVITIES}, n_vertices=10)
    d = tmp_path / "m"
    save_template_masks(masks, d)
    assert load_template_masks(d, n_vertices=10).cavities["nostrils"].size == 0
    with pytest.raises(InputError, match="10 vertices"):
        load_template_masks(d, n_vertices=11)
    (d / "mouth.txt").write_text("0\n1\n99\n")
    with pytest.raises(InputError, match="out of range") as exc:
        load_template_masks(d, n_vertices=10)
    assert "mouth.txt" in str(exc.value)
    (d / "mouth.txt").write_text("0\nabc\n")
    with pytest.raises(InputError, match="line 2"):
        load_template_masks(d)
    (d / "mouth.txt").unlink()
    with pytest.raises(InputError, match="not found"):
        load_template_masks(d)
    with pytest.raises(InputError, match="masks.json"):
        load_template_masks(tmp_path / "empty")
    (d / "masks.json").write_text('{"format": "other"}')
    with pytest.raises(InputError, match="unknown format"):
        load_template_masks(d)


def test_plot(built, tmp_path):
    t, masks = built
    png = plot_template_masks(t.mesh, masks, tmp_path / "masks.png", keypoints=t.keypoints)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000


def test_works_with_68_keypoints_on_hifi3d():
    t = _template("hifi3d")
    masks = generate_template_masks(t.mesh, t.keypoints[:68])
    full = _CACHE.get("hifi3d", (None, generate_template_masks(t.mesh, t.keypoints)))[1]
    for name in REGIONS:
        a, b = set(masks.regions[name].tolist()), set(full.regions[name].tolist())
        assert len(a & b) / len(a | b) > 0.8, name  # the extras refine, they do not define, the regions


def test_mirrored_keypoints_rejected():
    t = _template("hifi3d")
    kp = t.keypoints.copy()
    kp[:, 2] *= -1  # nose pointing backwards
    with pytest.raises(InputError, match="iBUG"):
        generate_template_masks(t.mesh, kp)
