"""The shared guards of every command (realy_build.core.guard, fileio, console, scales): ids that
become path components, numbers, input and output paths, marked and swept staging folders, the
last line of defence, SIGTERM, and workers that die with their parent."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from realy_build.core import console, fileio, guard
from realy_build.core.errors import InputError, UsageError
from realy_build.core.scales import parse_scales

BAD_IDS = ["", ".", "..", "../x", "a/b", "a\\b", ".hidden", "a\nb", "a\tb", "x\x00y", " 7", "7 ", "a" * 256,
           "\u200e7"]  # the last: a left-to-right mark (not printable)
GOOD_IDS = ["1", "12_side", "subject-7", "\u00b2", "é", "a" * 255]


@pytest.mark.parametrize("value", BAD_IDS)
def test_an_id_that_is_not_one_plain_name_is_refused_with_one_line(value):
    with pytest.raises(UsageError) as err:
        guard.check_id(value, "--subject")
    line = err.value.line()
    assert "\n" not in line and line.startswith("--subject ") and "plain name" in line


@pytest.mark.parametrize("value", GOOD_IDS)
def test_plain_names_are_ids(value):
    assert guard.check_id(value) == value


def test_an_id_leaves_room_for_the_suffix_it_gets():
    assert guard.id_problem("a" * 251, reserve=4) is None
    assert "at most 251" in guard.id_problem("a" * 252, reserve=4)


@pytest.mark.parametrize("value, limits, words", [
    (float("nan"), {}, "finite"), (float("inf"), {}, "finite"), ("3", {}, "a number"), (True, {}, "a number"),
    (-1.0, {"minimum": 0}, "at least 0"), (0.0, {"minimum": 0, "min_open": True}, "positive"),
    (1.5, {"maximum": 1}, "at most 1"), (2.5, {"integer": True}, "whole number"),
    (0, {"minimum": 1, "integer": True}, "at least 1"), (1.0, {"minimum": 0, "maximum": 1, "max_open": True}, "[0, 1)"),
])
def test_numbers_are_checked_for_type_finiteness_and_range(value, limits, words):
    with pytest.raises(UsageError) as err:
        guard.check_number(value, "camera.cx", path="x.toml", **limits)
    assert err.value.line().startswith("x.toml: camera.cx must be") and words in err.value.line()


def test_numbers_in_range_come_back_typed():
    assert guard.check_number(3.0, "n", integer=True, minimum=1) == 3
    assert isinstance(guard.check_number(2, "x", minimum=0), float)


def test_a_number_flag_error_is_one_line_with_exit_2(capsys):
    p = console.Parser(prog="realy-x")
    p.add_argument("--noise-mm", type=guard.number_type(minimum=0))
    for bad in ("-1", "nan", "inf", "abc", "1e999"):
        with pytest.raises(SystemExit) as ex:
            p.parse_args(["--noise-mm", bad])
        err = capsys.readouterr().err
        assert ex.value.code == 2 and err.count("\n") == 1 and "--noise-mm" in err and err.startswith("realy-x: error:")
    assert p.parse_args(["--noise-mm", "0.5"]).noise_mm == 0.5


def test_input_paths_that_are_not_regular_files_are_named_for_what_they_are(tmp_path):
    folder = tmp_path / "3.obj"
    folder.mkdir()
    fifo = tmp_path / "4.obj"
    os.mkfifo(fifo)
    loop = tmp_path / "5.obj"
    loop.symlink_to(loop)
    broken = tmp_path / "6.obj"
    broken.symlink_to(tmp_path / "nowhere.obj")
    cases = {folder: "is a folder", fifo: "named pipe", loop: "symbolic link loop", broken: "broken symbolic link",
             tmp_path / "7.obj": "not found", tmp_path / "f" / "x.obj": "not found"}
    (tmp_path / "f").write_text("a file")
    t0 = time.perf_counter()
    for path, words in cases.items():
        with pytest.raises(InputError) as err:
            guard.read_input_bytes(path, "prediction", "3")
        assert words in err.value.line() and str(path) in err.value.line() and "subject 3" in err.value.line()
    assert time.perf_counter() - t0 < 5  # the FIFO was not opened (it would block forever)


def test_output_folders_that_hold_an_input_or_are_files_are_refused(tmp_path):
    mesh = tmp_path / "in" / "scan.obj"
    mesh.parent.mkdir()
    mesh.write_text("v 0 0 0\n")
    for out, words in [(tmp_path / "in", "contains the input"), (tmp_path, "contains the input"),
                       (tmp_path / "in" / ".." / "in", "is the input"), (mesh, "is a file"),
                       (mesh / "sub", "is a file, not a folder")]:
        with pytest.raises(UsageError) as err:
            guard.check_output_dir(out, "--out", inputs=[mesh, tmp_path / "in"] if "is the" in words else [mesh])
        assert words in err.value.line() and "--out" in err.value.line()
    assert guard.check_output_dir(tmp_path / "new" / "deeper", inputs=[mesh]) == tmp_path / "new" / "deeper"
    assert not (tmp_path / "new").exists()  # checking creates nothing
    with pytest.raises(UsageError, match="is a folder"):
        guard.check_output_file(tmp_path / "in", "--save")
    with pytest.raises(UsageError, match="is the input"):
        guard.check_output_file(mesh, "--out", inputs=[mesh])
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["in", "scan.obj"]  # the probes left nothing


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_read_only_output_folder_is_refused(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        with pytest.raises(UsageError, match="cannot write"):
            guard.check_output_dir(ro / "out")
    finally:
        ro.chmod(0o755)


def test_a_marked_folder_is_replaced_and_nothing_else_is(tmp_path):
    out = tmp_path / "render"
    with fileio.staged_dir(out, owner="realy-render") as stage:
        (stage / "a.txt").write_text("1")
    assert (out / fileio.OUTPUT_MARKER).read_text() == "realy-render\n"
    with fileio.staged_dir(out, owner="realy-render") as stage:  # a previous output: replaced
        (stage / "b.txt").write_text("2")
    assert sorted(p.name for p in out.iterdir()) == [fileio.OUTPUT_MARKER, "b.txt"]
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("precious")
    with pytest.raises(UsageError, match="not an output of realy-render"):
        with fileio.staged_dir(mine, owner="realy-render"):
            pass
    other = tmp_path / "other"
    with fileio.staged_dir(other, owner="realy-build masks"):
        pass
    with pytest.raises(UsageError, match="output of realy-build masks"):
        fileio.check_replaceable(other, "realy-render")
    file_out = tmp_path / "file"
    file_out.write_text("x")
    with pytest.raises(UsageError, match="not a folder"):
        with fileio.staged_dir(file_out, owner="realy-render"):
            pass
    assert (mine / "thesis.tex").read_text() == "precious" and file_out.read_text() == "x"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging, no .old


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_stale_staging_of_dead_processes_is_removed_and_live_ones_kept(tmp_path):
    dead, live = _dead_pid(), os.getppid()
    names = [f".render.partial-{dead}", f".model.partial-{dead}", f".x.obj.part-{dead}.k2j3",
             f".render.old-{dead}", f".render.partial-{live}", ".notes.txt", f"render.partial-{dead}"]
    for name in names:
        (tmp_path / name).mkdir() if "obj" not in name and "notes" not in name else (tmp_path / name).write_text("x")
    removed = fileio.remove_stale_staging(tmp_path)
    assert sorted(p.name for p in removed) == sorted(names[:4])
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(names[4:])


def test_the_metrical_scale_file_is_line_indexed():
    s = parse_scales(b"\xef\xbb\xbf1.5\r\n\r\n2 3\nabc\n-1\nnan\n7\n\n\n", "scale.txt")
    assert len(s) == 7 and s.of(1) == 1.5 and s.of(7) == 7.0  # the blank line 2 shifts nothing
    for sid, words in [(2, "blank"), (3, "2 values"), (4, "not a number"), (5, "positive"), (6, "positive"),
                       (8, "no metrical scale for subject 8")]:
        with pytest.raises(InputError) as err:
            s.of(sid, subject=str(sid))
        assert words in err.value.line() and "scale.txt" in err.value.line() and f"subject {sid}" in err.value.line()
    for data, words in [(b"", "empty"), (b"\n\n", "empty"), (b"1 2\n3 4\n", "no line holds"), (b"\xff\xfe1", "UTF-8"),
                        (b"1\x002", "binary")]:
        with pytest.raises(InputError, match=words):
            parse_scales(data, "scale.txt")


def test_an_unexpected_failure_is_one_line_with_the_subject_file_and_log(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("REALY_LOG_DIR", str(tmp_path / "logs"))

    def body():
        with console.working_on("7", "data/7.obj"):
            {}["missing"]

    assert console.run_command("realy-x", body) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "subject 7: data/7.obj: unexpected failure (KeyError: 'missing')" in err
    log = Path(err.rsplit("the traceback is in ", 1)[1].strip())
    assert log.parent == tmp_path / "logs" and "Traceback (most recent call last)" in log.read_text()
    assert console.run_command("realy-x", lambda: (_ for _ in ()).throw(UsageError("--n must be 1", None))) == 2
    assert capsys.readouterr().err == "realy-x: error: --n must be 1\n"


_SCRIPT = textwrap.dedent("""
    import os, sys, time
    from pathlib import Path
    from realy_build.core import console, fileio

    def body():
        with fileio.staged_dir(Path(sys.argv[1]), owner="test") as stage:
            (stage / "half.txt").write_text("x")
            print("staged", flush=True)
            time.sleep(60)
        return 0

    sys.exit(console.run_command("realy-x", body))
""")


def test_sigterm_removes_the_staging_and_exits_143(tmp_path):
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-c", _SCRIPT, str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    assert proc.stdout.readline().strip() == "staged"
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=20)
    assert proc.returncode == 143 and "stopped by signal 15" in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []  # neither the output nor its staging folder


def test_sigkill_leaves_staging_that_the_next_run_removes(tmp_path):
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-c", _SCRIPT, str(out)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "staged"
    proc.kill()
    proc.wait(timeout=20)
    assert [p.name for p in tmp_path.iterdir()] == [f".out.partial-{proc.pid}"]
    with fileio.staged_dir(out, owner="test") as stage:
        (stage / "done.txt").write_text("y")
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


_POOL = textwrap.dedent("""
    import os, sys, time
    from concurrent.futures import ProcessPoolExecutor
    from realy_build.core import console

    def work(_):
        time.sleep(120)

    if __name__ == "__main__":
        with ProcessPoolExecutor(2, initializer=console.die_with_parent) as pool:
            futs = [pool.submit(work, i) for i in range(2)]
            time.sleep(1.5)
            print(" ".join(str(p) for p in pool._processes), flush=True)
            time.sleep(120)
""")


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_pool_workers_exit_when_their_parent_is_killed(tmp_path):
    script = tmp_path / "pool.py"
    script.write_text(_POOL)
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    workers = [int(p) for p in proc.stdout.readline().split()]
    assert len(workers) == 2 and all(_alive(p) for p in workers)
    proc.kill()  # SIGKILL: the parent cannot clean up; the kernel tells the workers
    proc.wait(timeout=20)
    deadline = time.time() + 5
    while time.time() < deadline and any(_alive(p) for p in workers):
        time.sleep(0.1)
    assert not any(_alive(p) for p in workers)


def test_an_output_folder_reached_through_a_symbolic_link_is_seen_for_what_it_is(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    (data / "scan.obj").write_text("v 0 0 0\n")
    link = tmp_path / "link"
    link.symlink_to(data)
    with pytest.raises(UsageError, match="contains the input"):
        guard.check_output_dir(link, inputs=[data / "scan.obj"])


def test_output_names_too_long_for_the_staging_beside_them_are_refused_up_front(tmp_path):
    for out, words in [(tmp_path / ("x" * 300), "300 bytes long"), (tmp_path / ("y" * 230), "at most 223"),
                       (tmp_path / "new" / ("z" * 240) / "deeper", "240 bytes long")]:
        with pytest.raises(UsageError) as err:
            guard.check_output_dir(out, "--out")
        assert words in err.value.line() and err.value.line().count("\n") == 0
    with pytest.raises(UsageError, match="300 bytes long"):
        guard.check_output_file(tmp_path / ("m" * 296 + ".npz"), "--out")
    assert guard.check_output_dir(tmp_path / ("w" * 223)) == tmp_path / ("w" * 223)
    assert list(tmp_path.iterdir()) == []


def test_an_output_that_is_a_broken_link_is_named_so(tmp_path):
    link = tmp_path / "out"
    link.symlink_to(tmp_path / "nowhere")
    with pytest.raises(UsageError, match="broken symbolic link"):
        guard.check_output_dir(link)


def test_remove_now_removes_a_staging_folder_that_is_still_being_written(tmp_path):
    """The render's signal watcher removes the staging folder while Blender may still write views
    into it (and Blender makes a missing output folder again): nothing is left."""
    import contextlib
    import threading
    import time

    from realy_build.core.fileio import remove_now

    stage = tmp_path / f".james.partial-{os.getpid()}"
    stage.mkdir()
    stop = threading.Event()

    def writer():
        k = 0
        while not stop.is_set():
            with contextlib.suppress(OSError):
                stage.mkdir(exist_ok=True)  # as Blender's image writer does
                (stage / f"view_{k:05d}.png").write_bytes(b"x" * 1000)
            k += 1
            time.sleep(0.002)

    t = threading.Thread(target=writer)
    t.start()
    time.sleep(0.05)
    try:
        gone = remove_now(stage)
        stop.set()
    finally:
        stop.set()
        t.join()
    assert gone
    # whatever the writer made after remove_now returned is its own; the folder remove_now saw is gone
    assert not (tmp_path / f".james.old-{os.getpid()}").exists()
