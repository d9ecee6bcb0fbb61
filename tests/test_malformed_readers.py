"""The readers on concrete malformed inputs: each case is one file (or folder) that must give one
:class:`InputError` whose single line names the file, the subject and the problem; and the valid
oddities (CRLF, a byte order mark, tabs, relative indices, vertex colours, quads, 255-byte names,
REALY's own slightly negative barycentric weights) that must still read.

The table is generated: the content cases per reader, plus every file-system kind that is not a
regular file (a folder, a FIFO, a socket, a symbolic link loop, a broken link) for every reader.
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from realy_build.core.errors import InputError
from realy_build.core.keypoints import WEIGHT_TOLERANCE, read_keypoint_definition, read_ljson, read_points
from realy_build.core.mesh import read_vertex_mask
from realy_build.core.obj import read_obj
from realy_build.core.ply import read_ply
from realy_build.template_masks import TemplateMasks, load_template_masks, save_template_masks

REALY_DATA = Path(__file__).resolve().parents[2] / "shared" / "anchors" / "realy_data"
SUBJECT = "7"

# a unit square of two triangles and a third vertex row: 4 vertices, 2 faces
OBJ = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nf 1/1 2/2 3/3\nf 1/1 3/3 4/4\n"
FACES = np.array([[0, 1, 2], [0, 2, 3]])
N_VERTICES = 4
PLY_HEAD = ("ply\nformat ascii 1.0\nelement vertex {nv}\nproperty float x\nproperty float y\nproperty float z\n"
            "element face {nf}\nproperty list uchar int vertex_indices\nend_header\n")
PLY_BODY = "0 0 0\n1 0 0\n1 1 0\n0 1 0\n3 0 1 2\n3 0 2 3\n"


def ply(nv=4, nf=2, body=PLY_BODY) -> str:
    return PLY_HEAD.format(nv=nv, nf=nf) + body


def binary_ply(nv=4, nf=2, cut: int | None = None) -> bytes:
    head = PLY_HEAD.replace("ascii", "binary_little_endian").format(nv=nv, nf=nf).encode()
    verts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], "<f4").tobytes()
    faces = b"".join(np.array([3], "u1").tobytes() + np.array(f, "<i4").tobytes() for f in FACES)
    data = head + verts + faces
    return data if cut is None else data[:cut]


def ljson(points=None) -> str:
    pts = np.arange(68 * 3, dtype=float).reshape(68, 3).tolist() if points is None else points
    return json.dumps({"landmarks": {"points": pts}})


def npy(arr: np.ndarray, allow_pickle: bool = False) -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=allow_pickle)
    return buf.getvalue()


def obj_with(old: str, new: str) -> str:
    assert old in OBJ
    return OBJ.replace(old, new, 1)


# ------------------------------------------------------------------------------------- readers

def _read_obj(p: Path):
    return read_obj(p, SUBJECT, allow_degenerate=False)


def _read_ply(p: Path):
    return read_ply(p, SUBJECT)


def _read_definition(p: Path):
    return read_keypoint_definition(p, FACES, SUBJECT, n_vertices=N_VERTICES)


def _read_points(p: Path):
    return read_points(p, SUBJECT)


def _read_ljson(p: Path):
    return read_ljson(p, SUBJECT)


def _read_vertex_mask(p: Path):
    return read_vertex_mask(p, N_VERTICES, SUBJECT)


def _read_masks(p: Path):
    return load_template_masks(p, n_vertices=N_VERTICES)


READERS: dict[str, Callable] = {"obj": _read_obj, "ply": _read_ply, "keypoint definition": _read_definition,
                                "points": _read_points, "ljson": _read_ljson, "vertex mask": _read_vertex_mask}


@dataclass(frozen=True)
class Case:
    id: str
    reader: str
    name: str  # file name
    content: str | bytes | Callable[[Path], None]  # text, bytes, or a maker of the path
    words: tuple[str, ...]  # what the message must say (case-insensitive)

    def make(self, folder: Path) -> Path:
        path = folder / self.name
        if callable(self.content):
            self.content(path)
        elif isinstance(self.content, bytes):
            path.write_bytes(self.content)
        else:
            path.write_text(self.content, encoding="utf-8", newline="")
        return path


def _masks_folder(edit: Callable[[Path], None] | None = None):
    """A template-masks folder for a 4-vertex template, then ``edit(folder)``."""
    def make(path: Path) -> None:
        masks = TemplateMasks({"nose": np.array([0, 1]), "mouth": np.array([1, 2]), "forehead": np.array([2, 3]),
                               "cheek": np.array([0, 3])}, {"eyeballs": np.array([], dtype=np.int64),
                                                            "nostrils": np.array([1]), "mouth_cavity": np.array([2])},
                              n_vertices=N_VERTICES)
        save_template_masks(masks, path)
        if edit is not None:
            edit(path)
    return make


def _edit_json(change: Callable[[dict], None]):
    def edit(folder: Path) -> None:
        meta = json.loads((folder / "masks.json").read_text())
        change(meta)
        (folder / "masks.json").write_text(json.dumps(meta))
    return edit


def _write(name: str, text: str):
    return lambda folder: (folder / name).write_text(text)


CONTENT_CASES = [
    # OBJ
    Case("obj-vt-not-a-number", "obj", "2.obj", obj_with("vt 1 0", "vt 1 zero"),
         ("line 6", "texture coordinate", "'zero'")),
    Case("obj-v-not-a-number", "obj", "2.obj", obj_with("v 1 1 0", "v 1 g@rbage 0"), ("line 3", "unparsable vertex")),
    Case("obj-v-two-coordinates", "obj", "2.obj", obj_with("v 1 1 0", "v 1 1"), ("line 3", "3 coordinates, got 2")),
    Case("obj-vn-not-a-number", "obj", "2.obj", OBJ + "vn 0 0 up\n", ("line 11", "normal", "'up'")),
    Case("obj-face-letter", "obj", "2.obj", obj_with("f 1/1 3/3 4/4", "f 1/1 3/x 4/4"),
         ("line 10", "texture coordinate index", "'x'")),
    Case("obj-face-normal-letter", "obj", "2.obj", obj_with("f 1/1 3/3 4/4", "f 1//1 3//n 4//1"),
         ("line 10", "normal index",)),
    Case("obj-face-index-0", "obj", "2.obj", obj_with("f 1/1 3/3 4/4", "f 1 3 0"),
         ("line 10", "index 0", "counts from 1")),
    Case("obj-face-beyond", "obj", "2.obj", obj_with("f 1/1 3/3 4/4", "f 1/1 3/3 5/4"),
         ("line 10", "references vertex 5", "4 vertices")),
    Case("obj-face-uv-beyond", "obj", "2.obj", obj_with("f 1/1 3/3 4/4", "f 1/1 3/3 4/9"),
         ("line 10", "texture coordinate 9", "has 4")),
    Case("obj-relative-too-far", "obj", "2.obj", obj_with("f 1/1 3/3 4/4", "f -1 -2 -9"),
         ("line 10", "relative vertex index -9", "only 4")),
    Case("obj-face-two-corners", "obj", "2.obj", obj_with("f 1/1 3/3 4/4", "f 1 3"),
         ("line 10", "at least 3 corners, got 2")),
    Case("obj-corner-four-parts", "obj", "2.obj", obj_with("f 1/1 3/3 4/4", "f 1/1/1/1 3 4"),
         ("line 10", "bad face corner")),
    Case("obj-huge-index", "obj", "2.obj", obj_with("f 1/1 3/3 4/4", "f 1 3 99999999999999999999999"),
         ("line 10", "references vertex")),
    Case("obj-nan", "obj", "2.obj", obj_with("v 1 1 0", "v 1 nan 0"), ("NaN or infinite", "vertex 3", "line 3")),
    Case("obj-1e30", "obj", "2.obj", obj_with("v 1 1 0", "v 1e30 1 0"),
         ("vertex 3", "1e+30", "beyond any usable scale")),
    Case("obj-stray-vertex", "obj", "2.obj", OBJ + "".join(f"v {i % 3} {i % 4} 0\n" for i in range(20)) + "v 1e9 0 0\n",
         ("vertex 25", "orders of magnitude", "stray")),
    Case("obj-degenerate", "obj", "2.obj", obj_with("v 1 1 0", "v 1 0 0"), ("degenerate", "face 1")),
    Case("obj-no-faces", "obj", "2.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n", ("no faces",)),
    Case("obj-empty", "obj", "2.obj", "", ("no vertices", "empty")),
    Case("obj-binary", "obj", "2.obj", b"\x00\x01\x02\x03v 1 2 3\n", ("binary",)),
    Case("obj-colour-nan", "obj", "2.obj", "v 0 0 0 1 0 nan\nv 1 0 0 0 1 0\nv 0 1 0 0 0 1\nf 1 2 3\n",
         ("colour", "vertex 1")),
    # PLY
    Case("ply-truncated-ascii", "ply", "2.ply", ply()[:-12], ("truncated", "rows")),
    Case("ply-truncated-binary", "ply", "2.ply", binary_ply(cut=-7), ("past the end",)),
    Case("ply-huge-count-binary", "ply", "2.ply", binary_ply(nv=10 ** 12), ("truncated", "1000000000000 vertex")),
    Case("ply-huge-count-ascii", "ply", "2.ply", ply(nv=10 ** 12), ("truncated", "1000000000000 vertex")),
    Case("ply-count-not-a-number", "ply", "2.ply", ply().replace("vertex 4", "vertex four"),
         ("header line 3", "whole count")),
    Case("ply-no-end-header", "ply", "2.ply", ply().split("end_header")[0], ("end_header",)),
    Case("ply-not-ply", "ply", "2.ply", "solid cube\n", ("not a PLY",)),
    Case("ply-unknown-type", "ply", "2.ply", ply().replace("property float y", "property real y"),
         ("header line 5", "'real'")),
    Case("ply-short-row", "ply", "2.ply", ply(body=PLY_BODY.replace("1 1 0", "1 1")),
         ("line 12", "row 3", "expected 3 values")),
    Case("ply-letters", "ply", "2.ply", ply(body=PLY_BODY.replace("1 1 0", "1 a 0")), ("line 12", "not a number")),
    Case("ply-face-beyond", "ply", "2.ply", ply(body=PLY_BODY.replace("3 0 2 3", "3 0 2 9")),
         ("references vertex 10",)),
    Case("ply-two-corner-face", "ply", "2.ply", ply(body=PLY_BODY.replace("3 0 2 3", "2 0 2")),
         ("face 2", "2 corners")),
    Case("ply-nan", "ply", "2.ply", ply(body=PLY_BODY.replace("1 1 0", "nan 1 0")), ("NaN or infinite",)),
    Case("ply-inf-huge", "ply", "2.ply", ply(body=PLY_BODY.replace("1 1 0", "1e300 1 0")),
         ("beyond any usable scale",)),
    Case("ply-big-endian", "ply", "2.ply", ply().replace("ascii", "binary_big_endian"), ("unsupported PLY format",)),
    # keypoint definitions: REALY barycentric JSON and vertex indices
    Case("bary-weights-outside", "keypoint definition", "HIFI3D.txt", "[[0, 5, -3], [1, 0.2, 0.3]]",
         ("keypoint 1", "(5, -3, -1)", "outside [0, 1]")),
    Case("bary-weight-slightly-negative", "keypoint definition", "HIFI3D.txt", "[[0, 1.001, -0.001]]",
         ("outside [0, 1]",)),
    Case("bary-weight-nan", "keypoint definition", "HIFI3D.txt", "[[0, NaN, 0.2]]", ("not finite",)),
    Case("bary-triangle-beyond", "keypoint definition", "HIFI3D.txt", "[[0, 0.2, 0.3], [2, 0.2, 0.3]]",
         ("triangle 2", "keypoint 2", "has 2 triangles")),
    Case("bary-triangle-negative", "keypoint definition", "HIFI3D.txt", "[[-1, 0.2, 0.3]]", ("triangle index -1",)),
    Case("bary-triangle-fraction", "keypoint definition", "HIFI3D.txt", "[[0.5, 0.2, 0.3]]", ("triangle index 0.5",)),
    Case("bary-four-columns", "keypoint definition", "HIFI3D.txt", "[[0, 0.2, 0.3, 0.5]]", ("[triangle, b1, b2]",)),
    Case("bary-string", "keypoint definition", "HIFI3D.txt", '[[0, "a", 0.3]]', ("three numbers",)),
    Case("bary-broken-json", "keypoint definition", "HIFI3D.txt", "[[0, 0.2, 0.3]", ("invalid JSON", "line 1")),
    Case("bary-deep-json", "keypoint definition", "HIFI3D.txt", "[" * 100_000, ("nested too deeply",)),
    Case("bary-empty-list", "keypoint definition", "HIFI3D.txt", "[]", ("non-empty",)),
    Case("vertex-index-beyond", "keypoint definition", "kp.txt", "0\n1\n17\n",
         ("keypoint 3", "vertex 17", "4 vertices")),
    Case("vertex-index-negative", "keypoint definition", "kp.txt", "0\n-2\n", ("keypoint 2", "negative")),
    Case("vertex-index-fraction", "keypoint definition", "kp.txt", "0\n1.5\n", ("line 2", "'1.5'")),
    Case("vertex-index-rows-of-three", "keypoint definition", "kp.txt", "0 1 2\n",
         ("line 1", "one vertex index per line")),
    # keypoint points: x y z rows, .npy, OBJ v rows, ljson
    Case("points-two-columns", "points", "7.txt", "1 2\n3 4\n", ("line 1", "got 2 values")),
    Case("points-letter", "points", "7.txt", "1 2 3\n4 five 6\n", ("line 2", "'five'")),
    Case("points-nan", "points", "7.txt", "1 2 3\n4 nan 6\n", ("NaN or infinite", "keypoint 2")),
    Case("points-1e30", "points", "7.txt", "1 2 3\n4 5 6\n1e30 0 0\n", ("keypoint 3", "beyond any usable scale")),
    Case("points-empty", "points", "7.txt", "\n# nothing\n", ("no keypoints",)),
    Case("npy-pickle", "points", "7.npy", npy(np.array([{"a": 1}], dtype=object), allow_pickle=True), ("refused",)),
    Case("npy-raw-pickle", "points", "7.npy", b"\x80\x04K\x01.", ("pickle", "refused")),
    Case("npy-truncated", "points", "7.npy", npy(np.ones((85, 3)))[:-9], ("truncated",)),
    Case("npy-huge-shape", "points", "7.npy", npy(np.ones((85, 3))).replace(b"(85, 3)", b"(10**12,3)"),
         ("not a readable",)),
    Case("npy-huge-declared", "points", "7.npy", npy(np.ones((85, 3))).replace(b"(85, 3)", b"(9999999999, 3)"),
         ("declares shape (9999999999, 3)", "truncated")),
    Case("npy-wrong-shape", "points", "7.npy", npy(np.ones((85, 2))), ("shape (85, 2)",)),
    Case("npy-complex", "points", "7.npy", npy(np.ones((85, 3), complex)), ("complex128",)),
    Case("obj-points-nan", "points", "7.obj", "v 1 2 3\nv 1 inf 3\n", ("NaN or infinite", "point 2", "line 2")),
    Case("ljson-67-points", "ljson", "james.ljson", ljson(np.zeros((67, 3)).tolist()), ("expected 68", "67 points")),
    Case("ljson-not-json", "ljson", "james.ljson", "{landmarks: }", ("invalid JSON",)),
    Case("ljson-strings", "ljson", "james.ljson", json.dumps({"landmarks": {"points": [["a", 1, 2]] * 68}}),
         ("not a menpo ljson",)),
    Case("ljson-huge-mask", "ljson", "james.ljson",
         json.dumps({"landmarks": {"points": [[0, 0, 0]] * 68}, "labels": [{"label": "jaw", "mask": [10 ** 30]}]}),
         ("point index",)),
    # REALY's 0/1 template mask
    Case("vertex-mask-value-2", "vertex mask", "mask.txt", "1 0 2 1\n", ("value 3", "'2'", "only 0 and 1")),
    Case("vertex-mask-short", "vertex mask", "mask.txt", "1 0 1\n", ("3 values", "4 vertices")),
    Case("vertex-mask-nan", "vertex mask", "mask.txt", "1 0 nan 1\n", ("'nan'",)),
]

MASK_CASES = [  # (id, edit of a valid folder, the file the message names, words)
    ("masks-missing-region-file", lambda d: (d / "nose.txt").unlink(), "nose.txt", ("not found",)),
    ("masks-index-beyond", _write("mouth.txt", "1\n2\n4\n"), "mouth.txt", ("vertex index 4", "out of range")),
    ("masks-negative", _write("mouth.txt", "1\n-1\n"), "mouth.txt", ("negative vertex index",)),
    ("masks-letter", _write("mouth.txt", "1\nabc\n"), "mouth.txt", ("line 2", "not a vertex index")),
    ("masks-fraction", _write("mouth.txt", "1\n2.5\n"), "mouth.txt", ("line 2",)),
    ("masks-two-signs", _write("mouth.txt", "1\n+-2\n"), "mouth.txt", ("line 2", "not a vertex index")),
    ("masks-0-1-values", _write("cheek.txt", "1\n0\n0\n1\n"), "cheek.txt", ("0 or 1", "one per line")),
    ("masks-empty-region", _write("forehead.txt", ""), "forehead.txt", ("region 'forehead' is empty",)),
    ("masks-wrong-length", _edit_json(lambda m: m.update(n_vertices=5)), "masks.json", ("5 vertices", "has 4")),
    ("masks-n-vertices-text", _edit_json(lambda m: m.update(n_vertices="many")), "masks.json", ("'n_vertices'",)),
    ("masks-index-base-2", _edit_json(lambda m: m.update(index_base=2)), "masks.json", ("'index_base'",)),
    ("masks-path-in-name", _edit_json(lambda m: m["regions"].update(nose="../nose.txt")), "masks.json",
     ("regions.nose", "path separator")),
    ("masks-region-missing", _edit_json(lambda m: m["regions"].pop("cheek")), "masks.json",
     ("regions missing: cheek",)),
    ("masks-bad-json", _write("masks.json", "{"), "masks.json", ("not valid JSON",)),
    ("masks-region-is-folder", lambda d: ((d / "nose.txt").unlink(), (d / "nose.txt").mkdir()), "nose.txt",
     ("folder",)),
]


def _fs_kind(kind: str):
    def make(path: Path) -> None:
        if kind == "folder":
            path.mkdir()
        elif kind == "fifo":
            os.mkfifo(path)
        elif kind == "socket":
            s = socket.socket(socket.AF_UNIX)
            s.bind(str(path))
            s.close()
        elif kind == "link loop":
            os.symlink(path.name, path)
        elif kind == "broken link":
            os.symlink(path.parent / "nowhere", path)
    return make


FS_WORDS = {"folder": ("is a folder",), "fifo": ("named pipe",), "socket": ("socket",),
            "link loop": ("symbolic link loop",), "broken link": ("broken symbolic link",)}
FS_NAMES = {"obj": "3.obj", "ply": "3.ply", "keypoint definition": "HIFI3D.txt", "points": "3.npy",
            "ljson": "3.ljson", "vertex mask": "mask.txt"}
FS_CASES = [Case(f"{reader}-{kind}".replace(" ", "-"), reader, FS_NAMES[reader], _fs_kind(kind), FS_WORDS[kind])
            for reader in READERS for kind in FS_WORDS]


def _assert_one_line(exc: InputError, path: Path, words, subject: str | None = SUBJECT) -> None:
    msg = str(exc)
    assert msg and "\n" not in msg and "Traceback" not in msg
    assert str(path) in msg, msg
    if subject is not None:
        assert msg.startswith(f"subject {subject}: "), msg
    for w in words:
        assert w.lower() in msg.lower(), f"{w!r} not in {msg!r}"


@pytest.mark.parametrize("case", CONTENT_CASES + FS_CASES, ids=lambda c: c.id)
def test_malformed_file_is_one_line_error(case: Case, tmp_path):
    path = case.make(tmp_path)
    before = _digest(path)
    with pytest.raises(InputError) as exc:
        READERS[case.reader](path)
    assert type(exc.value) is InputError
    _assert_one_line(exc.value, path, case.words)
    assert _digest(path) == before  # the input is left as it was
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]  # nothing written beside it


@pytest.mark.parametrize("edit, name, words", [c[1:] for c in MASK_CASES], ids=[c[0] for c in MASK_CASES])
def test_malformed_masks_folder(edit, name, words, tmp_path):
    folder = tmp_path / "template_masks"
    _masks_folder(edit)(folder)
    before = {f.name: _digest(f) for f in folder.iterdir()}
    with pytest.raises(InputError) as exc:
        _read_masks(folder)
    _assert_one_line(exc.value, folder / name, words, subject=None)
    assert {f.name: _digest(f) for f in folder.iterdir()} == before  # read only: nothing changed or added


def _digest(path: Path) -> str | None:
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() and not path.is_symlink() else None


def test_case_count():
    """The table holds at least 30 malformed cases (the issue's corpus asks for classes, not examples)."""
    assert len(CONTENT_CASES) + len(FS_CASES) + len(MASK_CASES) >= 30


# -------------------------------------------------------------------------- valid oddities

ODD_OBJ = {
    "crlf": OBJ.replace("\n", "\r\n"),
    "bom": "\ufeff" + OBJ,
    "tabs": OBJ.replace(" ", "\t"),
    "leading-space-and-comments": "# made by hand\n" + OBJ.replace("v 1 1 0", "   v 1 1 0   # top right"),
    "relative-indices": OBJ.replace("f 1/1 2/2 3/3\nf 1/1 3/3 4/4\n", "f -4/-4 -3/-3 -2/-2\nf -4/-4 -2/-2 -1/-1\n"),
    "quad": OBJ.replace("f 1/1 2/2 3/3\nf 1/1 3/3 4/4\n", "f 1/1 2/2 3/3 4/4\n"),
    "v-vt-vn": OBJ.replace("f 1/1 2/2 3/3\nf 1/1 3/3 4/4\n", "vn 0 0 1\nf 1/1/1 2/2/1 3/3/1\nf 1/1/1 3/3/1 4/4/1\n"),
    "v-double-slash-vn": OBJ.replace("f 1/1 2/2 3/3\nf 1/1 3/3 4/4\n",
                                     "vn 0 0 1\nf 1//1 2//1 3//1\nf 1//1 3//1 4//1\n"),
    "mixed-corners": OBJ.replace("f 1/1 3/3 4/4", "f 1 3 4"),
}


@pytest.mark.parametrize("name", list(ODD_OBJ))
def test_valid_obj_oddities_read_like_the_plain_file(name, tmp_path):
    (tmp_path / "plain.obj").write_text(OBJ)
    (tmp_path / "odd.obj").write_text(ODD_OBJ[name], encoding="utf-8", newline="")
    plain, odd = read_obj(tmp_path / "plain.obj"), read_obj(tmp_path / "odd.obj", allow_degenerate=False)
    np.testing.assert_array_equal(odd.vertices, plain.vertices)
    np.testing.assert_array_equal(odd.faces, plain.faces)
    if name in ("mixed-corners", "v-double-slash-vn"):
        assert odd.face_uv is None
    else:
        np.testing.assert_array_equal(odd.face_uv, plain.face_uv)
        np.testing.assert_array_equal(odd.uv, plain.uv)


def test_obj_utf16_vertex_colours_ngons_and_long_names(tmp_path):
    (tmp_path / "u16.obj").write_bytes(OBJ.encode("utf-16"))
    assert read_obj(tmp_path / "u16.obj").n_faces == 2
    (tmp_path / "c.obj").write_text("v 0 0 0 255 0 0\nv 1 0 0 0 255 0\nv 0 1 0 0 0 255\nf 1 2 3\n")
    np.testing.assert_allclose(read_obj(tmp_path / "c.obj").vertex_colors, np.eye(3))
    (tmp_path / "n.obj").write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv -1 0.5 0\nf 1 2 3 4 5\n")
    assert read_obj(tmp_path / "n.obj").faces.tolist() == [[0, 1, 2], [0, 2, 3], [0, 3, 4]]
    long = tmp_path / ("7" + "x" * 250 + ".obj")  # 255 bytes, the longest name a file system takes
    assert len(long.name.encode()) == 255
    long.write_text(OBJ)
    assert read_obj(long).n_vertices == 4
    (tmp_path / "far.obj").write_text(OBJ.replace("v 1 1 0", "v 1e4 1 0"))  # far but not stray: a real shape
    assert read_obj(tmp_path / "far.obj", allow_degenerate=False).n_faces == 2


def test_valid_ply_and_keypoint_oddities(tmp_path):
    (tmp_path / "crlf.ply").write_bytes(ply().replace("\n", "\r\n").encode())
    (tmp_path / "b.ply").write_bytes(binary_ply())
    for name in ("crlf.ply", "b.ply"):
        np.testing.assert_array_equal(read_ply(tmp_path / name).faces, FACES)
    (tmp_path / "bom.txt").write_text("\ufeff[[0, 0.2, 0.3]]")
    (tmp_path / "sv.txt").write_text("0.000000000000000000e+00\n3.000000000000000000e+00\n")  # np.savetxt's default
    assert read_keypoint_definition(tmp_path / "bom.txt", FACES).triangles.tolist() == [0]
    np.testing.assert_array_equal(read_keypoint_definition(tmp_path / "sv.txt", FACES).evaluate(
        np.eye(4)[:, :3], FACES), np.eye(4)[[0, 3], :3])
    (tmp_path / "p.txt").write_text("# x y z\n1,2,3\n4\t5\t6\n")
    np.testing.assert_array_equal(read_points(tmp_path / "p.txt"), [[1, 2, 3], [4, 5, 6]])
    (tmp_path / "m.txt").write_text("1,0,1,1\n")
    assert read_vertex_mask(tmp_path / "m.txt", 4).tolist() == [True, False, True, True]


def test_realy_weights_just_below_zero_load(tmp_path):
    """Deep3D's and 3DDFA_v2's files have weights down to -1.4e-6 (float32 round-off): within tolerance."""
    (tmp_path / "k.txt").write_text(json.dumps([[0, 0.10474348068237305, 1.024285097628308e-06],
                                                [1, 1.0000014025717974, -1.4025717973709106e-06]]))
    kp = read_keypoint_definition(tmp_path / "k.txt", FACES)
    assert kp.weights.min() == pytest.approx(-1.4025717973709106e-06)
    np.testing.assert_allclose(kp.weights.sum(axis=1), 1.0)
    assert WEIGHT_TOLERANCE >= 1e-5


@pytest.mark.parametrize("topology", ["HIFI3D", "BFM09", "FLAME", "Deep3D", "3DDFA_v2"])
def test_realy_reference_keypoints_all_load(topology):
    if not (REALY_DATA / f"{topology}.obj").is_file():
        pytest.skip("REALY reference data (../shared/anchors/realy_data) not found")
    mesh = read_obj(REALY_DATA / f"{topology}.obj")
    kp = read_keypoint_definition(REALY_DATA / f"{topology}.txt", mesh.faces, n_vertices=mesh.n_vertices)
    assert len(kp) == 85 and kp.weights.min() >= -WEIGHT_TOLERANCE and kp.weights.max() <= 1 + WEIGHT_TOLERANCE
    pts = kp.evaluate(mesh.vertices, mesh.faces)
    assert np.isfinite(pts).all() and pts.shape == (85, 3)


def test_png_header_claiming_a_huge_image_and_a_fifo(tmp_path):
    """The PNG reader refuses a header beyond MAX_PIXELS before inflating anything, and a FIFO
    without opening it (which would hang)."""
    import struct
    import zlib

    from realy_build.core.png import SIGNATURE, _chunk, read_png

    ihdr = struct.pack(">IIBBBBB", 2 ** 32 - 1, 2 ** 32 - 1, 8, 2, 0, 0, 0)
    big = tmp_path / "big.png"
    big.write_bytes(SIGNATURE + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", zlib.compress(b"\0" * 1000))
                    + _chunk(b"IEND", b""))
    with pytest.raises(InputError) as exc:
        read_png(big)
    _assert_one_line(exc.value, big, ("4294967295 x 4294967295", "more than this reader takes"), subject=None)
    os.mkfifo(tmp_path / "f.png")
    with pytest.raises(InputError) as exc:
        read_png(tmp_path / "f.png")
    _assert_one_line(exc.value, tmp_path / "f.png", ("named pipe",), subject=None)
