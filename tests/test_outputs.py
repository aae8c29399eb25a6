"""Atomic output sets (casadical.outputs): all-or-nothing, manifest, lock, refusals, interrupts."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pandas as pd
import pytest

from casadical.outputs import MANIFEST, OutputError, OutputSet, atomic_file, atomic_write_text, check_input_file

REPO = Path(__file__).resolve().parents[1]


def _listing(d: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(d.iterdir()) if p.is_file()}


def test_set_written_and_manifest(tmp_path):
    out = tmp_path / "out"
    with OutputSet(out, command="calibrate") as o:
        o.write_text("a.txt", "A")
        o.write_csv("b.csv", pd.DataFrame({"x_mm": [1.0]}))
        assert not out.exists(), "nothing appears before the block ends"
    assert (out / "a.txt").read_text() == "A"
    assert (out / "b.csv").read_text().splitlines() == ["x_mm", "1.0"]
    man = json.loads((out / MANIFEST).read_text())
    assert man["files"] == {"a.txt": "calibrate", "b.csv": "calibrate"}
    assert [p.name for p in tmp_path.iterdir()] == ["out"], "no temporary folder or lock left"


def test_exception_leaves_previous_set(tmp_path):
    out = tmp_path / "out"
    with OutputSet(out, command="c") as o:
        o.write_text("a.txt", "old")
    before = _listing(out)
    with pytest.raises(RuntimeError):
        with OutputSet(out, command="c") as o:
            o.write_text("a.txt", "new")
            raise RuntimeError("boom")
    assert _listing(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_discard_writes_nothing(tmp_path):
    out = tmp_path / "out"
    with OutputSet(out, command="c") as o:
        o.write_text("a.txt", "x")
        o.discard()
    assert not out.exists()


def test_stale_files_of_same_command_removed_others_kept(tmp_path):
    out = tmp_path / "out"
    with OutputSet(out, command="calibrate") as o:
        o.write_text("summary.csv", "1")
        o.write_text("correlations.csv", "1")
    with OutputSet(out, command="fk") as o:
        o.write_text("fk.csv", "f")
    (out / "notes.txt").write_text("user")
    with OutputSet(out, command="calibrate") as o:
        o.write_text("summary.csv", "2")
    assert not (out / "correlations.csv").exists(), "stale file of the same command removed"
    assert (out / "fk.csv").read_text() == "f", "another command's file kept"
    assert (out / "notes.txt").read_text() == "user", "unlisted files never touched"


def test_unlisted_existing_file_never_replaced(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "summary.csv").write_text("mine")
    with pytest.raises(OutputError, match="not written by casadical"):
        with OutputSet(out, command="calibrate") as o:
            o.write_text("summary.csv", "x")
    assert (out / "summary.csv").read_text() == "mine"
    with OutputSet(out, command="calibrate", adopt=True) as o:
        o.write_text("summary.csv", "x")
    assert (out / "summary.csv").read_text() == "x"


def test_refusals(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(OutputError, match="not a folder"):
        with OutputSet(f, command="c"):
            pass
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    with pytest.raises(OutputError, match="FIFO"):
        with OutputSet(fifo, command="c"):
            pass
    with pytest.raises(OutputError, match="FIFO"):
        with atomic_file(fifo):
            pass
    assert fifo.exists() and not fifo.is_file()
    with pytest.raises(OutputError, match="empty"):
        OutputSet("", command="c")
    d = tmp_path / "in"
    d.mkdir()
    (d / "model.txt").write_text("m")
    with pytest.raises(OutputError, match="contains the input"):
        with OutputSet(tmp_path, command="c", inputs=[d / "model.txt"]):
            pass
    with pytest.raises(OutputError, match="also an input"):
        with atomic_file(d / "model.txt", inputs=[d / "model.txt"]):
            pass
    with pytest.raises(OutputError, match="not a regular file"):
        with atomic_file("/dev/null"):
            pass
    with pytest.raises(ValueError, match="not a regular file"):
        check_input_file(fifo)
    with pytest.raises(ValueError, match="is a directory"):
        check_input_file(d)


def test_lock_refuses_concurrent_run(tmp_path):
    out = tmp_path / "out"
    with OutputSet(out, command="c") as o:
        with pytest.raises(OutputError, match="another casadical run"):
            with OutputSet(out, command="c"):
                pass
        o.write_text("a", "1")
    with OutputSet(out, command="c") as o:  # released afterwards
        o.write_text("a", "2")
    assert (out / "a").read_text() == "2"


def test_checkpoint_keeps_finished_runs(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        with OutputSet(out, command="compare") as o:
            o.write_text("run1.csv", "1")
            o.write_text("table.csv", "t1")
            o.checkpoint()
            o.write_text("run2.csv", "2")
            o.write_text("table.csv", "t2")
            raise KeyboardInterrupt
    assert (out / "run1.csv").read_text() == "1"
    assert (out / "table.csv").read_text() == "t1"
    assert not (out / "run2.csv").exists()


def test_atomic_file_replaces_or_keeps(tmp_path):
    p = tmp_path / "t.csv"
    p.write_text("old")
    with pytest.raises(OSError):
        with atomic_file(p) as tmp:
            tmp.write_text("half")
            raise OSError(28, "No space left on device")
    assert p.read_text() == "old"
    atomic_write_text(p, "new")
    assert p.read_text() == "new"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["t.csv"]
    assert (p.stat().st_mode & 0o777) == (0o666 & ~_umask())


def _umask():
    old = os.umask(0o022)
    os.umask(old)
    return old


_SLOW_WRITER = textwrap.dedent("""
    import signal, sys, time
    from casadical.cli import Terminated, install_signal_handlers
    from casadical.outputs import OutputSet
    # a test run started in the background inherits SIGINT ignored, and Python then never raises
    # KeyboardInterrupt: restore the default so the SIGINT case tests what a user's Ctrl-C does
    signal.signal(signal.SIGINT, signal.default_int_handler)
    install_signal_handlers()
    try:
        with OutputSet(sys.argv[1], command="calibrate") as o:
            for i in range(4):
                o.write_text(f"f{i}.csv", "new" * 1000)
            print("writing", flush=True)
            time.sleep(60)
    except KeyboardInterrupt:
        sys.exit(130)
    except Terminated as exc:
        sys.exit(128 + exc.signum)
""")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_interrupted_write_keeps_old_set(tmp_path, sig):
    """A writer killed mid-set leaves the previous outputs intact and no temporary files."""
    out = tmp_path / "out"
    with OutputSet(out, command="calibrate") as o:
        for i in range(4):
            o.write_text(f"f{i}.csv", "old")
    before = _listing(out)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen(
        [sys.executable, "-c", _SLOW_WRITER, str(out)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout.readline().strip() == "writing"
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 128 + sig, err
    assert _listing(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"], "temporary folder and lock removed"


def test_killed_writer_temp_cleaned_by_next_run(tmp_path):
    """SIGKILL cannot be caught: the next run into the same folder removes the orphaned temp folder."""
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen(
        [sys.executable, "-c", _SLOW_WRITER, str(out)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout.readline().strip() == "writing"
    proc.kill()
    proc.wait(timeout=30)
    assert any(p.name.startswith(".casadical-tmp-") for p in tmp_path.iterdir())
    assert not out.exists()
    t0 = time.time()
    with OutputSet(out, command="calibrate") as o:
        o.write_text("a", "1")
    assert time.time() - t0 < 10
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


# ---------------------------------------------------------------- issue 23 A.1/A.2: planted manifests and links


def _set_with_figure(out: Path) -> None:
    with OutputSet(out, command="calibrate") as o:
        o.write_text("a.txt", "A")
        o.write_text("figures/f.png", "F")


@pytest.mark.parametrize(
    "entry",
    [
        "../victim.txt",
        "/VICTIM",
        "figures/../../victim.txt",
        "./a.txt",
        "a//b",
        "figures/",
        "",
        "a\nb",
        MANIFEST,
        ".casadical-lock-x",
        "..",
        "x\\..\\y",
    ],
)
def test_planted_manifest_entry_refused_nothing_removed(tmp_path, entry):
    out = tmp_path / "out"
    _set_with_figure(out)
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    man = json.loads((out / MANIFEST).read_text())
    man["files"][entry.replace("/VICTIM", str(victim))] = "calibrate"
    (out / MANIFEST).write_text(json.dumps(man))
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    from casadical.outputs import preflight

    with pytest.raises(OutputError, match=r"\.casadical-outputs: entry .* is not a plain file name"):
        preflight(out)
    with pytest.raises(OutputError, match=r"\.casadical-outputs: entry .* is not a plain file name"):
        with OutputSet(out, command="calibrate") as o:  # refused on entry, before any work
            o.write_text("b.txt", "B")
    assert victim.read_text() == "keep me"
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before


def test_manifest_not_regular_refused(tmp_path):
    out = tmp_path / "out"
    _set_with_figure(out)
    (out / MANIFEST).unlink()
    os.mkfifo(out / MANIFEST)  # would block a plain open()
    with pytest.raises(OutputError, match="not a regular file"):
        with OutputSet(out, command="calibrate") as o:
            o.write_text("a.txt", "B")


@pytest.mark.parametrize("listed", [True, False])
def test_symlinked_subfolder_never_written_through(tmp_path, listed):
    out = tmp_path / "out"
    if listed:
        _set_with_figure(out)  # the manifest lists figures/f.png: refused by preflight already
        (out / "figures" / "f.png").unlink()
        (out / "figures").rmdir()
    else:
        with OutputSet(out, command="calibrate") as o:
            o.write_text("a.txt", "A")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (out / "figures").symlink_to(elsewhere)
    with pytest.raises(OutputError, match=r"figures is a symbolic link inside the output folder"):
        with OutputSet(out, command="calibrate") as o:
            o.write_text("a.txt", "new")
            o.write_text("figures/f.png", "F")
    assert list(elsewhere.iterdir()) == []
    assert (out / "a.txt").read_text() == "A", "the earlier set is intact"


def test_symlink_swapped_in_after_the_checks_is_not_followed(tmp_path, monkeypatch):
    """The renames go through folder descriptors opened with O_NOFOLLOW: a link planted after the checks fails."""
    import casadical.outputs as outputs

    out = tmp_path / "out"
    _set_with_figure(out)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (out / "figures" / "f.png").unlink()
    (out / "figures").rmdir()
    (out / "figures").symlink_to(elsewhere)
    monkeypatch.setattr(outputs, "_check_inside", lambda *a, **k: None)  # as if planted after the check
    with pytest.raises(OutputError, match="symbolic link or not a folder"):
        with OutputSet(out, command="calibrate") as o:
            o.write_text("figures/f.png", "F")
    assert list(elsewhere.iterdir()) == []


def test_nested_output_names_still_written(tmp_path):
    out = tmp_path / "out"
    with OutputSet(out, command="c") as o:
        o.write_text("figures/deep/x.txt", "X")
    with OutputSet(out, command="c") as o:
        o.write_text("figures/y.txt", "Y")  # x.txt is stale: removed through the folder descriptors
    assert not (out / "figures" / "deep" / "x.txt").exists()
    assert (out / "figures" / "y.txt").read_text() == "Y"
    assert json.loads((out / MANIFEST).read_text())["files"] == {"figures/y.txt": "c"}


def test_read_input_bytes_refuses_before_reading(tmp_path):
    from casadical.outputs import read_input_bytes

    f = tmp_path / "f.txt"
    f.write_bytes(b"12345")
    assert read_input_bytes(f) == b"12345"
    with pytest.raises(ValueError, match="too large for a config file"):
        read_input_bytes(f, "config file", max_bytes=4)
    os.mkfifo(tmp_path / "fifo")
    with pytest.raises(ValueError, match="fifo: is not a regular file"):
        read_input_bytes(tmp_path / "fifo")
    with pytest.raises(ValueError, match="is not a regular file"):
        read_input_bytes("/dev/zero")
    with pytest.raises(ValueError, match="is a directory"):
        read_input_bytes(tmp_path)
    with pytest.raises(FileNotFoundError):
        read_input_bytes(tmp_path / "missing")


def test_lock_name_planted_as_a_link_creates_nothing_elsewhere(tmp_path):
    target = tmp_path / "elsewhere" / "created.txt"
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / ".casadical-lock-out").symlink_to(target)  # dangling: O_CREAT would create the target
    with pytest.raises(OutputError, match="is a symbolic link"):
        with OutputSet(tmp_path / "out", command="c") as o:
            o.write_text("a.txt", "A")
    assert not target.exists() and not (tmp_path / "out").exists()
