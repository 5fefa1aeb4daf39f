"""The one progress helper (vloc_runtime.progress): silent off a terminal, a counter without rich, rich otherwise."""

from __future__ import annotations

import builtins
import io
import sys

import pytest
from vloc_runtime.progress import Progress, progress


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def _use_terminal(monkeypatch: pytest.MonkeyPatch) -> _Terminal:
    """stderr as a terminal, from inside the test (pytest's capture resets sys.stderr after fixtures)."""
    stream = _Terminal()
    monkeypatch.setattr(sys, "stderr", stream)
    return stream


@pytest.fixture
def without_rich(monkeypatch: pytest.MonkeyPatch) -> None:
    real_import = builtins.__import__

    def refuse_rich(name, *args, **kwargs):
        if name == "rich" or name.startswith("rich."):
            raise ImportError(f"No module named {name!r}")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", refuse_rich)


def test_off_a_terminal_the_items_come_back_untouched(capsys: pytest.CaptureFixture) -> None:
    items = list(range(50))
    assert progress(items, "work") is items  # captured stderr is no terminal
    reporter = Progress()
    reporter.start(50, "work")
    reporter.advance(50)
    reporter.close()
    assert capsys.readouterr().err == ""


def test_below_the_minimum_or_disabled_nothing_is_shown(monkeypatch: pytest.MonkeyPatch) -> None:
    terminal = _use_terminal(monkeypatch)
    items = list(range(5))
    assert progress(items, "work") is items  # minimum 20
    assert list(progress(list(range(50)), "work", enabled=False)) == list(range(50))
    with Progress(enabled=False) as reporter:
        reporter.start(10, "work")
        reporter.advance(10)
    assert terminal.getvalue() == ""


def test_without_rich_a_one_line_counter(monkeypatch: pytest.MonkeyPatch, without_rich: None) -> None:
    terminal = _use_terminal(monkeypatch)
    assert list(progress(list(range(3)), "frames", minimum=1)) == [0, 1, 2]
    assert terminal.getvalue() == "\rframes: 1/3\rframes: 2/3\rframes: 3/3\n"


def test_counter_cut_short_still_ends_its_line(monkeypatch: pytest.MonkeyPatch, without_rich: None) -> None:
    terminal = _use_terminal(monkeypatch)
    with Progress() as reporter:
        reporter.start(4, "map")
        reporter.advance()
    assert terminal.getvalue() == "\rmap: 1/4\n"


def test_iterable_without_len_needs_a_total(monkeypatch: pytest.MonkeyPatch, without_rich: None) -> None:
    terminal = _use_terminal(monkeypatch)
    assert list(progress(iter("abc"), "letters", total=3, minimum=1)) == ["a", "b", "c"]
    assert terminal.getvalue().endswith("letters: 3/3\n")


def test_with_rich_a_bar_on_stderr(monkeypatch: pytest.MonkeyPatch) -> None:
    terminal = _use_terminal(monkeypatch)
    pytest.importorskip("rich")
    assert list(progress(list(range(30)), "segmenting")) == list(range(30))
    with Progress(transient=False) as reporter:
        reporter.start(2, "rendering")
        reporter.advance(2)
    assert "rendering" in terminal.getvalue()
