"""The background figure process of ``casadical calibrate`` (casadical.figure_worker): its failure paths."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

import casadical as cc
import casadical.figure_worker as fw
from casadical.cli import main

REPO = Path(__file__).resolve().parents[1]
PUMA = REPO / "problems" / "puma560"
MODEL, CAL = str(PUMA / "model.txt"), str(PUMA / "calibration.csv")
PNG = b"\x89PNG\r\n\x1a\n"
needs_fork = pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork")


def _listing(d: Path) -> dict[str, bytes]:
    return {p.relative_to(d).as_posix(): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def _figures_ok(out: Path) -> list[str]:
    names = sorted(p.name for p in (out / "figures").iterdir())
    for n in names:
        assert (out / "figures" / n).read_bytes()[:8] == PNG, n
    assert f"figures/{names[0]}" in (out / "report.md").read_text()
    return names


def _children(pid: int) -> set[int]:
    try:
        return {int(c) for t in Path(f"/proc/{pid}/task").iterdir() for c in (t / "children").read_text().split()}
    except OSError:
        return set()


@needs_fork
def test_worker_draws_and_is_reaped(tmp_path):
    from casadical.report_figures import _correlation_data

    pu = cc.puma560()
    res = cc.calibrate(pu.model, pu.data, method="two-step")
    data = _correlation_data(res)
    with fw.FigureWorker(procs=2) as w:
        assert w.alive
        pid = w.proc.pid
        jobs = [(tmp_path / f"c{i}.png", "correlations", data) for i in range(3)]
        assert w.draw(jobs) and w.wait()
        for p, _, _ in jobs:
            assert p.read_bytes()[:8] == PNG
    assert w.proc is None and _gone(pid)


def _gone(pid: int) -> bool:
    """No such process (or only its zombie, about to be reaped)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] == "Z"
    except OSError:
        return True


@needs_fork
@pytest.mark.parametrize("failure", ["dies", "raises"])
def test_failing_worker_falls_back_to_drawing_in_process(tmp_path, monkeypatch, capsys, failure):
    """A worker that dies (or reports an error) mid-drawing: the parent draws the figures itself."""

    def broken(jobs, procs):
        if failure == "dies":
            os._exit(9)
        raise RuntimeError("simulated drawing failure in the worker")

    monkeypatch.setattr(fw, "_draw_parallel", broken)  # the forked worker inherits the patch
    out = tmp_path / "out"
    assert main(["calibrate", MODEL, CAL, "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "drawing the figures in-process" in err
    assert ("simulated drawing failure" in err) == (failure == "raises")
    assert len(_figures_ok(out)) == 5  # position, residuals per axis and vs joints, changes, correlations


def test_without_the_worker_the_outputs_are_the_same(tmp_path, monkeypatch):
    """$CASADICAL_NO_FIGURE_WORKER draws in-process: same files, same tables."""
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["calibrate", MODEL, CAL, "--out", str(a), "-q"]) == 0
    monkeypatch.setenv(fw.ENV_DISABLE, "1")
    assert main(["calibrate", MODEL, CAL, "--out", str(b), "-q"]) == 0
    la, lb = _listing(a), _listing(b)
    assert sorted(la) == sorted(lb)
    for n in ("parameters.csv", "correlations.csv", "residuals.csv", "model.txt"):
        assert la[n] == lb[n], n
    sa, sb = (pd.read_csv(d / "summary.csv") for d in (a, b))
    keep = [c for c in sa.columns if not c.startswith("time")]  # solve times differ run to run
    pd.testing.assert_frame_equal(sa[keep], sb[keep])
    assert _figures_ok(b) == _figures_ok(a)


def test_drawing_error_fails_cleanly_and_keeps_previous_outputs(tmp_path, monkeypatch, capsys):
    """An error in the drawing itself (worker and in-process alike): the run fails, the old set stays."""
    import casadical.report_figures as rf

    out = tmp_path / "out"
    assert main(["calibrate", MODEL, CAL, "--out", str(out), "-q"]) == 0
    before = _listing(out)

    def bad(path, data):
        raise ValueError("simulated bad figure data")

    monkeypatch.setitem(rf._DRAW, "correlations", bad)
    assert main(["calibrate", MODEL, CAL, "--out", str(out), "-q"]) != 0
    assert "simulated bad figure data" in capsys.readouterr().err
    assert _listing(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"], "temporary folder and lock removed"


@needs_fork
@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc")
def test_ctrl_c_exits_130_keeps_outputs_and_ends_the_worker(tmp_path):
    """SIGINT while calibrating (the worker running): exit 130, the previous outputs intact, no process left."""
    pu = cc.puma560()
    data = cc.simulate_measurements(
        pu.model.with_parameters(pu.model.eta_nominal + 1e-3), 30_000, seed=1, noise_mm=0.05, noise="gaussian"
    )
    csv = tmp_path / "big.csv"
    cc.write_measurements(data, csv)
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    cmd = [
        sys.executable,
        "-c",
        "import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
        "from casadical.cli import main; sys.exit(main())",
        "calibrate",
        MODEL,
    ]
    assert subprocess.run(cmd + [CAL, "--out", str(out), "-q"], env=env, capture_output=True).returncode == 0
    before = _listing(out)
    # 30 000 poses: loading and solving (about 1.3 s) outlast the moment the figure worker appears
    p = subprocess.Popen(
        cmd + [str(csv), "--out", str(out), "--max-iter", "1000"],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    kids: set[int] = set()
    t0 = time.time()
    while time.time() - t0 < 60 and p.poll() is None and not kids:
        kids = _children(p.pid)
        time.sleep(0.05)
    if p.poll() is not None or not kids:
        p.kill()
        pytest.skip("the run finished before its figure worker could be observed")
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    if p.returncode == 3 and "interrupted" not in err:  # the iterations ended before the signal arrived
        pytest.skip("the run finished before the signal arrived")
    assert p.returncode == 130, err[-2000:]
    assert "Traceback" not in err
    deadline = time.time() + 20
    while time.time() < deadline and any(not _gone(k) for k in kids):
        time.sleep(0.1)
    assert all(_gone(k) for k in kids), "a worker outlived the command"
    assert _listing(out) == before
    assert not [q for q in tmp_path.iterdir() if q.name.startswith(".casadical")]


def test_split_balances_the_drawing_cost():
    assert sorted(sorted(p) for p in fw._split(list(range(5)), 2)) in ([[0, 1], [2, 3, 4]], [[0, 1, 2], [3, 4]])
    assert fw._split(list(range(5)), 3) == [[0, 3], [1, 4], [2]]  # equal weights, three parts: round-robin
    assert fw._split([1], 2) == [[1]]
    assert fw._split([], 2) == []
    kinds = ["position_error", "residuals_per_axis", "residuals_vs_joints", "parameter_changes", "correlations"]
    parts = fw._split([(f"{k}.png", k, {}) for k in kinds], 2)
    cost = [sum(fw_cost(j) for j in p) for p in parts]
    assert sorted(len(p) for p in parts) == [2, 3] and max(cost) - min(cost) <= 0.7  # round-robin: 1.65 - 2.95


def fw_cost(job) -> float:
    from casadical.report_figures import COST

    return COST[job[1]]


def _descendants(pid: int, names: dict) -> set[int]:
    out, todo = set(), [pid]
    while todo:
        for c in _children(todo.pop()):
            if c not in out:
                out.add(c)
                todo.append(c)
                try:
                    names.setdefault(c, Path(f"/proc/{c}/cmdline").read_bytes().replace(b"\0", b" ")[:80])
                except OSError:
                    pass
    return out


def _exists(pid: int) -> bool:
    """Alive or a zombie nobody reaped: either way a process the command left behind."""
    return Path(f"/proc/{pid}").exists()


@needs_fork
@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc")
def test_no_process_outlives_calibrate_over_16_signal_runs(tmp_path):
    """Issue 23 A.9: SIGINT/SIGHUP at 16 moments of a run (compiling the kernels, solving, drawing): after the
    command exits no process it started exists, not even as a zombie (the compiler's cc1, the figure worker's
    drawing child), the exit code is 130/129 (or 0 if it finished first) and nothing prints a traceback."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    cmd = [sys.executable, "-m", "casadical", "calibrate", MODEL, CAL, "-q"]
    t0 = time.time()
    base = subprocess.run(
        cmd + ["--out", str(tmp_path / "base")],
        env=dict(env, CASADICAL_CACHE=str(tmp_path / "c")),
        capture_output=True,
        text=True,
    )
    assert base.returncode == 0, base.stderr[-2000:]
    span = time.time() - t0
    left, codes = [], []
    for i in range(16):
        cache = tmp_path / (f"cold{i}" if i < 8 else "c")  # the first 8 compile the kernels while signalled
        sig = signal.SIGINT if i % 2 == 0 else signal.SIGHUP
        p = subprocess.Popen(
            cmd + ["--out", str(tmp_path / f"o{i}")],
            env=dict(env, CASADICAL_CACHE=str(cache)),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        names: dict = {}
        seen: set[int] = set()
        t_start = time.time()
        while p.poll() is None and not seen and time.time() - t_start < 120:  # main's handlers are installed
            seen |= _descendants(p.pid, names)
            time.sleep(0.005)
        t_sig = time.time() + (i % 8) / 8 * span
        while p.poll() is None and time.time() < t_sig:
            seen |= _descendants(p.pid, names)
            time.sleep(0.005)
        if p.poll() is None:
            p.send_signal(sig)
        while p.poll() is None:
            seen |= _descendants(p.pid, names)
            time.sleep(0.005)
        err = p.stderr.read()
        assert "Traceback" not in err, err[-3000:]
        codes.append(p.returncode)
        time.sleep(1.0)
        stray = [(k, names.get(k)) for k in seen if _exists(k)]
        for k, _ in stray:
            with contextlib.suppress(OSError):
                os.kill(k, signal.SIGKILL)
        left += [(i, s) for s in stray]
    assert not left, f"processes outlived calibrate by 1 s: {left}"
    assert all(c in (0, 130, 129) for c in codes), codes
    assert sum(c in (130, 129) for c in codes) >= 8, f"most runs must have been interrupted: {codes}"


def test_importing_the_module_is_light():
    """calibrate --no-figures imports the module: multiprocessing and matplotlib wait for a worker."""
    code = "import sys, casadical.figure_worker; print(sorted({'multiprocessing', 'matplotlib'} & set(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_the_drawing_module_and_the_calibrate_parser_import_no_pandas(tmp_path):
    """The worker is forked before pandas is imported and draws with figure_draw alone (0.14 s off its path)."""
    from casadical.report_figures import _correlation_data

    pu = cc.puma560()
    data = _correlation_data(cc.calibrate(pu.model, pu.data, method="two-step"))
    pkl = tmp_path / "job.pkl"
    pkl.write_bytes(__import__("pickle").dumps(data))
    code = (
        "import pickle, sys\n"
        "import casadical.cli.calibrate\n"
        "assert 'pandas' not in sys.modules, 'the calibrate command module imports pandas'\n"
        "from casadical.figure_draw import draw\n"
        f"draw('correlations', pickle.loads(open({str(pkl)!r}, 'rb').read()), {str(tmp_path / 'c.png')!r})\n"
        "heavy = sorted(m for m in ('pandas', 'casadical.pipeline', 'casadical.report') if m in sys.modules)\n"
        "assert not heavy, heavy\n"
    )
    env = dict(os.environ, PYTHONPATH=str(REPO), MPLBACKEND="Agg")
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    assert (tmp_path / "c.png").read_bytes()[:8] == PNG
