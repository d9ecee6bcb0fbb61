"""A generated corpus of malformed input to ``realy-render``: config values (from files and from
``--set``), TOML files, ``--out``, ``--mesh`` and its material files, ``--seed``, ``--subject`` and
the flags themselves.

Each case runs ``realy_build.rendering.cli.main`` in-process (the bpy wheel is in the venv; every
case but the unreadable texture fails before Blender builds a scene) and asserts: exit code 2;
one line ``realy-render: error: ...`` naming the file (or ``--set``, or the flag) and the problem,
no traceback; every input file byte-identical (sha256 before and after); nothing written (no
output folder, no staging ``.NAME.partial-PID`` or ``.NAME.old-PID`` beside it, an existing
``--out`` unchanged). The valid oddities (a BOM or CRLF config, an earlier output as ``--out``)
are rendered at 32 x 32 px and must succeed.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from realy_build.core.errors import UsageError
from realy_build.render_config import CONFIG_DIR, check_camera, load_config

ANCHOR = Path(__file__).resolve().parents[2] / "shared" / "anchors" / "menpo3d_data"
JAMES = ("james.obj", "james.obj.mtl", "james.jpg")
TINY = ["image.width=32", "image.height=32", "camera.fx=78.125", "camera.fy=78.125", "camera.cx=16.0",
        "camera.cy=16.0", "cycles.samples=1", "cycles.denoise=false", "views.random=0", "output.crop_size=0"]
LIGHT = '{type="AREA", azimuth_deg=0.0, elevation_deg=0.0, distance=1.0, size=1.0, energy=1.0}'


@dataclass
class Case:
    """``argv`` (``{mesh}``, ``{out}``, ``{src}``, ``{tmp}`` filled in), the words the error line
    must hold, and how to set the case up (``setup(tmp) -> None``, run before)."""

    name: str
    argv: list[str]
    words: tuple[str, ...]
    setup: object = None
    chdir: str | None = None
    out_exists: bool = False  # --out exists before the run: it must be unchanged after it
    extra: dict = field(default_factory=dict)


def _set(*overrides: str) -> list[str]:
    return sum((["--set", o] for o in overrides), [])


BASE = ["--mesh", "{mesh}", "--out", "{out}", "--quiet"]


def config_cases() -> list[Case]:
    """A bad value for every kind of key: NaN, infinity, the wrong type, the wrong length, out of
    range, unknown keys, tables where values go and the reverse, cross-key rules."""
    bad = [
        ("camera.cx=nan", "'camera.cx'", "finite"),
        ("camera.cy=-inf", "'camera.cy'", "finite"),
        ("camera.fx=inf", "'camera.fx'", "finite"),
        ("camera.fx=-2500.0", "'camera.fx'", "positive"),
        ("camera.fx=0", "'camera.fx'", "positive"),
        ('camera.forward=["a","b","c"]', "'camera.forward'", "element 0 must be a number"),
        ("camera.forward=[0.0,0.0]", "'camera.forward'", "list of 3 numbers"),
        ("camera.forward=[0,0,nan]", "'camera.forward'", "finite"),
        ("camera.up=[0,0,0]", "'camera.up'", "not all zero"),
        ("camera.up=[0.0,0.0,-2.0]", "'camera.forward' and 'camera.up'", "parallel"),
        ("camera.forward=3", "'camera.forward'", "list of 3 numbers"),
        ("camera.fill=0", "'camera.fill'", "in [0.01, 1]"),
        ("camera.fill=1.5", "'camera.fill'", "in [0.01, 1]"),
        ("camera.fy=2000.0", "'camera.fy'", "must equal 'camera.fx'"),
        ("camera.cx=5000.0", "'camera.cx'", "outside the image"),
        ("camera.fx=1.0", "'camera.fy' (2500) must equal 'camera.fx' (1)", "square pixels"),
        ("image.width=0", "'image.width'", "in [4, 16384]"),
        ("image.width=1.5", "'image.width'", "whole number"),
        ("image.height=-4", "'image.height'", "in [4, 16384]"),
        ("image.width=100000", "'image.width'", "in [4, 16384]"),
        ('image.width="1024"', "'image.width'", "whole number"),
        ("image.width=true", "'image.width'", "whole number"),
        ("cycles.samples=0", "'cycles.samples'", "in [1,"),
        ("cycles.samples=many", "'cycles.samples'", "whole number"),
        ("cycles.denoise=1", "'cycles.denoise'", "true or false"),
        ("cycles.denoise_quality=ULTRA", "'cycles.denoise_quality'", "HIGH, BALANCED, FAST"),
        ("cycles.seed=-1", "'cycles.seed'", "in [0,"),
        ("cycles.adaptive_threshold=nan", "'cycles.adaptive_threshold'", "finite"),
        ("cycles.tile_size=4", "'cycles.tile_size'", "in [8, 8192]"),
        ("cycles.without_denoiser.samples=0", "'cycles.without_denoiser.samples'", "in [1,"),
        ("views.random=1000", "'views.random'", "in [0, 64]"),
        ("views.min_angle_deg=30.0", "'views.min_angle_deg'", "above 'views.max_angle_deg'"),
        ("views.max_angle_deg=95.0", "'views.max_angle_deg'", "in (0, 90]"),
        ("lights.power_jitter=1.0", "'lights.power_jitter'", "in [0, 1)"),
        ('lights.presets=["disco"]', "'lights.presets'", "unknown preset 'disco'"),
        ("lights.presets=[]", "'lights.presets'", "non-empty list"),
        ("material.skin_color=[1,2,3]", "'material.skin_color'", "element 1 must be in [0, 1]"),
        ("output.crop_margin=nan", "'output.crop_margin'", "finite"),
        ("output.mm_per_unit=-10", "'output.mm_per_unit'", "positive"),
        ("output.mm_per_unit=0", "'output.mm_per_unit'", "positive"),
        ("cycles.samplez=4", "unknown key 'cycles.samplez'", "did you mean 'cycles.samples'"),
        ("colour.space=1", "unknown key 'colour.space'", ""),
        ("camera=5", "key 'camera' must be a table", ""),
        ("cycles.samples.x=1", "key 'cycles.samples'", "must be a value, not a table"),
        ("camera.cx={a=1}", "key 'camera.cx'", "must be a value, not a table"),
        ("output.crop_size=2", "'output.crop_size'", "0 or in [4, 16384]"),
        ("light_presets.soft.lights=[]", "'light_presets.soft.lights'", "non-empty list"),
        (f"light_presets.soft.lights=[{LIGHT.replace('distance=1.0', 'distance=-1.0')}]",
         "'light_presets.soft.lights[0].distance'", "in (0, 1000]"),
        (f"light_presets.soft.lights=[{LIGHT.replace('AREA', 'LASER')}]",
         "'light_presets.soft.lights[0].type'", "AREA, POINT, SUN"),
        (f"light_presets.soft.lights=[{LIGHT.replace('energy=1.0', 'energy=nan')}]",
         "'light_presets.soft.lights[0].energy'", "finite"),
        (f"light_presets.soft.lights=[{LIGHT.replace(', size=1.0', '')}]",
         "'light_presets.soft.lights[0]'", "exactly the keys"),
        ("light_presets.soft={lights=[], glow=1}", "'light_presets.soft'", "one key, 'lights'"),
    ]
    # the message names the --set (its first 75 characters when it is long), the key and the problem
    cases = [Case(f"set {text}", BASE + _set(text),
                  (f"--set {text if len(text) <= 80 else text[:75] + ' ...'}:", key, words))
             for text, key, words in bad]
    cases.append(Case("set focal too short", BASE + _set("camera.fx=10.0", "camera.fy=10.0"),
                      ("--set camera.f", "'camera.fx' (10) is below 28.4444 px", "Blender camera")))
    cases += [
        Case("set without =", BASE + _set("cycles.samples"), ("--set", "not key=value")),
        Case("set empty key", BASE + _set("=4"), ("--set", "not key=value")),
        Case("set empty key part", BASE + _set("cycles..samples=4"), ("--set", "dotted key")),
        Case("set unprintable", BASE + _set("name=a\x1bb"), ("--set", "unprintable")),
    ]
    return cases


def _write(path: Path, data: bytes | str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data.encode() if isinstance(data, str) else data)


def toml_cases() -> list[Case]:
    """Render config files that are not usable: syntax, encoding, not a file, extends problems."""
    realy = str(CONFIG_DIR / "realy.toml")
    conf = ["--config", "{tmp}/conf/c.toml"]

    def file(text: str | bytes):
        return lambda tmp: _write(tmp / "conf" / "c.toml", text)

    def fifo(tmp: Path):
        (tmp / "conf").mkdir()
        os.mkfifo(tmp / "conf" / "c.toml")

    def loop(tmp: Path):
        _write(tmp / "conf" / "c.toml", 'extends = "d.toml"\n')
        _write(tmp / "conf" / "d.toml", 'extends = "c.toml"\n')

    ext = f'extends = "{realy}"\n'
    return [
        Case("toml syntax", conf + BASE, ("c.toml", "not valid TOML"), file(ext + "[camera\nfx = 3\n")),
        Case("toml duplicate key", conf + BASE, ("c.toml", "not valid TOML"), file(ext + "name = 'a'\nname = 'b'\n")),
        Case("toml not utf-8", conf + BASE, ("c.toml", "not UTF-8"), file(b"name = '\xff\xfe'\n")),
        Case("toml binary", conf + BASE, ("c.toml", "render config"), file(bytes(range(256)) * 4)),
        Case("toml empty", conf + BASE, ("c.toml", "missing keys"), file("")),
        Case("toml folder", ["--config", "{tmp}/conf"] + BASE, ("conf", "is a folder"),
             lambda tmp: (tmp / "conf").mkdir()),
        Case("toml fifo", conf + BASE, ("c.toml", "named pipe"), fifo),
        Case("toml missing", ["--config", "{tmp}/nope.toml"] + BASE, ("nope.toml", "render config not found")),
        Case("toml extends loop", conf + BASE, ("toml", "loops back"), loop),
        Case("toml extends number", conf + BASE, ("c.toml", "'extends'"), file("extends = 5\n")),
        Case("toml extends missing", conf + BASE, ("gone.toml", "not found"), file('extends = "gone.toml"\n')),
        Case("toml nan in file", conf + BASE, ("c.toml:", "'camera.cx'", "finite"),
             file(ext + "[camera]\ncx = nan\n")),
        Case("toml inf in file", conf + BASE, ("c.toml:", "'camera.fx'", "finite"),
             file(ext + "[camera]\nfx = inf\n")),
        Case("toml wrong array in file", conf + BASE, ("c.toml:", "'camera.forward'", "element 0"),
             file(ext + '[camera]\nforward = ["a", "b", "c"]\n')),
        Case("toml unknown key in file", conf + BASE, ("c.toml:", "unknown key 'camera.focal'"),
             file(ext + "[camera]\nfocal = 3.0\n")),
        Case("toml value for a table", conf + BASE, ("c.toml:", "key 'cycles' must be a table"),
             file(ext + "cycles = 3\n")),
        Case("unknown preset", ["--config", "fancy"] + BASE, ("unknown render preset 'fancy'", "realy")),
        Case("empty config name", ["--config", ""] + BASE, ("--config",)),
    ]


def out_cases() -> list[Case]:
    """``--out`` folders that must be refused before any work, and that nothing may be written to."""

    def other_owner(tmp: Path):
        _write(tmp / "theirs" / ".realy-output", "realy-build masks\n")
        _write(tmp / "theirs" / "regions.txt", "keep me")

    def unrelated(tmp: Path):
        _write(tmp / "data" / "notes.txt", "keep me")

    def fake_views_json(tmp: Path):  # a views.json beside other files is not an earlier render
        _write(tmp / "data" / "views.json", json.dumps({"views": [], "made_by": {}, "subject": "x"}))
        _write(tmp / "data" / "notes.txt", "keep me")

    def link(tmp: Path):
        os.symlink(tmp / "src", tmp / "link")

    def config_folder(tmp: Path):
        _write(tmp / "myconf" / "c.toml", f'extends = "{CONFIG_DIR / "realy.toml"}"\n')

    return [
        Case("out is the mesh folder", ["--mesh", "{mesh}", "--out", "{src}"],
             ("--out contains the input", "james.obj")),
        Case("out is the mesh file", ["--mesh", "{mesh}", "--out", "{mesh}"], ("--out exists and is a file",)),
        Case("out is the texture", ["--mesh", "{mesh}", "--out", "{src}/james.jpg"], ("--out exists and is a file",)),
        Case("out is dot", ["--mesh", "{mesh}", "--out", "."], ("--out contains the input",), chdir="src"),
        Case("out is dot elsewhere", ["--mesh", "{mesh}", "--out", "."], ("--out", "not an output of realy-render"),
             unrelated, chdir="data", out_exists=True),
        Case("out is the parent", ["--mesh", "{mesh}", "--out", "{tmp}"], ("--out contains the input",)),
        Case("out below a file", ["--mesh", "{mesh}", "--out", "{src}/james.obj.mtl/x"],
             ("--out cannot be made", "is a file")),
        Case("out unrelated folder", ["--mesh", "{mesh}", "--out", "{tmp}/data"],
             ("--out", "not an output of realy-render", ".realy-output"), unrelated, out_exists=True),
        Case("out fake views.json", ["--mesh", "{mesh}", "--out", "{tmp}/data"],
             ("--out", "not an output of realy-render"), fake_views_json, out_exists=True),
        Case("out another command's", ["--mesh", "{mesh}", "--out", "{tmp}/theirs"],
             ("--out holds the output of realy-build masks",), other_owner, out_exists=True),
        Case("out symlink to the mesh folder", ["--mesh", "{mesh}", "--out", "{tmp}/link"], ("--out",), link),
        Case("out holds the config", ["--mesh", "{mesh}", "--config", "{tmp}/myconf/c.toml", "--out", "{tmp}/myconf"],
             ("--out contains the input", "c.toml"), config_folder),
        Case("out read-only folder", ["--mesh", "{mesh}", "--out", "/proc/realy-render-test"],
             ("--out", "cannot write in /proc")),
        Case("out under a read-only folder", ["--mesh", "{mesh}", "--out", "/proc/self/realy/x"],
             ("--out", "/proc")),
    ]


def mesh_cases() -> list[Case]:
    """``--mesh`` and the files it names: missing, not a regular file, not a mesh, broken."""
    james = ANCHOR / "james.obj"

    def copy(tmp: Path, dest: str = "case"):
        for name in JAMES:
            _write(tmp / dest / name, (ANCHOR / name).read_bytes())

    def obj(text: str, name: str = "bad.obj"):
        return lambda tmp: _write(tmp / "case" / name, text)

    def fifo(tmp: Path):
        (tmp / "case").mkdir()
        os.mkfifo(tmp / "case" / "m.obj")

    def loop(tmp: Path):
        (tmp / "case").mkdir()
        os.symlink(tmp / "case" / "b.obj", tmp / "case" / "a.obj")
        os.symlink(tmp / "case" / "a.obj", tmp / "case" / "b.obj")

    def broken_link(tmp: Path):
        (tmp / "case").mkdir()
        os.symlink(tmp / "case" / "gone.obj", tmp / "case" / "l.obj")

    def no_mtl(tmp: Path):
        copy(tmp)
        (tmp / "case" / "james.obj.mtl").unlink()

    def mtl_folder(tmp: Path):
        no_mtl(tmp)
        (tmp / "case" / "james.obj.mtl").mkdir()

    def no_texture(tmp: Path):
        copy(tmp)
        (tmp / "case" / "james.jpg").unlink()

    def texture_folder(tmp: Path):
        no_texture(tmp)
        (tmp / "case" / "james.jpg").mkdir()

    def bad_texture(tmp: Path):
        copy(tmp)
        (tmp / "case" / "james.jpg").write_bytes(b"not a jpeg at all")

    def no_uv(tmp: Path):
        copy(tmp)
        text = (tmp / "case" / "james.obj").read_text()
        lines = [ln for ln in text.splitlines() if not ln.startswith("vt ")]
        lines = [" ".join(["f"] + [t.split("/")[0] for t in ln.split()[1:]]) if ln.startswith("f ") else ln
                 for ln in lines]
        (tmp / "case" / "james.obj").write_text("\n".join(lines) + "\n")

    def hidden_stem(tmp: Path):
        _write(tmp / "case" / ".scan.obj", james.read_bytes().replace(b"mtllib", b"# mtllib"))

    tri = "v 0 0 0\nv 1 0 0\nv 0 1 0\n"
    m = ["--out", "{out}", "--quiet"]
    return [
        Case("mesh missing", ["--mesh", "{tmp}/nope.obj"] + m, ("subject nope:", "nope.obj: mesh not found")),
        Case("mesh is a folder", ["--mesh", "{tmp}/case"] + m, ("case: mesh is a folder",),
             lambda tmp: (tmp / "case").mkdir()),
        Case("mesh is a FIFO", ["--mesh", "{tmp}/case/m.obj"] + m, ("m.obj: mesh is a named pipe",), fifo),
        Case("mesh link loop", ["--mesh", "{tmp}/case/a.obj"] + m, ("a.obj: mesh is a symbolic link loop",), loop),
        Case("mesh broken link", ["--mesh", "{tmp}/case/l.obj"] + m, ("l.obj: mesh is a broken symbolic link",),
             broken_link),
        Case("mesh format", ["--mesh", "{tmp}/case/m.stl"] + m, ("m.stl", "unsupported mesh format '.stl'"),
             obj(tri, "m.stl")),
        Case("mesh empty OBJ", ["--mesh", "{tmp}/case/bad.obj"] + m, ("bad.obj",), obj("# nothing\n")),
        Case("mesh garbage OBJ", ["--mesh", "{tmp}/case/bad.obj"] + m, ("bad.obj",),
             obj("v a b c\nv 1 2\nf 1 2 9\n")),
        Case("mesh binary OBJ", ["--mesh", "{tmp}/case/bad.obj"] + m, ("bad.obj",), obj("\x00\x01\x02" * 100)),
        Case("mesh NaN vertex", ["--mesh", "{tmp}/case/bad.obj"] + m, ("bad.obj", "NaN"),
             obj("v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n")),
        Case("mesh no faces", ["--mesh", "{tmp}/case/bad.obj"] + m, ("bad.obj",), obj(tri)),
        Case("mesh at one point", ["--mesh", "{tmp}/case/bad.obj"] + m, ("bad.obj",),
             obj("v 1 1 1\nv 1 1 1\nv 1 1 1\nf 1 2 3\n")),
        Case("mesh face past the end", ["--mesh", "{tmp}/case/bad.obj"] + m, ("bad.obj",), obj(tri + "f 1 2 7\n")),
        Case("mesh bad PLY", ["--mesh", "{tmp}/case/bad.ply"] + m, ("bad.ply",),
             obj("ply\nformat nonsense\n", "bad.ply")),
        Case("mtl missing", ["--mesh", "{tmp}/case/james.obj"] + m, ("james.obj.mtl", "material library", "not found"),
             no_mtl),
        Case("mtl is a folder", ["--mesh", "{tmp}/case/james.obj"] + m, ("james.obj.mtl", "is a folder"), mtl_folder),
        Case("texture missing", ["--mesh", "{tmp}/case/james.obj"] + m, ("james.jpg", "texture", "not found"),
             no_texture),
        Case("texture is a folder", ["--mesh", "{tmp}/case/james.obj"] + m, ("james.jpg", "texture is a folder"),
             texture_folder),
        Case("texture unreadable", ["--mesh", "{tmp}/case/james.obj"] + m, ("james.jpg", "cannot read the texture"),
             bad_texture),
        Case("texture without UVs", ["--mesh", "{tmp}/case/james.obj"] + m, ("james.obj", "no UV coordinates"), no_uv),
        Case("hidden mesh name", ["--mesh", "{tmp}/case/.scan.obj"] + m, (".scan.obj", "--subject"), hidden_stem),
    ]


def flag_cases() -> list[Case]:
    """``--seed``, ``--subject`` and the flags: refused by the parser or before any file is read."""
    return [
        Case("seed negative", BASE + ["--seed", "-1"], ("--seed", "in [0,", "got -1")),
        Case("seed text", BASE + ["--seed", "abc"], ("--seed", "whole number")),
        Case("seed fraction", BASE + ["--seed", "1.5"], ("--seed", "whole number")),
        Case("seed nan", BASE + ["--seed", "nan"], ("--seed", "whole number")),
        Case("seed huge", BASE + ["--seed", str(2 ** 70)], ("--seed", "in [0,")),
        Case("subject dotdot", BASE + ["--subject", ".."], ("--subject", "'..'")),
        Case("subject dot", BASE + ["--subject", "."], ("--subject", "'.'")),
        Case("subject empty", BASE + ["--subject", ""], ("--subject", "empty")),
        Case("subject path", BASE + ["--subject", "../x"], ("--subject", "path separator")),
        Case("subject newline", BASE + ["--subject", "a\nb"], ("--subject", "unprintable")),
        Case("subject hidden", BASE + ["--subject", ".x"], ("--subject", "starts with '.'")),
        Case("subject too long", BASE + ["--subject", "s" * 300], ("--subject", "bytes long")),
        Case("no --out", ["--mesh", "{mesh}"], ("the following arguments are required: --out",)),
        Case("no --mesh", ["--out", "{out}"], ("the following arguments are required: --mesh",)),
        Case("unknown flag", BASE + ["--bogus"], ("unrecognized arguments: --bogus",)),
    ]


CASES = config_cases() + toml_cases() + out_cases() + mesh_cases() + flag_cases()


def test_corpus_size():
    assert len(CASES) >= 20 and len({c.name for c in CASES}) == len(CASES)
    print(f"\nrealy-render malformed corpus: {len(CASES)} cases (config/--set {len(config_cases())}, "
          f"TOML files {len(toml_cases())}, --out {len(out_cases())}, --mesh {len(mesh_cases())}, "
          f"flags {len(flag_cases())})")


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    if not (ANCHOR / "james.obj").is_file():
        pytest.skip(f"menpo3d sample data not found in the shared anchors ({ANCHOR})")
    pytest.importorskip("bpy")
    return ANCHOR


def _tree(root: Path) -> dict[str, str]:
    """Every entry below ``root`` (links not followed) -> sha256 of a regular file, or its kind."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            rel = str(p.relative_to(root))
            if p.is_symlink():
                out[rel] = "link -> " + os.readlink(p)
            elif p.is_fifo():
                out[rel] = "fifo"
            elif p.is_dir():
                out[rel] = "dir"
            else:
                out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def _fill(text: str, fill: dict) -> str:
    for k, v in fill.items():
        text = text.replace("{" + k + "}", v)
    return text


def run_main(argv: list[str]) -> tuple[int, str]:
    from realy_build.rendering.cli import main

    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        code = main(argv)
    return code, err.getvalue()


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_malformed_input(case: Case, pristine: Path, tmp_path: Path, monkeypatch):
    tmp = tmp_path
    for name in JAMES:  # the good input, in a folder of its own: {mesh} is {src}/james.obj
        _write(tmp / "src" / name, (pristine / name).read_bytes())
    if case.setup is not None:
        case.setup(tmp)
    if case.chdir:
        monkeypatch.chdir(tmp / case.chdir)
    out = tmp / "out" / "james"
    fill = {"mesh": str(tmp / "src" / "james.obj"), "out": str(out), "src": str(tmp / "src"), "tmp": str(tmp)}
    argv = [_fill(a, fill) for a in case.argv]
    before = _tree(tmp)

    code, err = run_main(argv)

    lines = err.strip().splitlines()
    assert code == 2, (case.name, code, err)
    assert len(lines) == 1 and lines[0].startswith("realy-render: error: "), err
    assert "Traceback" not in err
    for word in case.words:
        assert _fill(word, fill) in lines[0], (case.name, word, lines[0])
    after = _tree(tmp)
    assert after == before, f"{case.name}: files changed: " + str(
        sorted(set(before.items()) ^ set(after.items()))[:6])
    assert not out.exists() and not (tmp / "out").exists()


# ------------------------------------------------------------------------------------------ config

def test_config_valid_oddities(tmp_path):
    """A BOM (Windows editors), CRLF line ends, an integer where a number goes and a whole float
    where a count goes are all read as meant; values are named by the file that set them."""
    realy = (CONFIG_DIR / "realy.toml").read_text()
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf" + realy.replace("\n", "\r\n").replace("fx = 2500.0", "fx = 2500")
                     .replace("width = 1024", "width = 1024.0").encode())
    cfg = load_config(path)
    assert cfg["camera"]["fx"] == 2500.0 and isinstance(cfg["camera"]["fx"], float)
    assert cfg["image"]["width"] == 1024 and isinstance(cfg["image"]["width"], int)
    assert cfg == {**load_config("realy"), "source": str(path)}
    child = tmp_path / "child.toml"
    child.write_text(f'extends = "{path.name}"\n[camera]\ncx = 500.0\n')
    cfg = load_config(child, ["cycles.samples=8"])
    assert cfg.origin["camera.cx"] == str(child) and cfg.origin["camera.fx"] == str(path)
    assert cfg.origin["cycles.samples"] == "--set cycles.samples=8" and cfg.files == (path, child)
    with pytest.raises(UsageError, match=r"^--set camera\.fx=2400\.0: key 'camera\.fy' \(2500\) must equal"):
        check_camera(load_config(child, ["camera.fx=2400.0"]))
    with pytest.raises(UsageError, match=r"child\.toml: key 'camera\.cx' \(500\) is outside the image"):
        check_camera(load_config(child, ["image.width=256"]) | {})  # a plain dict: its source is named


# ------------------------------------------------------------------------------------ output folders

def _tiny(mesh: Path, out: Path, *extra: str) -> tuple[int, str]:
    return run_main(["--mesh", str(mesh), "--out", str(out), "--quiet", *_set(*TINY), *extra])


def test_earlier_outputs_are_replaced_and_nothing_else(pristine, tmp_path):
    """``--out`` an earlier output of realy-render (with the marker, or one written before the
    marker existed) or an empty folder is replaced; the marker is in the output; the inputs and
    the folder's neighbours are untouched, no staging is left."""
    src = tmp_path / "src"
    for name in JAMES:
        _write(src / name, (pristine / name).read_bytes())
    inputs = _tree(src)
    out = tmp_path / "renders" / "james"
    _write(tmp_path / "renders" / "neighbour.txt", "keep")
    code, err = _tiny(src / "james.obj", out)
    assert code == 0, err
    assert (out / ".realy-output").read_text() == "realy-render\n"
    first = sorted(p.name for p in out.iterdir())
    assert first == [".realy-output", "view_00_camera.json", "view_00_depth.exr", "view_00_light.json",
                     "view_00_mask.png", "view_00_rgb.png", "views.json"]
    code, err = _tiny(src / "james.obj", out, "--seed", "3")  # the marked output: replaced
    assert code == 0, err
    assert json.loads((out / "views.json").read_text())["seed"] == 3
    (out / ".realy-output").unlink()  # an output of an earlier version, without the marker
    code, err = _tiny(src / "james.obj", out, "--seed", "4")
    assert code == 0, err
    assert json.loads((out / "views.json").read_text())["seed"] == 4 and (out / ".realy-output").is_file()
    empty = tmp_path / "empty"
    empty.mkdir()
    assert _tiny(src / "james.obj", empty)[0] == 0 and (empty / "views.json").is_file()
    assert sorted(p.name for p in (tmp_path / "renders").iterdir()) == ["james", "neighbour.txt"]
    assert _tree(src) == inputs


# ------------------------------------------------------------- a Blender without OpenImageDenoise

BLENDER = Path("/usr/bin/blender")
#: The frontal view at PROXY_SIZE px (REALY's field of view: fx = 2500 * size / 1024), the
#: preset's samples otherwise; small enough for a test, and its noise per pixel is no lower than
#: at 1024 px (a pixel covers more of the texture), so the check errs on the strict side.
PROXY_SIZE = 256


def _psnr_fg(a, b, mask) -> float:
    d = a.astype(np.float64)[mask] - b.astype(np.float64)[mask]
    return 10 * np.log10(255.0 ** 2 / max(float(np.mean(d * d)), 1e-12))


def _blender_render(mesh: Path, out: Path, seed: int, *overrides: str) -> str:
    f = 2500.0 * PROXY_SIZE / 1024
    size = [f"image.width={PROXY_SIZE}", f"image.height={PROXY_SIZE}", f"camera.fx={f}", f"camera.fy={f}",
            f"camera.cx={PROXY_SIZE / 2}", f"camera.cy={PROXY_SIZE / 2}", "views.random=0", "output.crop_size=0",
            f"cycles.seed={seed}"]
    run = subprocess.run([str(BLENDER), "-b", "--factory-startup", "-P", str(Path(__file__).resolve().parents[1] /
                          "realy_build" / "render.py"), "--", "--mesh", str(mesh), "--config", "realy", "--quiet",
                          "--out", str(out), *_set(*size, *overrides)], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    return run.stderr


def test_blender_without_openimagedenoise_keeps_the_preset_quality(pristine, tmp_path):
    """Debian's Blender 3.4 has no OpenImageDenoise: the preset's 4 denoised samples become
    ``cycles.without_denoiser``'s samples, views.json records it and one warning line says so.
    Quality: two renders with independent noise (Cycles seeds 0 and 1) differ by twice the noise
    of one, so their foreground PSNR + 3.01 dB is each one's PSNR against the noise-free image;
    it must reach the preset's 40 dB. The old behaviour (4 samples, no denoising) fails the same
    check by far (the check can fail)."""
    from realy_build.core.png import read_png

    if not BLENDER.is_file():
        pytest.skip("no /usr/bin/blender (Debian's Blender 3.4: scripts/setup.sh installs it)")
    mesh = pristine / "james.obj"
    fallback = load_config("realy")["cycles"]["without_denoiser"]
    images, records = [], []
    for seed in (0, 1):
        err = _blender_render(mesh, tmp_path / f"fb{seed}", seed)
        doc = json.loads((tmp_path / f"fb{seed}" / "views.json").read_text())
        if not doc["blender"].startswith("3."):
            pytest.skip(f"/usr/bin/blender is {doc['blender']}, not Debian's 3.4")
        records.append(doc["cycles"])
        warnings = [ln for ln in err.splitlines() if ln.startswith("realy-render: warning:")]
        assert len(warnings) == 1 and "no OpenImageDenoise" in warnings[0] and \
            f"rendering {fallback['samples']} samples" in warnings[0], err[-2000:]
        images.append(read_png(tmp_path / f"fb{seed}" / "view_00_rgb.png"))
    cyc = records[0]
    assert cyc["denoise"] is False and cyc["denoiser_missing"] is True
    assert cyc["samples"] == fallback["samples"] and cyc["samples_requested"] == 4
    assert cyc["adaptive_threshold"] == fallback["adaptive_threshold"] and "OpenImageDenoise" in cyc["quality_fallback"]
    mask = read_png(tmp_path / "fb0" / "view_00_mask.png") > 0
    quality = _psnr_fg(images[0], images[1], mask) + 10 * np.log10(2)
    old = []
    for seed in (0, 1):
        _blender_render(mesh, tmp_path / f"old{seed}", seed, "cycles.denoise=false")
        old.append(read_png(tmp_path / f"old{seed}" / "view_00_rgb.png"))
    before = _psnr_fg(old[0], old[1], mask) + 10 * np.log10(2)
    print(f"\nBlender 3.4 at {PROXY_SIZE} px, foreground PSNR against the noise-free image (two seeds): "
          f"{fallback['samples']} samples without denoising {quality:.2f} dB; 4 samples (before) {before:.2f} dB")
    assert quality >= 40.0
    assert before < 35.0
