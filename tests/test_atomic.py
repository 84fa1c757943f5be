"""Atomic outputs: the usual file mode (0o666 minus the umask), read without changing the umask."""

from __future__ import annotations

import builtins
import os
import stat

import pytest

from bayes_cliff import atomic
from bayes_cliff.errors import InputError


@pytest.fixture
def umask_027():
    old = os.umask(0o027)  # the test sets a known mask (and restores it); the library never calls os.umask
    yield 0o027
    os.umask(old)


def test_current_umask_reads_the_mask_without_changing_it(umask_027, monkeypatch):
    calls = []
    monkeypatch.setattr(os, "umask", lambda *a: calls.append(a) or 0)
    assert atomic.current_umask() == umask_027
    assert calls == []


def test_fallback_without_proc(umask_027, monkeypatch, tmp_path):
    real_open = builtins.open

    def no_proc(path, *args, **kwargs):
        if str(path).startswith("/proc/"):
            raise FileNotFoundError(path)
        return real_open(path, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", no_proc)
    assert atomic.current_umask(tmp_path) == umask_027
    assert list(tmp_path.iterdir()) == []  # the probe file is gone


def test_written_file_has_the_usual_mode(umask_027, tmp_path):
    out = tmp_path / "sub" / "table.csv"
    with atomic.atomic_path(out) as tmp:
        assert tmp.name.startswith(".table.csv.") and tmp.name.endswith(".part")
        tmp.write_text("a,b\n")
    assert out.read_text() == "a,b\n"
    assert stat.S_IMODE(out.stat().st_mode) == 0o666 & ~umask_027 == 0o640
    assert [p.name for p in out.parent.iterdir()] == ["table.csv"]


def test_failure_leaves_the_old_file(tmp_path):
    out = tmp_path / "m.csv"
    out.write_text("old\n")
    with pytest.raises(RuntimeError), atomic.atomic_path(out) as tmp:
        tmp.write_text("half")
        raise RuntimeError("writer failed")
    assert out.read_text() == "old\n" and [p.name for p in tmp_path.iterdir()] == ["m.csv"]
    with pytest.raises(InputError, match="is a folder"):
        atomic.check_target(tmp_path)
