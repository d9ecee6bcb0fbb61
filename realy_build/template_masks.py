"""Region masks on a face template, driven by its keypoints (REALY Sec. 3.2, Fig. 3).

REALY evaluates a reconstruction region by region: nose, mouth, forehead (with brows and eyes)
and cheek (the lower face). The regions are drawn once on the template and carried to every scan
by the template's non-rigid fit, so they are generated here from the template's keypoints alone:

1. a canonical face frame from the keypoints (x along the eye line, y up from mouth to eyes,
   z towards the viewer, lengths in units of the outer eye-corner distance ``36-45``);
2. per region a 2D polygon in that frame built from keypoint contours (data in :data:`REGION_SHAPES`);
3. only the visible front surface counts: vertex normals facing the viewer and depth close to a
   z-buffer of the template, so the back of the head and inner surfaces drop out;
4. the keypoint neighbourhoods REALY aligns each region with (:data:`REGION_KEYPOINTS`) are forced
   in, small holes are filled, cavity areas (eyeballs, nostrils, mouth) are cut out;
5. the regions are only *slightly* overlapping, as in REALY: the polygons are first resolved into
   disjoint cores (priority nose > mouth > forehead > cheek, each region's own keypoints first),
   each core is kept as one connected piece, and then every region reaches a thin band (one vertex
   ring, or ``MaskParams.overlap_grow`` D along the surface if that is more) into the cores it touches,
   so two touching regions share about two vertex rings (2-3 mm). The cheek is an annulus around the
   mouth and the lower nose that shares only that ring with the mouth; nose/forehead (bridge) and
   nose/cheek (beside the nose) share the same kind of band; under the eyes, where the template
   meshes are dense, only the cheek reaches into the forehead (``MaskParams.overlap_one_sided``), a
   single shared vertex ring. Regions that do not touch (nose/mouth: a strip of cheek lies between
   them; forehead/mouth) do not overlap at all.

Works with REALY's 85 keypoints (iBUG-68 order + 17 extras) and with plain iBUG-68 keypoints.
Masks are plain data on disk (one vertex index per line) so the Blender add-on can edit them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components as _cc

from .core import maskfiles
from .core.errors import InputError
from .core.face import LEFT_EYE, RIGHT_EYE, FaceFrame, face_frame
from .core.geometry import PointQuery, boundary_vertices, grow_rings, largest_piece, vertex_adjacency, vertex_normals
from .core.layout import REGIONS
from .core.mesh import Mesh

# the masks folder format lives in core (numpy only, read by the Blender add-on); re-exported here
MASKS_FORMAT, REGION_COLORS, TemplateMasks = maskfiles.MASKS_FORMAT, maskfiles.REGION_COLORS, maskfiles.TemplateMasks
load_template_masks, save_template_masks = maskfiles.load_template_masks, maskfiles.save_template_masks

#: Keypoints (indices into REALY's 85) that REALY's evaluation aligns each region with; their
#: nearest template vertices must lie inside the region. Indices >= the template's count are skipped.
REGION_KEYPOINTS: dict[str, tuple[int, ...]] = {
    "nose": (*range(27, 36), 70, 71),
    "mouth": (*range(48, 61), 64),
    "forehead": (*range(17, 27), *range(36, 48)),
    "cheek": (7, 8, 9, 76, 77),  # chin and REALY's mid-cheek points; the cheek goes around the mouth
}
#: Where polygons overlap, the first region in this order owns the vertices (before the overlap bands).
_PRIORITY = ("nose", "mouth", "forehead", "cheek")

_INNER_LIPS = tuple(range(60, 68))


@dataclass(frozen=True)
class MaskParams:
    """Tunable constants. Lengths are fractions of the outer eye-corner distance D (~90 mm)."""

    front_facing_min_cos: float = 0.05  # normal . view direction above this counts as front-facing
    zbuffer_cell: float = 0.008  # z-buffer pixel size
    visible_depth_tol: float = 0.03  # how far behind the z-buffer a vertex may be and still be "surface"
    # nose: bridge top above 27, half-width at the bridge, side points beside the alae, below 33
    nose_top: float = 0.06
    nose_bridge_half_width: float = 0.09
    nose_ala_out: float = 1.0  # ala side point = 31 + (31 - 33) * this (REALY keypoints 70/71 when present)
    nose_ala_up: float = 0.02
    nose_below: float = 0.035
    # mouth: ellipse around the outer lip contour
    mouth_pad_x: float = 0.10
    mouth_pad_y: float = 0.085
    mouth_top: float = 0.45  # the ellipse stops this fraction of the way from the upper lip (51) up to 33,
    #                          leaving a strip of cheek between the nose and the mouth
    # forehead: brow line raised to the top, lower eyelids lowered to the bottom
    forehead_height: float = 0.55
    forehead_side: float = 0.06
    forehead_below_eyes: float = 0.05
    # cheek: jaw contour pulled in, top edge just above the lower eyelids and eye corners
    cheek_jaw_in: float = 0.02
    cheek_above_eyes: float = 0.02
    # overlaps: each region reaches this far (geodesic, and at least one vertex ring) into the regions
    # it touches, so neighbouring regions share a band of about twice this width
    overlap_grow: float = 0.014
    # (region, into): the region does not reach into the other; their shared band is the other's reach
    # alone. Under the eyes the template meshes are dense (HIFI3D's concentric eyelid rings), so the
    # cheek's reach into the forehead alone is already a 2-3 mm band (from cheek-only to forehead-only)
    overlap_one_sided: tuple[tuple[str, str], ...] = (("forehead", "cheek"),)
    border_smoothing: int = 3  # majority-vote passes that straighten the borders between the regions
    # cavities
    eye_shrink: float = 0.05  # eye contour shrinks towards its centre by this fraction
    eye_front: float = 0.08  # an eyeball may bulge this far in front of the eyelid keypoints
    eye_socket_scale: float = 1.3  # socket walls hide behind the lids up to this scale of the eye contour
    eye_socket_behind: float = 0.06  # ... and lie this far behind the lid keypoints
    cavity_depth: float = 0.35  # how deep behind the contour a cavity reaches
    nostril_up: float = 0.45  # nostril polygon top: 31/35 moved this far towards 30
    nostril_min_down: float = 0.35  # normal . (-up) above this, or facing backwards
    mouth_behind: float = 0.02  # behind the inner-lip depth by more than this -> mouth cavity
    # clean-up
    anchor_rings: int = 1  # keypoint neighbourhood forced into the region (vertex + rings)
    hole_fill_fraction: float = 0.02  # complement pieces smaller than this fraction of the region get filled


# ------------------------------------------------------------------------------------ 2D shapes


def _inside(polygon: np.ndarray, xy: np.ndarray) -> np.ndarray:
    from matplotlib.path import Path as MplPath

    return MplPath(np.asarray(polygon)[:, :2]).contains_points(xy[:, :2])


def _convex_hull(points: np.ndarray) -> np.ndarray:
    from scipy.spatial import ConvexHull

    pts = np.asarray(points)[:, :2]
    return pts[ConvexHull(pts).vertices]


def _scaled(points: np.ndarray, factor: float) -> np.ndarray:
    c = points.mean(0)
    return c + (points - c) * factor


def _polygons(kc: np.ndarray, p: MaskParams) -> dict[str, np.ndarray]:
    """Region outlines in the canonical xy plane, from canonical keypoints ``kc`` (k, 3)."""
    up = np.array([0.0, 1.0])
    k2 = kc[:, :2]
    have_extras = kc.shape[0] >= 85

    # nose: bridge between the eyes down to below the alae (REALY's points 70/71 beside the alae)
    out = np.array([1.0, 0.0])
    ala_r = k2[31] + out * (k2[31, 0] - k2[33, 0]) * p.nose_ala_out + up * p.nose_ala_up
    ala_l = k2[35] + out * (k2[35, 0] - k2[33, 0]) * p.nose_ala_out + up * p.nose_ala_up
    if have_extras:  # REALY's 70/71 beside the alae belong to the nose: keep them inside
        ala_r = np.array([min(ala_r[0], k2[70, 0] - 0.03), ala_r[1]])
        ala_l = np.array([max(ala_l[0], k2[71, 0] + 0.03), ala_l[1]])
    top = k2[27] + up * p.nose_top
    hw = np.array([p.nose_bridge_half_width, 0.0])
    nose = _convex_hull(np.array([
        top - hw, top + hw, k2[27] - hw, k2[27] + hw, ala_r, ala_l,
        k2[31] - up * p.nose_below - hw * 0.5, k2[35] - up * p.nose_below + hw * 0.5,
        k2[33] - up * p.nose_below, k2[32] - up * p.nose_below, k2[34] - up * p.nose_below]))

    # mouth: ellipse around the outer lip contour, cut off below the nose
    lips = k2[48:60]
    centre = 0.5 * (lips.min(0) + lips.max(0))
    half = 0.5 * (lips.max(0) - lips.min(0)) + np.array([p.mouth_pad_x, p.mouth_pad_y])
    t = np.linspace(0, 2 * np.pi, 97)[:-1]
    mouth = centre + np.stack([np.cos(t), np.sin(t)], 1) * half
    mouth[:, 1] = np.minimum(mouth[:, 1], k2[51, 1] + (k2[33, 1] - k2[51, 1]) * p.mouth_top)

    # forehead: from below the lower eyelids up over the brows to the forehead top
    side = np.array([p.forehead_side, 0.0])
    low = up * p.forehead_below_eyes
    brow_top = k2[17:27] + up * p.forehead_height
    brow_top[:, 1] = np.maximum(brow_top[:, 1], k2[17:27, 1].max() + p.forehead_height * 0.85)
    forehead = np.array([
        k2[17] - side, *brow_top, k2[26] + side,
        k2[45] + side - low, k2[46] - low, k2[47] - low, k2[42] - low,
        k2[28],
        k2[39] - low, k2[40] - low, k2[41] - low, k2[36] - side - low])

    # cheek: the lower face inside the jaw line, up to just above the lower eyelids (the forehead owns
    # the vertices the two share, so its lower edge is the border); beside the eyes the top edge runs
    # from the forehead's outer-lower corner to the top of the jaw line, leaving the temples out
    jaw = k2[0:17]
    jaw_in = jaw + (np.array([0.0, k2[8, 1] * 0.4]) - jaw) * p.cheek_jaw_in
    a = up * p.cheek_above_eyes
    cheek = np.array([
        *jaw_in,
        k2[45] + side - low, k2[45] + a, k2[46] + a, k2[47] + a, k2[42] + a * 2,
        # between the eyes the edge dips to mid-nose: the bridge stays out, the nose is cut below
        np.array([k2[42, 0] * 0.4, k2[29, 1]]), np.array([k2[39, 0] * 0.4, k2[29, 1]]),
        k2[39] + a * 2, k2[40] + a, k2[41] + a, k2[36] + a, k2[36] - side - low])
    return {"nose": nose, "mouth": mouth, "forehead": forehead, "cheek": cheek}


# ------------------------------------------------------------------------------ surface tests


def _zbuffer_visible(vc: np.ndarray, faces: np.ndarray, normals_z: np.ndarray, p: MaskParams) -> np.ndarray:
    """Vertices on the front-most surface along canonical z (a splatted z-buffer of the triangles)."""
    cell = p.zbuffer_cell
    tri = vc[faces]  # (m, 3, 3)
    edge = np.linalg.norm(tri[:, [1, 2, 0], :2] - tri[:, :, :2], axis=2).max(1)
    n_sub = int(np.clip(np.ceil(np.percentile(edge, 99) / cell) + 1, 2, 12))
    a, b = np.meshgrid(np.arange(n_sub + 1), np.arange(n_sub + 1), indexing="ij")
    keep = a + b <= n_sub
    w = np.stack([a[keep], b[keep], n_sub - a[keep] - b[keep]], 1) / n_sub  # (s, 3)
    lo = vc[:, :2].min(0) - cell
    shape = np.ceil((vc[:, :2].max(0) - lo) / cell).astype(int) + 2
    zbuf = np.full(shape[0] * shape[1], -np.inf)
    for chunk in np.array_split(np.arange(len(faces)), max(1, len(faces) * len(w) // 2_000_000)):
        pts = np.einsum("sc,mcd->msd", w, tri[chunk]).reshape(-1, 3)
        ij = np.floor((pts[:, :2] - lo) / cell).astype(int)
        np.maximum.at(zbuf, ij[:, 0] * shape[1] + ij[:, 1], pts[:, 2])
    ij = np.floor((vc[:, :2] - lo) / cell).astype(int)
    front = zbuf[ij[:, 0] * shape[1] + ij[:, 1]]
    slope = np.sqrt(np.clip(1 - normals_z ** 2, 0, 1)) / np.clip(np.abs(normals_z), 0.1, 1)
    return vc[:, 2] >= front - (p.visible_depth_tol + 1.5 * cell * slope)


def _largest_piece(vertex_mask: np.ndarray, faces: np.ndarray, n: int) -> np.ndarray:
    """Vertices of the largest face-connected piece of ``vertex_mask`` (by vertex count)."""
    keep = largest_piece(faces, n, vertex_mask[faces].all(axis=1), count="vertices")
    out = np.zeros(n, dtype=bool)
    out[faces[keep].ravel()] = True
    return out


def _fill_holes(region: np.ndarray, forbidden: np.ndarray, adjacency: sp.csr_matrix, on_border: np.ndarray,
                max_size: int) -> np.ndarray:
    """Add small pieces of the complement (not touching the mesh border nor forbidden vertices)."""
    comp = ~region
    idx = np.flatnonzero(comp)
    sub = adjacency[idx][:, idx]
    _, lab = _cc(sub, directed=False)
    sizes = np.bincount(lab)
    bad = np.zeros(sizes.size, dtype=bool)
    bad[np.unique(lab[forbidden[idx] | on_border[idx]])] = True
    fill = (sizes[lab] <= max_size) & ~bad[lab]
    out = region.copy()
    out[idx[fill]] = True
    return out


def _connect_keypoints(region: np.ndarray, seeds: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                       adjacency: sp.csr_matrix, allowed: np.ndarray, rings: int) -> np.ndarray:
    """Join keypoint vertices cut off from ``region`` to it by a shortest surface path (a thin bridge)."""
    from scipy.sparse.csgraph import dijkstra

    stray = [int(v) for v in seeds if not region[v]]
    if not stray or not region.any():
        return region
    a = adjacency.tocoo()
    keep = allowed[a.row] & allowed[a.col]
    length = np.linalg.norm(vertices[a.row[keep]] - vertices[a.col[keep]], axis=1) + 1e-12
    graph = sp.csr_matrix((length, (a.row[keep], a.col[keep])), shape=adjacency.shape)
    _, pred, _ = dijkstra(graph, directed=False, indices=np.flatnonzero(region), min_only=True,
                          return_predecessors=True)
    path = np.zeros_like(region)
    for v in stray:
        while v >= 0 and not region[v] and not path[v]:
            path[v] = True
            v = int(pred[v])
    grown = grow_rings(path, adjacency, rings) & allowed
    return _largest_piece(region | grown, faces, len(vertices))


# --------------------------------------------------------------------------------- generation


def generate_template_masks(mesh: Mesh, keypoints: np.ndarray, params: MaskParams | None = None) -> TemplateMasks:
    """REALY's four regions and the cavity areas on ``mesh`` from its keypoints (k, 3), k = 68 or 85."""
    p = params or MaskParams()
    kp = np.asarray(keypoints, dtype=np.float64)
    frame = face_frame(kp)
    n = mesh.n_vertices
    vc = frame.to_canonical(mesh.vertices)
    kc = frame.to_canonical(kp)
    nz = frame.directions(vertex_normals(mesh.vertices, mesh.faces))
    adjacency = vertex_adjacency(mesh.faces, n)
    on_border = boundary_vertices(mesh.faces, n)

    front = nz[:, 2] > p.front_facing_min_cos
    visible = _zbuffer_visible(vc, mesh.faces, nz[:, 2], p)
    surface = front & visible

    nearest, _ = PointQuery(mesh.vertices).nearest(kp)
    anchor_any = grow_rings(np.isin(np.arange(n), nearest), adjacency, p.anchor_rings)

    cavities = _cavities(vc, kc, nz, visible, anchor_any, p)
    cavity_any = np.zeros(n, dtype=bool)
    for idx in cavities.values():
        cavity_any[idx] = True

    polys = _polygons(kc, p)
    raw: dict[str, np.ndarray] = {}
    anchors: dict[str, np.ndarray] = {}
    for name in REGIONS:
        kps = [i for i in REGION_KEYPOINTS[name] if i < kp.shape[0]]
        anchors[name] = grow_rings(np.isin(np.arange(n), nearest[kps]), adjacency, p.anchor_rings) & ~cavity_any
        region = (_inside(polys[name], vc) & surface) | anchors[name]
        region = _fill_holes(region, cavity_any, adjacency, on_border,
                             max(8, int(p.hole_fill_fraction * region.sum())))
        raw[name] = region & ~cavity_any

    label = _disjoint_cores(raw, anchors, mesh.vertices, mesh.faces, adjacency, on_border, cavity_any, p)
    # overlap bands: each region reaches one vertex ring, and overlap_grow along the surface, into the
    # cores it touches (only cores: never into cavities or off the face)
    from scipy.sparse.csgraph import dijkstra

    covered = label >= 0
    edges = adjacency.tocoo()
    keep = covered[edges.row] & covered[edges.col]
    length = np.linalg.norm(mesh.vertices[edges.row[keep]] - mesh.vertices[edges.col[keep]], axis=1) + 1e-12
    graph = sp.csr_matrix((length, (edges.row[keep], edges.col[keep])), shape=adjacency.shape)
    regions: dict[str, np.ndarray] = {}
    for i, name in enumerate(_PRIORITY):
        core = label == i
        band = grow_rings(core, adjacency, 1) & covered
        if core.any() and p.overlap_grow > 0:
            dist = dijkstra(graph, directed=False, indices=np.flatnonzero(core), min_only=True,
                            limit=p.overlap_grow * frame.scale)
            band |= np.isfinite(dist)
        for j, other in enumerate(_PRIORITY):
            if (name, other) in p.overlap_one_sided:
                band &= label != j
        regions[name] = np.flatnonzero(_largest_piece(core | band, mesh.faces, n))
    return TemplateMasks({name: regions[name] for name in REGIONS}, cavities, faces=mesh.faces, n_vertices=n)


def _disjoint_cores(raw: dict[str, np.ndarray], anchors: dict[str, np.ndarray], vertices: np.ndarray,
                    faces: np.ndarray, adjacency: sp.csr_matrix, on_border: np.ndarray, cavity_any: np.ndarray,
                    p: MaskParams) -> np.ndarray:
    """One label per vertex (index into :data:`_PRIORITY`, -1 outside every region): disjoint, connected cores.

    Each region's keypoint neighbourhoods are its own; elsewhere the first region in priority order
    whose polygon covers a vertex owns it. Every core is reduced to its largest piece (a keypoint
    neighbourhood cut off from it is joined back by a thin bridge), vertices left over are handed to
    the neighbouring cores whose polygons cover them, borders are straightened, and small gaps between
    the polygons are filled from the cores around them.
    """
    n = len(cavity_any)
    label = np.full(n, -1, dtype=np.int64)
    for i, name in enumerate(_PRIORITY):
        label[anchors[name] & (label < 0)] = i
    for i, name in enumerate(_PRIORITY):
        label[raw[name] & (label < 0)] = i
    for i, name in enumerate(_PRIORITY):
        core = label == i
        keep = _largest_piece(core, faces, n)
        if (anchors[name] & ~keep).any():  # a keypoint cut off from its core: join it by a thin bridge
            others = np.any([anchors[nm] for nm in _PRIORITY if nm != name], axis=0)
            keep = _connect_keypoints(keep, np.flatnonzero(anchors[name]), vertices, faces, adjacency,
                                      ~cavity_any & ~others & (raw[name] | (label < 0) | core), 1)
        label[core & ~keep] = -1
        label[keep] = i
    allowed = [raw[name] for name in _PRIORITY]
    label = _flood(label, allowed, adjacency)
    label = _smooth_borders(label, allowed, np.any([anchors[nm] for nm in _PRIORITY], axis=0), adjacency,
                            p.border_smoothing)
    # small gaps between the polygons, enclosed by regions: fill them from the surrounding cores
    face = label >= 0
    filled = _fill_holes(face, cavity_any, adjacency, on_border, max(8, int(p.hole_fill_fraction * face.sum())))
    label = _flood(label, [filled & ~face] * len(_PRIORITY), adjacency)
    for i in range(len(_PRIORITY)):  # flooding only joins vertices to a core, but keep faces connected
        core = label == i
        label[core & ~_largest_piece(core, faces, n)] = -1
    return label


def _smooth_borders(label: np.ndarray, allowed: list[np.ndarray], fixed: np.ndarray, adjacency: sp.csr_matrix,
                    iterations: int) -> np.ndarray:
    """Straighten the staircase borders between cores: a vertex most of whose neighbours lie in another
    core (that may own it) joins that core. Shorter borders give thinner overlap bands."""
    label = label.copy()
    k = len(allowed)
    degree = np.asarray(adjacency.sum(axis=1)).ravel()
    for _ in range(iterations):
        votes = np.stack([adjacency @ (label == i).astype(np.float64) for i in range(k)], axis=1)
        best = votes.argmax(axis=1)
        own = np.where(label >= 0, votes[np.arange(len(label)), np.maximum(label, 0)], 0.0)
        switch = ((label >= 0) & (best != label) & ~fixed & (votes.max(axis=1) > 0.5 * degree)
                  & (votes.max(axis=1) > own))
        switch &= np.stack(allowed, axis=1)[np.arange(len(label)), best]
        if not switch.any():
            break
        label[switch] = best[switch]
    return label


def _flood(label: np.ndarray, allowed: list[np.ndarray], adjacency: sp.csr_matrix) -> np.ndarray:
    """Grow labelled cores ring by ring into unlabelled vertices that core ``i`` is ``allowed`` (priority on ties)."""
    label = label.copy()
    while True:
        changed = False
        free = label < 0
        claims = []
        for i, ok in enumerate(allowed):
            touch = (adjacency @ (label == i).astype(np.float64)) > 0
            claims.append(free & ok & touch)
        for i, claim in enumerate(claims):
            claim &= label < 0
            if claim.any():
                label[claim] = i
                changed = True
        if not changed:
            return label


def _cavities(vc, kc, nz, visible, keep_out, p: MaskParams) -> dict[str, np.ndarray]:
    """Eyeballs, nostril openings and mouth interior: the template's pseudo-face areas."""
    out = {}
    # eyeballs: inside each eye contour and not in front of the eyelids
    eyes = np.zeros(len(vc), dtype=bool)
    for contour in (RIGHT_EYE, LEFT_EYE):
        c = kc[list(contour)]
        z = vc[:, 2]
        slab = (z <= c[:, 2].max() + p.eye_front) & (z >= c[:, 2].min() - p.cavity_depth)
        opening = _inside(_scaled(c[:, :2], 1.0 - p.eye_shrink), vc)
        # socket walls hidden behind the lids, just outside the opening in projection
        socket = _inside(_scaled(c[:, :2], p.eye_socket_scale), vc) & (z < c[:, 2].min() - p.eye_socket_behind)
        eyes |= (opening | socket) & slab
    out["eyeballs"] = eyes & ~keep_out
    # nostrils: under the nose tip between the alae, facing down or backwards (into the nose)
    up = np.array([0.0, 1.0])
    lift = (kc[30, :2] - kc[33, :2]) * p.nostril_up
    poly = np.array([kc[31, :2], kc[32, :2], kc[33, :2], kc[34, :2], kc[35, :2],
                     kc[35, :2] + lift, kc[33, :2] + lift, kc[31, :2] + lift])
    poly = _scaled(poly, 1.15) - up * 0.01
    inside = _inside(poly, vc)
    z = vc[:, 2]
    facing_in = (-nz[:, 1] > p.nostril_min_down) | (nz[:, 2] < 0)
    deep = (z <= kc[30, 2]) & (z >= kc[31:36, 2].min() - p.cavity_depth)
    above_base = vc[:, 1] > np.interp(vc[:, 0], kc[31:36, 0], kc[31:36, 1]) + 0.005
    out["nostrils"] = inside & facing_in & deep & above_base & ~keep_out
    # mouth interior: inside the inner lip contour and behind the lips
    c = kc[list(_INNER_LIPS)]
    inside = _inside(_scaled(c[:, :2], 1.02), vc)
    inside |= _inside(c[:, :2] + np.array([0, 0.0]), vc)
    behind = (z < c[:, 2].min() - p.mouth_behind) | ~visible | (nz[:, 2] < 0)
    in_slab = z >= c[:, 2].min() - 2 * p.cavity_depth
    out["mouth_cavity"] = inside & behind & in_slab & ~keep_out
    return {name: np.flatnonzero(m) for name, m in out.items()}


# --------------------------------------------------------------------------------- the face part


#: The template's face part (what a face scan covers, and what the wrap fits): the four regions
#: plus this margin, in millimetres.
FACE_MARGIN_MM = 12.0


def region_vertex_sets(masks) -> dict[str, np.ndarray]:
    """The four regions' vertex indices, sorted and unique; an error names missing regions."""
    missing = [r for r in REGIONS if r not in masks.regions]
    if missing:
        raise InputError(f"template masks lack region(s) {', '.join(missing)}")
    return {r: np.unique(np.asarray(masks.regions[r], dtype=np.int64)) for r in REGIONS}


def face_part(template: Mesh, masks, margin_units: float) -> np.ndarray:
    """Template triangles the scan covers: the four regions plus a margin, minus cavities, one piece."""
    from scipy.spatial import cKDTree

    regions = region_vertex_sets(masks)
    union = np.unique(np.concatenate(list(regions.values())))
    d, _ = cKDTree(template.vertices[union]).query(template.vertices, k=1)
    near = d <= margin_units
    cavity = np.zeros(template.n_vertices, dtype=bool)
    for idx in getattr(masks, "cavities", {}).values():
        cavity[np.asarray(idx, dtype=np.int64)] = True
    keep = near[template.faces].all(axis=1) & ~cavity[template.faces].any(axis=1)
    tri = np.flatnonzero(keep)
    return tri[largest_piece(template.faces[tri], template.n_vertices)]


def face_part_mask(template: Mesh, masks, mm_per_unit: float, margin_mm: float = FACE_MARGIN_MM) -> np.ndarray:
    """:func:`face_part` as a boolean mask over the template's faces, the margin in millimetres."""
    out = np.zeros(template.n_faces, dtype=bool)
    out[face_part(template, masks, margin_mm / mm_per_unit)] = True
    return out


# ------------------------------------------------------------------------------------- files


# ------------------------------------------------------------------------------------- figure



def plot_template_masks(mesh: Mesh, masks: TemplateMasks, png_path: str | Path,
                        keypoints: np.ndarray | None = None) -> Path:
    """Frontal and side views of the template coloured by region (overlaps blend), cavities black."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .core.figure import draw_faces, face_normals, lambert
    from .core.fileio import atomic_path

    n = mesh.n_vertices
    if keypoints is not None and np.asarray(keypoints).shape[0] >= 68:
        frame = face_frame(keypoints)
    else:
        c = mesh.vertices.mean(0)
        frame = FaceFrame(c, np.eye(3), float(np.ptp(mesh.vertices, axis=0).max()) / 2)
    vc = frame.to_canonical(mesh.vertices)
    color = np.zeros((n, 3))
    count = np.zeros(n)
    for name, idx in masks.regions.items():
        color[idx] += REGION_COLORS.get(name, (0.6, 0.2, 0.8))
        count[idx] += 1
    color = np.where(count[:, None] > 0, color / np.maximum(count, 1)[:, None], 0.82)
    for idx in masks.cavities.values():
        color[idx] = 0.0
    overlap = count > 1
    color[overlap] = color[overlap] * 0.75  # overlaps read darker
    fn = face_normals(vc, mesh.faces)
    fcol = color[mesh.faces].mean(1)
    light = np.array([0.3, 0.4, 1.0])
    views = [("frontal", (0, 1), 2, light), ("side (from the subject's left)", (2, 1), 0, np.array([1.0, 0.4, 0.3]))]
    fig, axes = plt.subplots(1, 2, figsize=(13, 7), gridspec_kw={"width_ratios": [1, 0.8]})
    kc = frame.to_canonical(keypoints) if keypoints is not None else None
    for ax, (title, (ix, iy), idepth, lv) in zip(axes, views):
        shade = lambert(fn, lv, 0.35, 0.65)[:, None]
        order = draw_faces(ax, vc, mesh.faces, np.clip(fcol * shade, 0, 1), ix, iy, idepth, antialiased=False)
        if kc is not None:
            ax.scatter(kc[:, ix], kc[:, iy], s=9, c="magenta", edgecolors="k", linewidths=0.3, zorder=5)
        lim = vc[mesh.faces[order]].reshape(-1, 3)
        ax.set_xlim(max(lim[:, ix].min(), -1.2), min(lim[:, ix].max(), 1.2))
        ax.set_ylim(max(lim[:, iy].min(), -1.4), min(lim[:, iy].max(), 1.0))
        ax.set_aspect("equal")
        ax.set_title(title)
        ax.set_xticks([]), ax.set_yticks([])
    sizes = ", ".join(f"{k} {len(v)}" for k, v in masks.regions.items())
    cav = ", ".join(f"{k} {len(v)}" for k, v in masks.cavities.items())
    handles = [plt.Line2D([], [], marker="s", ls="", color=REGION_COLORS.get(k, (0.6, 0.2, 0.8)), label=k)
               for k in masks.regions] + [plt.Line2D([], [], marker="s", ls="", color="k", label="cavities")]
    axes[0].legend(handles=handles, loc="lower left", fontsize=8)
    fig.suptitle(f"template masks ({n} vertices): {sizes}\ncavities: {cav}", fontsize=10)
    fig.tight_layout()
    png_path = Path(png_path)
    png_path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(png_path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return png_path
