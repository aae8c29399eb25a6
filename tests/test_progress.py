"""Progress bars (tqdm): shown on a terminal, silent otherwise or when turned off."""

from __future__ import annotations

import io

import pytest

from casadical import progress
from casadical.progress import Progress, format_duration


class FakeTTY(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.fixture(autouse=True)
def _restore_switch():
    yield
    progress.set_enabled(True)


def _run(stream, n=3, **kw):
    with Progress(n, "runs", stream=stream, **kw) as bar:
        for _ in range(n):
            bar.update()
    return stream.getvalue()


def test_bar_on_a_terminal():
    text = _run(FakeTTY())
    assert "runs" in text and "3/3" in text and "100%" in text


def test_silent_when_not_a_terminal():
    assert _run(io.StringIO()) == ""


def test_silent_when_disabled_per_bar_or_globally():
    assert _run(FakeTTY(), enabled=False) == ""
    progress.set_enabled(False)
    assert not progress.enabled()
    assert _run(FakeTTY()) == ""
    progress.set_enabled(True)
    assert "3/3" in _run(FakeTTY())


def test_format_duration():
    assert format_duration(75) == "01:15" and format_duration(3725) == "1:02:05"
    assert format_duration(float("nan")) == "--:--" and format_duration(None) == "--:--"
    assert format_duration(-1) == "--:--" and format_duration(float("inf")) == "--:--"
