"""casadical.signals: a Ctrl-C that something swallowed still stops the command, and no outputs land."""

from __future__ import annotations

import contextlib
import signal
from pathlib import Path

import pytest

import casadical.pipeline as pipeline
from casadical import signals
from casadical.cli import main
from casadical.outputs import OutputSet

REPO = Path(__file__).resolve().parents[1]
PUMA = REPO / "problems" / "puma560"


@pytest.fixture
def sigint_default():
    """A test run started in the background inherits SIGINT ignored; a user's terminal has Python's default."""
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


def _swallowed_ctrl_c() -> None:
    """What CasADi's SWIG wrappers do to a KeyboardInterrupt raised inside an argument conversion."""
    with contextlib.suppress(KeyboardInterrupt):
        signal.raise_signal(signal.SIGINT)


def test_checkpoint_raises_a_swallowed_signal_again(sigint_default):
    old = signals.install()
    try:
        signals.checkpoint()  # nothing recorded: nothing happens
        _swallowed_ctrl_c()
        with pytest.raises(KeyboardInterrupt):
            signals.checkpoint()
        with pytest.raises(KeyboardInterrupt):  # until the top level has seen it
            signals.checkpoint()
        signals.clear()
        signals.checkpoint()
    finally:
        signals.restore(old)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_sigterm_is_recorded_as_terminated(sigint_default):
    old = signals.install()
    try:
        with contextlib.suppress(signals.Terminated):
            signal.raise_signal(signal.SIGTERM)
        with pytest.raises(signals.Terminated) as exc:
            signals.checkpoint()
        assert exc.value.signum == signal.SIGTERM
    finally:
        signals.restore(old)
    signals.checkpoint()  # restore forgets it


def test_an_ignored_sigint_stays_ignored():
    old_int = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        old = signals.install()
        assert signal.SIGINT not in old and signal.getsignal(signal.SIGINT) is signal.SIG_IGN
        signals.restore(old)
    finally:
        signal.signal(signal.SIGINT, old_int)


def test_outputs_do_not_land_after_a_swallowed_ctrl_c(tmp_path, sigint_default):
    out = tmp_path / "out"
    with OutputSet(out, command="calibrate") as o:
        o.write_text("a.csv", "old\n")
    old = signals.install()
    try:
        with pytest.raises(KeyboardInterrupt), OutputSet(out, command="calibrate") as o:
            o.write_text("a.csv", "new\n")
            _swallowed_ctrl_c()
    finally:
        signals.restore(old)
    assert (out / "a.csv").read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"], "temporary folder and lock removed"


def test_calibrate_exits_130_when_the_ctrl_c_was_swallowed_while_preparing(tmp_path, monkeypatch, sigint_default):
    """The case seen: Ctrl-C inside CasADi while the problem was built; the command ran on and wrote outputs."""
    real = pipeline.prepare

    def prepare(*a, **kw):
        _swallowed_ctrl_c()
        return real(*a, **kw)

    monkeypatch.setattr(pipeline, "prepare", prepare)
    out = tmp_path / "out"
    argv = ["calibrate", str(PUMA / "model.txt"), str(PUMA / "calibration.csv"), "--out", str(out), "-q"]
    assert main([*argv, "--no-figures"]) == 130
    assert not out.exists()
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    monkeypatch.setattr(pipeline, "prepare", real)
    assert main([*argv, "--no-figures"]) == 0  # nothing left recorded from the interrupted run


def test_an_error_after_a_swallowed_ctrl_c_exits_as_interrupted(tmp_path, monkeypatch, sigint_default, capsys):
    """Seen once: the swallowed interrupt made a CasADi call return None, and the command then failed with
    an AttributeError ('internal error', exit 70). The signal caused it: exit 130."""

    def prepare(*a, **kw):
        _swallowed_ctrl_c()
        return None.shape  # what the conversion's failure led to

    monkeypatch.setattr(pipeline, "prepare", prepare)
    out = tmp_path / "out"
    argv = ["calibrate", str(PUMA / "model.txt"), str(PUMA / "calibration.csv"), "--out", str(out), "--no-figures"]
    assert main(argv) == 130
    err = capsys.readouterr().err
    assert "interrupted" in err and "internal error" not in err
    assert not out.exists()
