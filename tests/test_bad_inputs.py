"""The hostile-input corpus tests/bad_inputs/ (issue 11): one parametrised test over cases.toml.

Every case asserts the exit status, that no traceback appears, the expected message fragment, and
(for cases that write) that an earlier output set in --out is untouched and no temporary file is left.
Permission and disk-full cases are simulated by monkeypatching (CI runs as root, where chmod 000
does not stop reads); the file-size-limit case runs in a subprocess under RLIMIT_FSIZE.
"""

from __future__ import annotations

import errno
import os
import resource
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from casadical.cli import main

REPO = Path(__file__).resolve().parents[1]
HERE = Path(__file__).resolve().parent / "bad_inputs"
PUMA = REPO / "problems" / "puma560"
CASES = tomllib.loads((HERE / "cases.toml").read_text())["case"]


def _snapshot(d: Path) -> dict[str, bytes]:
    """Every file below ``d`` (links recorded as their target, never followed; FIFOs by kind)."""
    out = {}
    for root, dirs, files in os.walk(d, followlinks=False):
        for n in dirs + files:
            p = Path(root) / n
            rel = str(p.relative_to(d))
            if p.is_symlink():
                out[rel] = b"-> " + os.fsencode(os.readlink(p))
            elif p.is_file():
                out[rel] = p.read_bytes()
            elif not p.is_dir():
                out[rel] = b"<special>"
    return out


def _manifest_add(out: Path, entry: str) -> None:
    import json

    m = out / ".casadical-outputs"
    # a robot folder of calibrate-many has none since one set holds the fleet; an older casadical's has one
    data = json.loads(m.read_text()) if m.exists() else {"format": "casadical-outputs 1", "files": {}}
    data["files"][entry] = "calibrate"
    m.write_text(json.dumps(data))


def _parquet(src: Path, dest: Path, col: str, kind: str) -> None:
    import pandas as pd

    df = pd.read_csv(src)
    df[col] = {"bool": lambda c: c > 0, "str": lambda c: c.astype(str), "date": lambda c: pd.to_datetime(c, unit="s")}[
        kind
    ](df[col])
    df.to_parquet(dest, index=False)


@pytest.fixture(scope="module")
def earlier(tmp_path_factory) -> Path:
    """An earlier, successful calibration output set."""
    out = tmp_path_factory.mktemp("earlier") / "out"
    assert main(["calibrate", str(PUMA / "model.txt"), str(PUMA / "calibration.csv"), "--out", str(out)]) == 0
    return out


def _fill(text: str, tmp: Path, out: Path) -> str:
    return (
        text.replace("{PUMA}", str(PUMA))
        .replace("{GMF}", str(REPO / "problems" / "gmf_sr110"))
        .replace("{F}", str(HERE / "files"))
        .replace("{OUT}", str(out))
        .replace("{TMP}", str(tmp))
        .replace("{LONG}", "a" * 5000)
    )


def _setup(step: str, tmp: Path, out: Path, earlier: Path, monkeypatch, held: list) -> None:
    kind, _, arg = step.partition(":")
    if kind == "dir":
        (tmp / arg).mkdir()
    elif kind == "fifo":
        os.mkfifo(tmp / arg)
    elif kind == "loop":
        os.symlink(tmp / f"{arg}_b", tmp / arg)
        os.symlink(tmp / arg, tmp / f"{arg}_b")
    elif kind == "bigline":
        (tmp / arg).write_text("q" + "9" * 10_000_000 + "\n1,2,3\n")
    elif kind == "wideheader":  # 100 000 short columns: the header echo must be cut
        (tmp / arg).write_text(",".join(f"c{i}" for i in range(100_000)) + "\n" + "1," * 99_999 + "1\n")
    elif kind == "file":
        (tmp / arg).write_text("not a folder\n")
    elif kind == "userfile":
        (tmp / arg).parent.mkdir(parents=True, exist_ok=True)
        (tmp / arg).write_text("the user's own file\n")
    elif kind == "copy_puma":
        shutil.copytree(PUMA, tmp / arg)
    elif kind == "copy_cal":
        shutil.copy(PUMA / "calibration.csv", tmp / arg)
    elif kind == "other_params":
        (tmp / arg).mkdir()
        lines = (earlier / "parameters.csv").read_text().splitlines()
        head = lines[0].split(",")
        i_name, i_nom = head.index("name"), head.index("nominal")
        for k, ln in enumerate(lines[1:], start=1):
            cells = ln.split(",")
            if cells[i_name] == "j1.ty":  # another PUMA: 10 mm longer
                cells[i_nom] = str(float(cells[i_nom]) + 10.0)
                lines[k] = ",".join(cells)
        (tmp / arg / "parameters.csv").write_text("\n".join(lines) + "\n")
    elif kind == "lock":
        from casadical.outputs import _Lock

        lock = _Lock(out.absolute())
        lock.acquire(str(out))
        held.append(lock)
    elif kind == "perm":
        real = os.open

        def denied(path, *a, **k):  # inputs are opened by outputs.read_input_bytes
            if os.path.basename(os.fspath(path)) == arg:
                raise PermissionError(errno.EACCES, "Permission denied", os.fspath(path))
            return real(path, *a, **k)

        monkeypatch.setattr(os, "open", denied)
    elif kind == "interrupt":

        def interrupted(*a, **k):
            raise KeyboardInterrupt

        monkeypatch.setattr("casadical.pipeline.calibration_tables", interrupted)
    elif kind == "memory":

        def no_memory(*a, **k):
            raise MemoryError

        monkeypatch.setattr("casadical.pipeline.load_measurements", no_memory)
    elif kind == "enospc":
        from casadical.outputs import OutputSet

        real_csv = OutputSet.write_csv
        calls = []

        def full(self, name, df, **kw):
            calls.append(name)
            if len(calls) == 2:  # the disk fills up while the second table is written
                self.path(name).write_text("half a tab")
                raise OSError(errno.ENOSPC, "No space left on device", str(self.path(name)))
            return real_csv(self, name, df, **kw)

        monkeypatch.setattr(OutputSet, "write_csv", full)
    elif kind == "write":  # write:NAME:TEXT (placeholders filled, \n for new lines)
        name, _, text = arg.partition(":")
        (tmp / name).write_text(_fill(text, tmp, out))
    elif kind == "victim":  # a file outside the target that no run may touch
        (tmp / arg).write_text("the user's file outside the output folder\n")
    elif kind == "plant":  # an entry planted in the earlier set's manifest
        _manifest_add(out, _fill(arg, tmp, out))
    elif kind == "plant_in":  # plant_in:SUB:ENTRY, in the manifest of OUT/SUB
        sub, _, entry = arg.partition(":")
        _manifest_add(out / sub, _fill(entry, tmp, out))
    elif kind == "linkdir":  # OUT/SUB (made or) replaced by a link to an empty folder elsewhere
        if (out / arg).exists():
            shutil.rmtree(out / arg)
        (tmp / f"elsewhere_{arg.replace('/', '_')}").mkdir()
        os.symlink(tmp / f"elsewhere_{arg.replace('/', '_')}", out / arg)
    elif kind == "parquet_of":  # parquet_of:NAME:FILE, a corpus CSV as Parquet
        import pandas as pd

        name, _, src = arg.partition(":")
        pd.read_csv(HERE / "files" / src).to_parquet(tmp / name, index=False)
    elif kind == "sparse":  # sparse:NAME:BYTES, a huge file that takes no disk space
        name, size = arg.split(":")
        with open(tmp / name, "wb") as fh:
            fh.truncate(int(size))
    elif kind == "fleet_out":  # OUT holds an earlier fleet run of fleet_one.csv
        assert main(["calibrate-many", str(HERE / "files" / "fleet_one.csv"), "--out", str(out), "-q"]) == 0
    elif kind == "fifo_manifest":
        (out / ".casadical-outputs").unlink()
        os.mkfifo(out / ".casadical-outputs")
    elif kind == "parquet":  # parquet:NAME:COLUMN:KIND, the PUMA calibration with one column's type changed
        name, col, typ = arg.split(":")
        _parquet(PUMA / "calibration.csv", tmp / name, col, typ)
    elif kind != "fsize":
        raise AssertionError(f"unknown setup {step!r}")


def _run_fsize(argv: list[str]) -> tuple[int, str]:
    """Run the CLI in a subprocess whose file size limit is 2 KiB (writes past it fail with EFBIG)."""

    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (2048, 2048))

    env = dict(os.environ, PYTHONPATH=str(REPO), PYTHONDONTWRITEBYTECODE="1")
    p = subprocess.run(
        [sys.executable, "-m", "casadical", *argv],
        capture_output=True,
        text=True,
        env=env,
        preexec_fn=limit,
        timeout=120,
    )
    return p.returncode, p.stdout + p.stderr


@pytest.mark.parametrize("case", CASES, ids=[c["id"] for c in CASES])
def test_bad_input(case, tmp_path, earlier, monkeypatch, capsys):
    tmp = tmp_path / "scratch"
    tmp.mkdir()
    out = tmp_path / ("out.csv" if case.get("out") == "file" else "out")
    if case.get("out") == "dir":
        shutil.copytree(earlier, out)
    elif case.get("out") == "file":
        out.write_text("an earlier output\n")
    held: list = []
    for step in case.get("setup", []):
        _setup(step, tmp, out, earlier, monkeypatch, held)
    before = _snapshot(out) if out.is_dir() else (out.read_bytes() if out.exists() else None)
    scratch = _snapshot(tmp)  # inputs, victims, planted link targets: outside every target
    argv = [_fill(a, tmp, out) for a in case["args"]]
    try:
        if "fsize" in case.get("setup", []):
            code, text = _run_fsize(argv)
        else:
            try:
                code = main(argv)
            except SystemExit as exc:  # argparse usage errors
                code = exc.code
            cap = capsys.readouterr()
            text = cap.out + cap.err
    finally:
        for lock in held:
            lock.release()
    assert code == case["code"], text[-3000:]
    assert "Traceback" not in text, text[-3000:]
    assert _fill(case["expect"], tmp, out) in text, text[-3000:]
    want = _fill(case["expect"], tmp, out)
    assert any(want in ln for ln in text.splitlines()), "the message must be one line"
    if "max_line" in case:
        assert max(len(line) for line in text.splitlines()) <= case["max_line"]
    if case.get("out") and case["code"] != 0:
        after = _snapshot(out) if out.is_dir() else out.read_bytes()
        assert after == before, "earlier outputs changed"
    if case["code"] != 0 or case.get("out") == "dir":
        assert _snapshot(tmp) == scratch, "a file outside the output target was written, changed or removed"
    for item in case.get("lacks", []):  # {file = "...", text = "..."}: a written file must not echo the input
        f = Path(_fill(item["file"], tmp, out))
        assert f.is_file(), f
        assert item["text"] not in f.read_text(errors="replace"), f.read_text()[-2000:]
    leftovers = [p.name for p in tmp_path.rglob(".casadical-*") if not p.name.startswith(".casadical-outputs")]
    assert not leftovers, leftovers


def test_corpus_size():
    """The issue asks for at least 60 hostile cases, each with its expected message."""
    assert len(CASES) >= 60
    assert len({c["id"] for c in CASES}) == len(CASES)
    assert all(c.get("expect") for c in CASES)
