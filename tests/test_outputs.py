"""--out never destroys what it should not (evaluate, leaderboard), through the CLI."""
import errno
import json
import os

import pytest
from click.testing import CliRunner

from ogmbench.cli.main import main
from ogmbench.grid import GridSpec
from ogmbench.outputs import OutputError, write_atomic
from tests.conftest import SceneSpec, write_synthetic_store

GRID = GridSpec(32, 32, 1.0)


@pytest.fixture
def store(tmp_path):
    return write_synthetic_store(tmp_path / "s.zarr", {"a": SceneSpec(frames=40, split="test")}, grid=GRID)


def evaluate(store, out, *extra):
    return CliRunner().invoke(main, ["evaluate", "--model", "last-frame", "--store", str(store.path),
                                     "--max-windows", "2", "--out", str(out), "--no-progress", *extra])


def one_line_error(result, *words):
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    lines = [x for x in result.output.splitlines() if x.strip()]
    assert len(lines) == 1 and all(w in lines[0] for w in words), result.output


def test_results_overwrite_only_results(store, tmp_path):
    notes = tmp_path / "notes.txt"
    notes.write_text("my notes")
    one_line_error(evaluate(store, notes), "notes.txt", "is not an ogmbench results file")
    assert notes.read_text() == "my notes"
    out = tmp_path / "r.json"
    assert evaluate(store, out).exit_code == 0
    first = json.loads(out.read_text())
    assert evaluate(store, out).exit_code == 0          # a results file is replaced
    from ogmbench.evaluation.results import RESULTS_FORMAT

    assert json.loads(out.read_text())["format"] == first["format"] == RESULTS_FORMAT
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_results_never_over_an_input(store, tmp_path):
    zarr_json = store.path / "zarr.json"
    before = zarr_json.read_bytes()
    one_line_error(evaluate(store, zarr_json), "inside one of the run's inputs")
    assert zarr_json.read_bytes() == before
    one_line_error(evaluate(store, store.path), "is one of the run's inputs")


def test_a_symlinked_temp_name_is_never_followed(store, tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    out = tmp_path / "r.json"
    os.symlink(victim, tmp_path / "r.json.tmp")
    assert evaluate(store, out).exit_code == 0
    assert victim.read_text() == "keep me" and json.loads(out.read_text())["format"] == "ogmbench-results"
    link = tmp_path / "link.json"
    os.symlink(victim, link)
    one_line_error(evaluate(store, link), "link.json", "symbolic link")
    assert victim.read_text() == "keep me"


def test_leaderboard_never_over_its_inputs(store, tmp_path):
    out = tmp_path / "r.json"
    assert evaluate(store, out).exit_code == 0
    before = out.read_bytes()
    r = CliRunner().invoke(main, ["leaderboard", str(out), "--out", str(out)])
    one_line_error(r, "one of the run's inputs")
    assert out.read_bytes() == before
    r = CliRunner().invoke(main, ["leaderboard", str(out), "--out", str(tmp_path / "lb.csv")])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(main, ["leaderboard", str(out), "--out", str(tmp_path / "lb.csv")])
    assert r.exit_code == 0, r.output                  # its own output is replaced
    (tmp_path / "other.csv").write_text("a,b\n1,2\n")
    r = CliRunner().invoke(main, ["leaderboard", str(out), "--out", str(tmp_path / "other.csv")])
    one_line_error(r, "other.csv", "is not an ogmbench leaderboard CSV")


def test_checkpoint_is_an_input(tmp_path):
    from ogmbench.outputs import check_output

    ckpt = tmp_path / "w.safetensors"
    ckpt.write_bytes(b"weights")
    with pytest.raises(OutputError, match="one of the run's inputs"):
        check_output(ckpt, "results", inputs=(tmp_path / "s.zarr", ckpt))


def test_a_failed_write_names_the_file_and_leaves_no_temp(tmp_path, monkeypatch):
    target = tmp_path / "r.json"
    target.write_text("old")

    def full(*_):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "replace", full)
    with pytest.raises(OutputError, match=r"r\.json: cannot write: No space left on device"):
        write_atomic(target, "new")
    assert target.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["r.json"]
