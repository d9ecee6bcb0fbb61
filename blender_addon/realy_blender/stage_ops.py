"""Run the suite's stages from Blender: ``realy.run_stage(stage=..., out=...)`` and ``realy.cancel_stage``.

Each stage is one command of the user's realy-suite environment (the add-on preference, else
``$REALY_SUITE_ENV``), run as a subprocess: ``realy-build synth|align|wrap|masks``, ``realy-render``
and ``realy-eval``. Blender's own Python never imports the stages (they need scipy, trimesh, a
detector); the commands check their arguments, write atomically and end with one line on
standard error, so the add-on only maps the scene onto arguments and the results back:

========  ===========================================  ==========================================
stage     inputs from the scene                        result loaded back
========  ===========================================  ==========================================
SYNTH     (none: template, ``subjects``, ``seed``)     the benchmark's first subject
ALIGN     the active object's file (a raw scan), its   ``aligned.obj``
          keypoints as ``--init-landmarks`` if placed
WRAP      the active object's file (an aligned scan)   ``retopo.obj`` (S_L)
          and its keypoints (or its subject's
          ``REALY_HIFI3D_keypoints`` object)
MASKS     a wrap result (its S_L and its scan), or     the subject's regions and keypoints
          the active scan with ``retopo``
RENDER    the active object's file                     the ``views.json`` cameras
EVALUATE  ``benchmark`` (else the active region's),    the error maps on the subject's regions
          ``predictions`` (else BENCHMARK/predictions)
========  ===========================================  ==========================================

With a window, the operator is modal: a window-manager timer polls the process (its standard
error is read by a thread), Blender stays responsive, the progress ("k/n" of the command's
progress lines) shows in the status bar and in ``scene.realy.stage_status``/``stage_progress``,
and Esc or ``realy.cancel_stage`` stops the command with SIGTERM (the commands then remove what
they had staged). In background mode (``blender -b``, the bpy module: no timers, no modal
handlers) the command runs to completion before the operator returns. Either way a failure is
the command's own one-line error as an ERROR report (a RuntimeError for ``bpy.ops`` callers) and
leaves the scene as it was. :func:`run_command` runs a command for other operators (blocking).
"""

from __future__ import annotations

import atexit
import codecs
import os
import re
import signal
import subprocess
import tempfile
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, StringProperty

from . import import_ops, meshdata, prefs
from .realy_build.core.errors import InputError, printable
from .realy_build.core.guard import check_input_dir, check_input_file
from .realy_build.core.keypoints import N_IBUG, format_points
from .realy_build.core.layout import GROUND_TRUTH_DIR, KEYPOINT_DIR, METRICAL_SCALE_FILE, REGION_DIR, REGIONS
from .realy_build.core.scales import read_scales

STAGES = (
    ("SYNTH", "Synth", "Make a synthetic benchmark with exact ground truth (realy-build synth)"),
    ("ALIGN", "Align", "Rescale and pose the active raw scan into the template's frame (realy-build align)"),
    ("WRAP", "Wrap", "Wrap the template onto the active aligned scan, its keypoints as landmarks (realy-build wrap)"),
    ("MASKS", "Masks", "Carry the template's regions from S_L to the scan: REALY's layout (realy-build masks)"),
    ("RENDER", "Render", "Render the active object's file: views, depth and cameras (realy-render)"),
    ("EVALUATE", "Evaluate", "Evaluate predictions on a benchmark: per-region errors and error maps (realy-eval)"),
)
#: How often the modal operator looks at the process (seconds).
POLL_SECONDS = 0.2
#: After SIGTERM, how long a command has to clean up before it is killed (seconds).
STOP_GRACE_SECONDS = 20.0
#: Standard error lines kept per command (its one-line error is among the last ones).
KEPT_LINES = 400
#: The suite's command names (messages of ``realy-build`` start with ``realy-build <subcommand>:``).
COMMANDS = ("realy-build", "realy-render", "realy-eval")

# "k/n" of a progress line: tqdm's "| 3/10 [", realy-render's "(3/10)", align's "[3/10]"
_PROGRESS = re.compile(r"(?:^|[\s\[(|])(\d+)/(\d+)(?=[\s\])|:]|$)")
_LINE = re.compile(r"([^\r\n]*)(\r\n|\n|\r)")


# ------------------------------------------------------------------------------------ processes

def child_environment() -> dict:
    """Blender's environment for a command of the user's environment, without what would make
    that environment's Python read Blender's (PYTHONHOME, PYTHONPATH); output unbuffered."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONHOME", "PYTHONPATH", "PYTHONSTARTUP")}
    env["PYTHONUNBUFFERED"] = "1"
    return env


def command_name(argv: list[str]) -> str:
    """What a command's messages start with: ``realy-build synth``, ``realy-render``, ..."""
    name = Path(argv[0]).name.removesuffix(".exe")
    return f"{name} {argv[1]}" if name == "realy-build" and len(argv) > 1 and not argv[1].startswith("-") else name


class Process:
    """A running command: its standard error read line by line in a thread (progress, the last
    lines), its standard output collected in another. Never touches bpy (threads)."""

    def __init__(self, argv: list[str]):
        self.argv = [str(a) for a in argv]
        self.name = command_name(self.argv)
        self.lines: deque[str] = deque(maxlen=KEPT_LINES)
        self.current = ""  # the latest piece of standard error (a tqdm bar redraws itself with \r)
        self.progress: float | None = None
        self.cancelled = False
        self._stopped_at: float | None = None
        self._stdout: list[bytes] = []
        self._lock = threading.Lock()
        try:
            self.process = subprocess.Popen(self.argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                            stderr=subprocess.PIPE, env=child_environment(), close_fds=True)
        except OSError as exc:
            raise InputError(f"cannot run {self.argv[0]} ({exc.strerror or exc})") from None
        self.started = time.monotonic()
        self._threads = [threading.Thread(target=self._read_stderr, daemon=True, name="realy-stage-stderr"),
                         threading.Thread(target=self._read_stdout, daemon=True, name="realy-stage-stdout")]
        for t in self._threads:
            t.start()

    # -- readers (threads)
    def _read_stdout(self) -> None:
        stream = self.process.stdout
        while True:
            chunk = stream.read1(1 << 16)
            if not chunk:
                break
            self._stdout.append(chunk)

    def _read_stderr(self) -> None:
        decoder = codecs.getincrementaldecoder("utf-8")("replace")
        stream = self.process.stderr
        tail = ""
        while True:
            chunk = stream.read1(1 << 16)
            tail += decoder.decode(chunk, final=not chunk)
            end = 0
            for m in _LINE.finditer(tail):
                self._piece(m.group(1), complete=m.group(2) != "\r")
                end = m.end()
            tail = tail[end:]
            if not chunk:
                break
        if tail:
            self._piece(tail, complete=True)

    def _piece(self, text: str, complete: bool) -> None:
        text = printable(text.strip())
        if not text:
            return
        with self._lock:
            if complete:
                self.lines.append(text)
            self.current = text
            for m in reversed(list(_PROGRESS.finditer(text))):
                k, n = int(m.group(1)), int(m.group(2))
                if 0 < n and k <= n:
                    self.progress = k / n
                    break

    # -- the main thread
    def poll(self) -> int | None:
        code = self.process.poll()
        if code is None and self._stopped_at is not None \
                and time.monotonic() - self._stopped_at > STOP_GRACE_SECONDS:
            self.process.kill()
        return code

    def status(self) -> tuple[str, float | None]:
        with self._lock:
            return self.current, self.progress

    def stop(self) -> None:
        """SIGTERM (the commands remove what they staged and exit 143); killed if it lingers."""
        self.cancelled = True
        if self.process.poll() is None:
            self._stopped_at = time.monotonic()
            try:
                self.process.send_signal(signal.SIGTERM)
            except OSError:
                pass

    def wait(self, timeout: float | None = None) -> int:
        """Wait for the end (``subprocess.TimeoutExpired`` after ``timeout``); Ctrl-C stops it."""
        try:
            code = self.process.wait(timeout)
        except KeyboardInterrupt:
            self.stop()
            self.process.wait(STOP_GRACE_SECONDS)
            raise
        self.join()
        return code

    def join(self) -> None:
        for t in self._threads:
            t.join(5.0)  # a grandchild still holding the pipes must not hang Blender

    @property
    def stdout(self) -> str:
        return b"".join(self._stdout).decode("utf-8", "replace")

    def warnings(self) -> list[str]:
        with self._lock:
            return [ln for ln in self.lines if ln.startswith(f"{self.name}: warning:")]

    def error_line(self, code: int) -> str:
        """The command's one-line error: its last line that says so, else what is known."""
        with self._lock:
            lines = list(self.lines)
        names = "|".join(re.escape(n) for n in dict.fromkeys((self.name.split()[0], *COMMANDS)))
        said = re.compile(rf"^(?:{names})(?: \S+)?: (?:error:|stopped|interrupted|\[\d+/\d+\] FAILED)")
        for line in reversed(lines):
            if said.match(line):
                return line
        if code < 0:
            return f"{self.name}: ended by signal {-code}" + (f" (last said: {lines[-1][:200]})" if lines else "")
        return f"{self.name}: failed (exit code {code})" + (f": {lines[-1][:200]}" if lines else "")


def _resolve(argv: list[str]) -> list[str]:
    argv = [str(a) for a in argv]
    if argv and os.sep not in argv[0] and (os.altsep is None or os.altsep not in argv[0]):
        argv[0] = str(prefs.command_path(argv[0]))
    return argv


def run_command(args: list[str], timeout: float = 600.0) -> str:
    """Run a command to its end and return its standard output (blocking; for operators whose
    command takes seconds). ``args[0]`` is a path or a command name of the user's environment
    (``realy-build``: :func:`prefs.command_path`). A failure raises :class:`InputError` holding
    the command's one-line error; past ``timeout`` seconds the command is stopped (SIGTERM)."""
    proc = Process(_resolve(args))
    try:
        code = proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.stop()
        try:
            proc.wait(STOP_GRACE_SECONDS)
        except subprocess.TimeoutExpired:
            proc.process.kill()
        raise InputError(f"{proc.name}: did not finish within {timeout:g} s, stopped") from None
    if code != 0:
        raise InputError(proc.error_line(code))
    return proc.stdout


# -------------------------------------------------------------------------------------- plans

@dataclass
class Plan:
    """A stage as a command line, the folder it writes, and what to load back when it succeeded."""

    stage: str
    argv: list[str]
    out: Path
    load: object  # (context) -> str, what was loaded
    ok_codes: tuple[int, ...] = (0,)
    notes: dict = field(default_factory=dict)  # exit code -> a warning to show (wrap's 3: flagged)
    temp: tempfile.TemporaryDirectory | None = None

    def cleanup(self) -> None:
        if self.temp is not None:
            self.temp.cleanup()
            self.temp = None


def _path(value: str) -> Path:
    return Path(os.path.abspath(os.path.expanduser(bpy.path.abspath(value))))


def _source(obj, doing: str) -> Path:
    src = obj.get("realy_source")
    if not src:
        raise InputError(f"cannot {doing}: the active object {obj.name!r} was not imported from a file (import it "
                         "with Import Mesh (REALY): the stage reads the file)")
    return check_input_file(Path(src), f"the active object's file ({obj.name})", usage=False)


def _subject_of(obj, path: Path | None) -> str | None:
    if obj is not None and obj.get("realy_subject"):
        return str(obj["realy_subject"])
    if path is None:
        return None
    if path.parent.parent.name in (GROUND_TRUTH_DIR, REGION_DIR):
        return path.parent.name
    return None


def _placed_keypoints(obj):
    """The object's keypoints (S, 3) when every slot is placed, else None."""
    if obj is None or "realy_kp_tri" not in obj:
        return None
    tri, _w, xyz = meshdata.keypoints_of(obj)
    return xyz if len(tri) >= N_IBUG and (tri >= 0).all() else None


def _subject_keypoint_file(context, subject: str | None) -> Path | None:
    """The REALY_HIFI3D_keypoints/<id>.obj of an imported subject in the scene."""
    if not subject:
        return None
    for other in context.scene.objects:
        src = other.get("realy_source")
        if other.get("realy_subject") == subject and src and Path(src).parent.name == KEYPOINT_DIR:
            if Path(src).is_file():
                return Path(src)
    return None


def _benchmark_of(path: Path) -> Path | None:
    if path.parent.name == KEYPOINT_DIR:
        return path.parent.parent
    if path.parent.parent.name in (REGION_DIR, GROUND_TRUTH_DIR):
        return path.parents[2]
    return None


class REALY_OT_run_stage(bpy.types.Operator):
    """Run a stage of REALY Suite (a command of the realy-suite environment) and load its result into the scene"""

    bl_idname = "realy.run_stage"
    bl_label = "Run REALY Stage"
    bl_options = {"REGISTER"}

    stage: EnumProperty(name="Stage", items=STAGES, default="SYNTH")
    out: StringProperty(name="Output folder", subtype="DIR_PATH", options={"SKIP_SAVE"},
                        description="The folder the stage writes (empty: the scene's REALY output folder)")
    # synth
    subjects: IntProperty(name="Subjects", default=2, min=1, soft_max=50, description="Synth: number of subjects")
    seed: IntProperty(name="Seed", default=0, min=0, description="Synth and render: random seed")
    density: IntProperty(name="Density", default=0, min=0, soft_max=6,
                         description="Synth: split each face edge into this many segments (0: the command's default)")
    predictions: BoolProperty(name="Sample predictions", default=False,
                              description="Synth: also write sample predictions into OUT/predictions")
    # the template (synth, align, wrap, masks; evaluate's topology)
    template: StringProperty(name="Template", default="hifi3d",
                             description="'hifi3d' (needs REALY's data folder), 'menpo3d' or a template OBJ/PLY path")
    template_keypoints: StringProperty(name="Template keypoints", subtype="FILE_PATH",
                                       description="The template's keypoints (empty: its own)")
    template_masks: StringProperty(name="Template masks", subtype="DIR_PATH",
                                   description="The template's region masks folder (empty: generated)")
    realy_data: StringProperty(name="REALY data", subtype="DIR_PATH",
                               description="REALY's data/ folder (empty: the scene's, else $REALY_DATA)")
    subject: StringProperty(name="Subject", description="Subject id (empty: the active object's)",
                            options={"SKIP_SAVE"})
    # align
    detector: EnumProperty(name="Detector", items=(("mediapipe", "MediaPipe", ""), ("dlib", "dlib", "")),
                           default="mediapipe", description="Align: 2D landmark detector")
    # wrap
    mm_per_unit: FloatProperty(name="mm per unit", default=0.0, min=0.0, options={"SKIP_SAVE"},
                               description="Wrap: millimetres per scan unit (0: the benchmark's metrical scale for a "
                                           "ground_truth/<id>/ scan, else the command's default)")
    # masks
    retopo: StringProperty(name="S_L", subtype="FILE_PATH", options={"SKIP_SAVE"},
                           description="Masks: the wrap's retopo.obj (empty: the active wrap result's)")
    # render
    config: StringProperty(name="Config", default="preview",
                           description="Render: preset (preview, realy) or a TOML path")
    overrides: StringProperty(name="Overrides", default="",
                              description="Render: config overrides KEY=VALUE separated by ';', "
                                          "e.g. cycles.samples=4; views.random=1")
    # evaluate
    benchmark: StringProperty(name="Benchmark", subtype="DIR_PATH", options={"SKIP_SAVE"},
                              description="Evaluate: the benchmark folder (empty: the active region's)")
    prediction_dir: StringProperty(name="Predictions", subtype="DIR_PATH", options={"SKIP_SAVE"},
                                   description="Evaluate: the predictions folder (empty: BENCHMARK/predictions)")

    # ------------------------------------------------------------------------------ plans
    def _out(self, context) -> Path:
        value = self.out or context.scene.realy.stage_out
        if not value.strip():
            raise InputError("choose an output folder for the stage (out=, or the REALY panel's output folder)")
        return _path(value)

    def _realy_data(self, context) -> str | None:
        value = self.realy_data or context.scene.realy.realy_data or os.environ.get("REALY_DATA", "")
        return str(_path(value)) if value.strip() else None

    def _template_args(self, context, masks_flag: str) -> list[str]:
        t = self.template.strip() or "hifi3d"
        args = ["--template", t if t.lower() in ("hifi3d", "menpo3d") else str(_path(t))]
        data = self._realy_data(context)
        if t.lower() == "hifi3d" and data:
            args += ["--realy-data", data]
        if self.template_keypoints:
            args += ["--template-keypoints", str(_path(self.template_keypoints))]
        if self.template_masks:
            args += [masks_flag, str(_path(self.template_masks))]
        return args

    def plan(self, context) -> Plan:
        """The command line for this stage and the scene, or a one-line InputError (nothing done)."""
        stage = self.stage
        command = str(prefs.command_path({"RENDER": "realy-render", "EVALUATE": "realy-eval"}.get(stage,
                                                                                                  "realy-build")))
        out = self._out(context)
        return getattr(self, f"_plan_{stage.lower()}")(context, command, out)

    def _plan_synth(self, context, command, out) -> Plan:
        argv = [command, "synth", "--out", str(out), "-n", str(self.subjects), "--seed", str(self.seed),
                *self._template_args(context, "--masks")]
        if self.density:
            argv += ["--density", str(self.density)]
        if self.predictions:
            argv += ["--predictions", str(out / "predictions")]

        def load(ctx) -> str:
            ids = import_ops.subject_ids(out)
            import_ops.add_subject(ctx, import_ops.read_subject(out, ids[0]))
            return f"subject {ids[0]} of {len(ids)} imported from {out}"
        return Plan("SYNTH", argv, out, load)

    def _plan_align(self, context, command, out) -> Plan:
        obj = meshdata.active_mesh(context, "align a scan")
        scan = _source(obj, "align a scan")
        argv = [command, "align", "--scan", str(scan), "--out", str(out), "--detector", self.detector,
                *self._template_args(context, "--template-masks")]
        plan = Plan("ALIGN", argv, out, None)
        points = _placed_keypoints(obj)
        if points is not None:
            plan.temp = tempfile.TemporaryDirectory(prefix="realy-stage-")
            lm = Path(plan.temp.name) / "init_landmarks.txt"
            lm.write_text(format_points(points), encoding="utf-8")
            argv += ["--init-landmarks", str(lm)]
        subject = _subject_of(obj, scan) or scan.stem

        def load(ctx) -> str:
            res = import_ops.import_mesh_file(ctx, out / "aligned.obj", f"{subject} aligned")
            res["realy_subject"] = subject
            return f"{res.name} imported"
        plan.load = load
        return plan

    def _plan_wrap(self, context, command, out) -> Plan:
        obj = meshdata.active_mesh(context, "wrap a scan")
        scan = _source(obj, "wrap a scan")
        subject = self.subject or _subject_of(obj, scan)
        argv = [command, "wrap", "--scan", str(scan), "--out", str(out),
                *self._template_args(context, "--template-masks")]
        if subject:
            argv += ["--subject", subject]
        mm = self.mm_per_unit or self._metrical_scale(scan, subject)
        if mm:
            argv += ["--mm-per-unit", repr(float(mm))]
        plan = Plan("WRAP", argv, out, None, ok_codes=(0, 3),
                    notes={3: "the wrap is FLAGGED: its error is above the threshold (see wrap_report.json)"})
        points = _placed_keypoints(obj)
        if points is not None:
            plan.temp = tempfile.TemporaryDirectory(prefix="realy-stage-")
            lm = Path(plan.temp.name) / "scan_landmarks.txt"
            lm.write_text(format_points(points), encoding="utf-8")
        else:
            lm = _subject_keypoint_file(context, subject)
            if lm is None:
                tri = meshdata.keypoints_of(obj)[0]
                raise InputError(f"cannot wrap {obj.name!r}: the wrap needs the scan's landmarks, and "
                                 f"{int((tri < 0).sum())} of its {len(tri)} keypoint slots are empty (place or load "
                                 "them, or import the subject with its REALY_HIFI3D_keypoints)")
        argv += ["--scan-landmarks", str(lm)]
        name = subject or scan.stem

        def load(ctx) -> str:
            res = import_ops.import_mesh_file(ctx, out / "retopo.obj", f"{name} retopo")
            res["realy_wrap_scan"] = str(scan)
            if subject:
                res["realy_subject"] = subject
            return f"{res.name} imported"
        plan.load = load
        return plan

    @staticmethod
    def _metrical_scale(scan: Path, subject: str | None) -> float | None:
        """A synthetic benchmark's scan (ROOT/ground_truth/<id>/...): line <id> of ROOT/metrical_scale.txt."""
        root = _benchmark_of(scan)
        sid = subject or scan.parent.name
        if root is None or not sid.isdigit() or not (root / METRICAL_SCALE_FILE).is_file():
            return None
        try:
            return read_scales(root / METRICAL_SCALE_FILE).of(int(sid))
        except InputError:
            return None

    def _plan_masks(self, context, command, out) -> Plan:
        obj = meshdata.active_mesh(context, "carry the masks to a scan")
        if obj.get("realy_wrap_scan") and not self.retopo:
            retopo = _source(obj, "carry the masks to a scan")
            scan = check_input_file(Path(obj["realy_wrap_scan"]), "the wrap's scan", usage=False)
        elif self.retopo:
            scan = _source(obj, "carry the masks to a scan")
            retopo = check_input_file(_path(self.retopo), "S_L (retopo)", usage=False)
        else:
            raise InputError("cannot carry the masks: select a wrap result (its S_L and scan are known), or the "
                             "scan with retopo= the wrap's retopo.obj")
        subject = self.subject or _subject_of(obj, scan)
        if not subject:
            raise InputError("cannot carry the masks: the subject id is not known; give it (subject=)")
        argv = [command, "masks", "--scan", str(scan), "--retopo", str(retopo), "--subject", subject,
                "--out", str(out), *self._template_args(context, "--template-masks")]

        def load(ctx) -> str:
            import_ops.add_subject(ctx, import_ops.read_subject(out, subject))
            return f"subject {subject} imported from {out}"
        return Plan("MASKS", argv, out, load)

    def _plan_render(self, context, command, out) -> Plan:
        obj = meshdata.active_mesh(context, "render a mesh")
        mesh = _source(obj, "render a mesh")
        argv = [command, "--mesh", str(mesh), "--out", str(out), "--seed", str(self.seed)]
        config = self.config.strip() or "preview"
        argv += ["--config", config if "/" not in config and not config.endswith(".toml") else str(_path(config))]
        subject = self.subject or _subject_of(obj, mesh)
        if subject:
            argv += ["--subject", subject]
        for item in self.overrides.split(";"):
            if item.strip():
                argv += ["--set", item.strip()]

        def load(ctx) -> str:
            _call(bpy.ops.realy.load_cameras, filepath=str(out / "views.json"))
            return f"cameras of {out / 'views.json'} loaded"
        return Plan("RENDER", argv, out, load)

    def _plan_evaluate(self, context, command, out) -> Plan:
        obj = context.active_object
        src = Path(obj["realy_source"]) if obj is not None and obj.get("realy_source") else None
        if self.benchmark:
            bench = _path(self.benchmark)
        elif src is not None and _benchmark_of(src) is not None:
            bench = _benchmark_of(src)
        else:
            raise InputError("cannot evaluate: choose the benchmark folder (benchmark=), or select a region of a "
                             "subject imported from it")
        check_input_dir(bench, "benchmark folder", usage=False)
        preds = _path(self.prediction_dir) if self.prediction_dir else bench / "predictions"
        check_input_dir(preds, "predictions folder (prediction_dir)", usage=False)
        argv = [command, "--REALY_HIFI3D_keypoints", str(bench / KEYPOINT_DIR), "--REALY_scan_region",
                str(bench / REGION_DIR), "--scale_path", str(bench / METRICAL_SCALE_FILE), "--prediction", str(preds),
                "--save", str(out)]
        t = self.template.strip() or "hifi3d"
        if t.lower() == "hifi3d":
            data = self._realy_data(context)
            if not data:
                raise InputError("cannot evaluate HIFI3D-topology predictions without REALY's data folder "
                                 "(HIFI3D.obj, HIFI3D.txt): set realy_data, the REALY panel's, or $REALY_DATA")
            argv += ["--template_topology", "HIFI3D", "--template_dir", data]
        elif t.lower() == "menpo3d":
            raise InputError("cannot evaluate in the menpo3d topology by name: give the template OBJ path (template=)")
        else:
            argv += ["--template_topology", str(_path(t))]
        subject = self.subject or _subject_of(obj, src)

        def load(ctx) -> str:
            shown = _show_error_maps(ctx, out / "results.json", subject, bench)
            return (f"error maps on {shown} region(s) of subject {subject}" if shown else
                    f"results in {out} (import a subject's regions to see its error maps)")
        return Plan("EVALUATE", argv, out, load)

    # ---------------------------------------------------------------------------- running
    def invoke(self, context, event):
        return self.execute(context)

    def execute(self, context):
        global _JOB
        if _JOB is not None:
            return self._fail(context, InputError(f"a stage is running ({_JOB.plan.stage.lower()}): wait for it or "
                                                  "cancel it"))
        try:
            plan = self.plan(context)
        except (InputError, OSError) as exc:
            return self._fail(context, exc)
        try:
            proc = Process(plan.argv)
        except InputError as exc:
            plan.cleanup()
            return self._fail(context, exc)
        _JOB = Job(plan, proc)
        state = context.scene.realy
        state.stage_running, state.stage_name = True, plan.stage
        state.stage_status, state.stage_progress = "starting", 0.0
        if bpy.app.background or context.window is None:  # no event loop: run to the end here
            try:
                proc.wait()
            except BaseException:
                _end_job(context)
                raise
            return self._finish(context)
        wm = context.window_manager
        self._timer = wm.event_timer_add(POLL_SECONDS, window=context.window)
        wm.modal_handler_add(self)
        self._show(context)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        job = _JOB
        if job is None:  # ended elsewhere (add-on disabled)
            self._remove_timer(context)
            return {"CANCELLED"}
        if event.type == "ESC" and event.value == "PRESS":
            job.proc.stop()
            self._show(context)
            return {"RUNNING_MODAL"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        if job.proc.poll() is None:
            self._show(context)
            return {"PASS_THROUGH"}
        job.proc.join()
        self._remove_timer(context)
        return self._finish(context)

    def cancel(self, context):
        """Blender ends the operator (a file is loaded, the window closes): stop the command."""
        self._remove_timer(context)
        if _JOB is not None:
            _JOB.proc.stop()
            try:
                _JOB.proc.wait(STOP_GRACE_SECONDS)
            except subprocess.TimeoutExpired:
                _JOB.proc.process.kill()
        _end_job(context)

    def _remove_timer(self, context) -> None:
        timer = getattr(self, "_timer", None)
        if timer is not None:
            context.window_manager.event_timer_remove(timer)
            self._timer = None

    def _show(self, context) -> None:
        job = _JOB
        text, progress = job.proc.status()
        stage = job.plan.stage.lower()
        if job.proc.cancelled:
            text = "stopping..."
        state = context.scene.realy
        state.stage_status = text[:160] if text else "running"  # the panel shows it beside the stage's name
        if progress is not None:
            state.stage_progress = progress
        pct = f" {round(100 * progress)}%" if progress is not None else ""
        seconds = time.monotonic() - job.proc.started
        _status_bar(context, f"REALY {stage}{pct} ({seconds:.0f} s): {text[:120]}   (Esc: cancel)")
        screen = getattr(context, "screen", None)
        for area in getattr(screen, "areas", ()):
            area.tag_redraw()

    def _fail(self, context, exc: BaseException) -> set[str]:
        """The one-line error as an ERROR report, and in ``scene.realy.last_error`` for the panel."""
        line = exc.line() if isinstance(exc, InputError) else printable(" ".join(str(exc).split()))
        context.scene.realy.last_error = line
        return meshdata.report_error(self, exc)

    def _finish(self, context):
        job = _JOB
        plan, proc = job.plan, job.proc
        code = proc.process.returncode
        seconds = time.monotonic() - proc.started
        _end_job(context)
        state = context.scene.realy
        stage = plan.stage.lower()
        if proc.cancelled:
            state.stage_status = f"{stage}: cancelled"
            self.report({"WARNING"}, f"REALY: {stage} cancelled ({proc.name} stopped; it keeps nothing half-written)")
            return {"CANCELLED"}
        if code not in plan.ok_codes:
            state.stage_status = f"{stage}: failed"
            return self._fail(context, InputError(proc.error_line(code)))
        for line in proc.warnings()[:5]:
            self.report({"WARNING"}, f"REALY: {line}")
        if code in plan.notes:
            self.report({"WARNING"}, f"REALY: {stage}: {plan.notes[code]}")
        try:
            loaded = plan.load(context)
        except (InputError, OSError) as exc:
            line = exc.line() if isinstance(exc, InputError) else " ".join(str(exc).split())
            state.stage_status = f"{stage}: done, not loaded"
            return self._fail(context, InputError(f"{stage} finished, but its result could not be loaded: {line}"))
        state.last_error = ""
        state.stage_progress = 1.0
        state.stage_status = f"{stage}: done in {seconds:.1f} s"
        if not bpy.app.background and context.window is not None:
            try:
                bpy.ops.ed.undo_push(message=f"REALY {stage}")
            except RuntimeError:
                pass
        self.report({"INFO"}, f"REALY: {stage} done in {seconds:.1f} s; {loaded}")
        return {"FINISHED"}


def _call(op, **kwargs) -> None:
    """Another of the add-on's operators; its one-line error as an InputError."""
    try:
        op(**kwargs)
    except RuntimeError as exc:
        text = " ".join(str(exc).split())
        raise InputError(text.removeprefix("Error:").strip().removeprefix("REALY:").strip()) from None


def _show_error_maps(context, results: Path, subject: str | None, bench: Path) -> int:
    """Each region of ``subject`` in the scene gets its error map (realy.load_error_map); returns how many."""
    if not subject:
        return 0
    view = context.view_layer
    before = view.objects.active
    targets = [o for o in context.scene.objects if o.type == "MESH" and o.get("realy_subject") == subject
               and o.get("realy_region") in REGIONS and o.get("realy_source")
               and _benchmark_of(Path(o["realy_source"])) == bench]
    try:
        for obj in targets:
            view.objects.active = obj
            _call(bpy.ops.realy.load_error_map, filepath=str(results), subject=subject)
    finally:
        view.objects.active = before
    return len(targets)


def _status_bar(context, text: str | None) -> None:
    workspace = getattr(context, "workspace", None)
    if workspace is not None:
        try:
            workspace.status_text_set(text)
        except (AttributeError, TypeError, RuntimeError):
            pass


# ------------------------------------------------------------------------------- the running job

@dataclass
class Job:
    plan: Plan
    proc: Process


_JOB: Job | None = None


def running_stage() -> str | None:
    """The stage running now (for the UI), or None."""
    return None if _JOB is None else _JOB.plan.stage


def _end_job(context) -> None:
    global _JOB
    if _JOB is not None:
        _JOB.plan.cleanup()
        _JOB = None
    scene = getattr(context, "scene", None)
    if scene is not None:
        scene.realy.stage_running = False
    _status_bar(context, None)


def _stop_at_exit() -> None:
    """Blender quits (or the add-on is disabled) while a stage runs: the command stops too."""
    job = _JOB
    if job is not None and job.proc.process.poll() is None:
        job.proc.stop()
        try:
            job.proc.process.wait(STOP_GRACE_SECONDS)
        except subprocess.TimeoutExpired:
            job.proc.process.kill()
    if job is not None:
        job.plan.cleanup()


class REALY_OT_cancel_stage(bpy.types.Operator):
    """Stop the running stage (its command removes what it had staged)"""

    bl_idname = "realy.cancel_stage"
    bl_label = "Cancel REALY Stage"

    @classmethod
    def poll(cls, context):
        if _JOB is None:
            if hasattr(cls, "poll_message_set"):
                cls.poll_message_set("no stage is running")
            return False
        return True

    def execute(self, context):
        _JOB.proc.stop()
        context.scene.realy.stage_status = "stopping..."
        self.report({"INFO"}, f"REALY: stopping {_JOB.proc.name}")
        return {"FINISHED"}


@bpy.app.handlers.persistent
def _loaded(_dummy=None) -> None:
    """A file saved while a stage ran says ``stage_running``; no stage runs for it now."""
    if _JOB is None:
        for scene in bpy.data.scenes:
            if scene.realy.stage_running:
                scene.realy.stage_running = False


CLASSES = (REALY_OT_run_stage, REALY_OT_cancel_stage)
_AT_EXIT = [False]


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    if _loaded not in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.append(_loaded)
    if not _AT_EXIT[0]:
        atexit.register(_stop_at_exit)
        _AT_EXIT[0] = True


def unregister():
    global _JOB
    _stop_at_exit()
    _JOB = None
    if _loaded in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.remove(_loaded)
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
