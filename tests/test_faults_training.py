"""Training under faults, through the CLI: ``train --resume`` checks what it resumes.

Each test reproduces one fault a user met with ``ogmbench train`` and checks the exit status
and the one-line message, or the step the run continued from. The model is the cheapest the
other training tests use (a tiny PredNet on a 32 x 32 synthetic store, batch 2, one thread),
so a run of a few steps takes well under a second once torch is imported; only the
``kill -9`` test starts a process of its own. docs/build.md, "Training runs under faults",
lists every case.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from ogmbench.cli.main import main
from ogmbench.grid import GridSpec
from tests.conftest import SceneSpec
from tests.test_faults import assert_one_line_error, tree_digest

REPO = Path(__file__).resolve().parents[1]
TINY_PREDNET = {"stack_sizes": [1, 4, 8], "r_stack_sizes": [1, 4, 8], "a_filt_sizes": [3, 3],
                "ahat_filt_sizes": [3, 3, 3], "r_filt_sizes": [3, 3, 3], "batch_size": 2,
                "val_windows": 0, "num_threads": 1}


def _store(make_store, grid: int = 32) -> str:
    return str(make_store({"tr": SceneSpec(frames=40, split="train")},
                          grid=GridSpec(grid, grid, 1.0)).path)


def _config(tmp_path: Path, **fields) -> Path:
    path = tmp_path / "cfg.json"
    path.write_text(json.dumps({**TINY_PREDNET, "max_steps": 2, "checkpoint_every": 44,
                                **fields}))
    return path


def _args(store, config, run, *extra) -> list[str]:
    return ["train", "--model", "prednet", "--store", str(store), "--config", str(config),
            "--out", str(run), "--accelerator", "cpu", "--no-progress", *extra]


def _train(*args):
    result = CliRunner().invoke(main, _args(*args))
    assert result.exit_code == 0, result.output
    return result


def _summary(run: Path) -> dict:
    return json.loads((run / "train_summary.json").read_text())


def _step_of(ckpt: Path) -> int:
    return int(torch.load(ckpt, map_location="cpu", weights_only=True)["global_step"])


def _stop_at(run: Path, step: int) -> None:
    """The run folder as a run stopped right after its step-``step`` checkpoint leaves it."""
    ckpts = run / "checkpoints"
    for path in ckpts.glob("*step=*.ckpt"):
        if int(path.stem.rsplit("step=", 1)[1]) > step:
            path.unlink()
    shutil.copy(next(ckpts.glob(f"*step={step}.ckpt")), ckpts / "last.ckpt")
    (run / "prednet.safetensors").unlink()


def test_resume_with_another_store_is_refused(make_store, tmp_path):
    store, config, run = _store(make_store), _config(tmp_path), tmp_path / "run"
    _train(store, config, run)
    before = tree_digest(run)
    for other, differ in ((_store(make_store, grid=64), "grid"),   # another grid
                          (_store(make_store), "store_id")):        # the same scenes, rebuilt
        result = CliRunner().invoke(main, _args(other, config, run, "--resume"))
        assert_one_line_error(result, str(Path(store).resolve()), str(Path(other).resolve()),
                              differ)
        assert tree_digest(run) == before, "a refused resume changed the run folder"
    # the recorded store resumes; a run folder from before the record resumes unchecked
    _train(store, config, run, "--resume")
    (run / "store.json").unlink()
    _train(store, config, run, "--resume")
    assert json.loads((run / "store.json").read_text())["path"] == str(Path(store).resolve())


def test_a_short_run_stopped_early_resumes(make_store, tmp_path):
    """``--max-steps 8`` with the config's ``checkpoint_every: 44``: checkpoints every 2 steps
    (a quarter of the run), so a run killed at step 3 resumes from step 2."""
    store, config, run = _store(make_store), _config(tmp_path), tmp_path / "run"
    _train(store, config, run, "--max-steps", "8")
    ckpts = sorted(p.name for p in (run / "checkpoints").glob("*step=*.ckpt"))
    assert ckpts == [f"epoch=0-step={s}.ckpt" for s in (2, 4, 6, 8)]
    assert _step_of(run / "checkpoints" / "last.ckpt") == 8
    _stop_at(run, 2)
    _train(store, config, run, "--max-steps", "8", "--resume")
    summary = _summary(run)
    assert summary["resumed_from_step"] == 2 and summary["steps"] == 8


def test_kill_9_during_a_checkpoint_write_resumes_from_the_one_before(make_store, tmp_path):
    """Killed between fsync and rename of the second ``last.ckpt`` (the 4th checkpoint file:
    step-1 file, last, step-2 file, last): ``last.ckpt`` is the whole step-1 checkpoint, the
    orphan temp file is removed by the resume, which continues from step 1."""
    store, run = _store(make_store), tmp_path / "run"
    config = _config(tmp_path, checkpoint_every=1)
    pause_file = tmp_path / "paused.pid"
    env = {**os.environ, "OGMBENCH_PAUSE_AT": "checkpoint-before-rename:4",
           "OGMBENCH_PAUSE_FILE": str(pause_file), "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "ogmbench.cli.main", *_args(store, config, run,
                                                                      "--max-steps", "4")],
                            cwd=REPO, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 180
        while not pause_file.is_file():
            assert proc.poll() is None, proc.communicate()[0]
            assert time.monotonic() < deadline, "the run never reached the pause point"
            time.sleep(0.1)
        assert int(pause_file.read_text()) == proc.pid
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    ckpts = run / "checkpoints"
    assert [p.name for p in ckpts.glob(".last.ckpt.*.tmp")], "no temp file: not killed mid-write"
    assert _step_of(ckpts / "last.ckpt") == 1 and _step_of(ckpts / "epoch=0-step=2.ckpt") == 2
    _train(store, config, run, "--max-steps", "4", "--resume")
    summary = _summary(run)
    assert summary["resumed_from_step"] == 1 and summary["steps"] == 4
    assert not list(ckpts.glob(".*.tmp"))
    assert _step_of(ckpts / "last.ckpt") == 4


def test_a_truncated_last_ckpt_is_named_truncated(make_store, tmp_path):
    store, run = _store(make_store), tmp_path / "run"
    config = _config(tmp_path, checkpoint_every=1)
    _train(store, config, run, "--max-steps", "4")
    last = run / "checkpoints" / "last.ckpt"
    whole = last.read_bytes()
    for size in (len(whole) // 2, 0):
        last.write_bytes(whole[:size])
        line = assert_one_line_error(CliRunner().invoke(main, _args(
            store, config, run, "--max-steps", "4", "--resume")),
            f"{last} is truncated ({size} bytes)", "epoch=0-step=4.ckpt (step 4)")
        assert "weights_only" not in line
    for path in (run / "checkpoints").glob("*step=*.ckpt"):
        path.unlink()
    assert_one_line_error(CliRunner().invoke(main, _args(
        store, config, run, "--max-steps", "4", "--resume")),
        "is truncated (0 bytes)", "no complete step checkpoint")


def test_a_moved_run_folder_resumes_from_its_own_newest_checkpoint(make_store, tmp_path):
    store, config = _store(make_store), _config(tmp_path, checkpoint_every=1)
    first, moved = tmp_path / "run", tmp_path / "elsewhere" / "run"
    _train(store, config, first, "--max-steps", "4")
    _stop_at(first, 2)
    moved.parent.mkdir()
    shutil.move(first, moved)
    _train(store, config, moved, "--max-steps", "4", "--resume")
    assert _summary(moved)["resumed_from_step"] == 2 and _summary(moved)["steps"] == 4
    ckpts = moved / "checkpoints"
    assert not list(ckpts.glob("last-v*.ckpt"))
    assert _step_of(ckpts / "last.ckpt") == 4
    # a second resume continues from where the first one got to, not from the copied step 2
    copy = tmp_path / "copy"
    shutil.copytree(moved, copy)
    _train(store, config, copy, "--max-steps", "4", "--resume")
    assert _summary(copy)["resumed_from_step"] == 4
    assert not list((copy / "checkpoints").glob("last-v*.ckpt"))


def test_checkpoint_interval_is_cut_to_a_quarter_in_whole_units():
    from ogmbench.models.training import checkpoint_interval

    assert checkpoint_interval(44, 30) == 7          # killed at step 9: step 7 is kept
    assert checkpoint_interval(500, 100_000) == 500   # long runs keep their interval
    assert checkpoint_interval(2, 2) == 1
    # LOPR's autoencoder: two optimizer steps per iteration, checkpoints on whole iterations
    assert checkpoint_interval(2 * 500, 2 * 30, unit=2) == 14
    assert checkpoint_interval(2 * 3, 2 * 3, unit=2) == 2
    assert checkpoint_interval(2 * 2, 2 * 2, unit=2) == 2


@pytest.mark.parametrize("value, hits", [("other", None), ("p:2", 2), ("p", 1)])
def test_pause_point_pauses_only_at_its_hit(monkeypatch, tmp_path, value, hits):
    """In-process, with the stop replaced by an exception."""
    from ogmbench import hooks

    class Paused(Exception):
        pass

    def stop():
        raise Paused

    monkeypatch.setattr(hooks, "_hits", {})
    monkeypatch.setattr(hooks, "_stop", stop)
    monkeypatch.setenv("OGMBENCH_PAUSE_AT", value)
    monkeypatch.setenv("OGMBENCH_PAUSE_FILE", str(tmp_path / "pid"))
    for hit in range(1, 4):
        if hit == hits:
            with pytest.raises(Paused):
                hooks.pause_point("p")
            assert int((tmp_path / "pid").read_text()) == os.getpid()
        else:
            hooks.pause_point("p")
    assert (tmp_path / "pid").exists() == (hits is not None)
