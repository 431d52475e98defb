"""Tests of experiments.io: atomic writes leave either the old or the new complete file."""

from __future__ import annotations

import json

import pytest

from experiments.io import atomic_outputs, save_figure_atomic, write_json_atomic, write_text_atomic

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_writers_write_and_leave_no_temporaries(tmp_path):
    write_json_atomic(tmp_path / "a" / "x.json", {"b": [1, 2.5], "a": None})
    write_text_atomic(tmp_path / "y.md", "héllo\n")
    write_text_atomic(tmp_path / "empty.txt", "")
    assert json.loads((tmp_path / "a" / "x.json").read_text()) == {"a": None, "b": [1, 2.5]}
    assert (tmp_path / "y.md").read_text(encoding="utf-8") == "héllo\n"
    assert (tmp_path / "empty.txt").read_text() == ""
    assert not list(tmp_path.rglob("*.tmp"))


def test_unserialisable_json_leaves_the_old_file(tmp_path):
    path = tmp_path / "x.json"
    path.write_text("old")
    with pytest.raises(TypeError):
        write_json_atomic(path, {"a": object()})
    assert path.read_text() == "old" and not list(tmp_path.glob(".*.tmp"))


def test_atomic_outputs_is_all_or_nothing(tmp_path):
    a, b = tmp_path / "a.json", tmp_path / "b.md"
    a.write_text("old a")
    b.write_text("old b")
    with pytest.raises(RuntimeError, match="boom"), atomic_outputs(a, b) as (ta, tb):
        ta.write_text("new a")
        raise RuntimeError("boom")  # b's part never written
    assert (a.read_text(), b.read_text()) == ("old a", "old b")
    with pytest.raises(RuntimeError, match="nothing was written"), atomic_outputs(a, b) as (ta, _):
        ta.write_text("new a")  # b forgotten
    assert (a.read_text(), b.read_text()) == ("old a", "old b")
    with atomic_outputs(a, b) as (ta, tb):
        ta.write_text("new a")
        tb.write_text("new b")
        assert (a.read_text(), b.read_text()) == ("old a", "old b")  # not before the end
    assert (a.read_text(), b.read_text()) == ("new a", "new b")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "b.md"]


def test_a_directory_in_place_is_refused_before_writing(tmp_path):
    (tmp_path / "d.json").mkdir()
    with pytest.raises(ValueError, match="directory"), \
            atomic_outputs(tmp_path / "x.txt", tmp_path / "d.json"):
        pass
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.json"]
    with pytest.raises(ValueError, match="twice"):
        with atomic_outputs(tmp_path / "x", tmp_path / "x"):
            pass


def test_save_figure_atomic(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    save_figure_atomic(fig, tmp_path / "f.png", dpi=50)
    plt.close(fig)
    assert (tmp_path / "f.png").read_bytes()[:8] == PNG_MAGIC
    assert [p.name for p in tmp_path.iterdir()] == ["f.png"]


def test_git_dirty_ignores_results_but_not_code(tmp_path, monkeypatch):
    """Provenance's dirty flag speaks of the code: an output rewritten under results/ leaves a
    committed tree clean, a changed source file does not."""
    import subprocess

    from experiments import provenance

    def git(*args):
        subprocess.run(["git", *args], cwd=tmp_path, check=True, capture_output=True)

    (tmp_path / "results").mkdir()
    (tmp_path / "pkg").mkdir()
    (tmp_path / "results" / "table1.json").write_text("{}\n")
    (tmp_path / "pkg" / "code.py").write_text("x = 1\n")
    git("init", "-q")
    git("add", "-A")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "init")
    monkeypatch.setattr(provenance, "_REPO", tmp_path / "pkg")
    assert provenance.git_dirty() is False
    (tmp_path / "results" / "table1.json").write_text('{"new": 1}\n')
    assert provenance.git_dirty() is False
    (tmp_path / "pkg" / "code.py").write_text("x = 2\n")
    assert provenance.git_dirty() is True
