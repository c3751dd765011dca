"""Sharded evaluation: n shards merged equal one process (also as Ray tasks); bad merges are
refused with one line."""
from __future__ import annotations

import json

import pytest
from click.testing import CliRunner
from test_agent_metrics import GRID, crossing_cars_store

from ogmbench.evaluation.evaluate import EvalConfig, evaluate
from ogmbench.evaluation.shards import MergeError, evaluate_sharded, merge_shards, shard_scenes
from baselines.cv_agents import CvAgents

CONFIG = EvalConfig(bootstrap_resamples=50, stride=3)


def five_scenes_store(path):
    """Five test scenes, each a car crossing at its own speed beside a wall."""
    return crossing_cars_store(path, [(f"s{k}", "test", speed, 5.0 - k, -14.0)
                                      for k, speed in enumerate((2.0, 4.0, 6.0, 3.0, 7.0))],
                               frames=45)


def figures(results) -> dict:
    """Everything but the timings, the creation time, the command and the machine."""
    d = results.to_dict()
    for key in ("created", "timing", "latency_ms_per_window", "command", "machine", "shard"):
        d.pop(key, None)
    return d


@pytest.fixture(scope="module")
def sharded(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("shards")
    store = five_scenes_store(tmp / "s.zarr")
    whole = evaluate(CvAgents(grid=GRID), store, CONFIG, out=tmp / "whole.json", progress=False)
    shards = [evaluate(CvAgents(grid=GRID), store, EvalConfig(**{**vars(CONFIG), "shard": (i, 3)}),
                       out=tmp / f"part{i}.json", progress=False) for i in (1, 2, 3)]
    return tmp, store, whole, shards


def test_shards_are_contiguous_blocks_of_whole_scenes(sharded):
    _, store, _, shards = sharded
    blocks = [shard_scenes(store, "test", i, 3) for i in (1, 2, 3)]
    assert sum(blocks, []) == store.scene_names("test") and all(blocks)
    assert [s.store.scenes for s in shards] == blocks
    with pytest.raises(MergeError, match="has no scene"):
        shard_scenes(store, "test", 6, 6)


def test_three_shards_merged_equal_one_process(sharded):
    tmp, _, whole, shards = sharded
    merged = merge_shards([tmp / f"part{i}.json" for i in (3, 1, 2)])   # any order
    assert figures(merged) == figures(whole)
    assert merged.metrics.best_of_k.IS["IS_5->30"].se is not None
    assert merged.metrics.best_of_k.agents.horizons["moving_recall"]["5->30"].mean == \
        whole.metrics.best_of_k.agents.horizons["moving_recall"]["5->30"].mean
    assert merged.motion == whole.motion and whole.motion["cells"]["slow"] > 0


def test_the_merge_cli_writes_the_whole_run(sharded):
    from ogmbench.cli.main import main

    tmp, _, whole, _ = sharded
    out = tmp / "merged-ogmbench.cli.json"
    result = CliRunner().invoke(main, ["merge", *(str(tmp / f"part{i}.json") for i in (1, 2, 3)),
                                       "--out", str(out)])
    assert result.exit_code == 0, result.output
    from ogmbench.evaluation.evaluate import load_results
    assert figures(load_results(out)) == figures(whole)


def test_mismatched_merges_are_refused_with_one_line(sharded, tmp_path):
    from ogmbench.cli.main import main
    from baselines.cv_warp import CvWarp

    tmp, store, _, _ = sharded
    parts = [str(tmp / f"part{i}.json") for i in (1, 2, 3)]
    other = tmp_path / "warp2.json"
    evaluate(CvWarp(grid=GRID), store, EvalConfig(**{**vars(CONFIG), "shard": (2, 3)}),
             out=other, progress=False)
    overlapping = tmp_path / "overlap.json"
    data = json.loads((tmp / "part1.json").read_text())
    data["shard"]["index"] = 2          # shard 1's scenes, claiming to be shard 2
    overlapping.write_text(json.dumps(data))
    cases = {
        "another model": [parts[0], str(other), parts[2]],
        "shard 1/3 again": [parts[0], parts[0], parts[1]],
        "missing": parts[:2],
        "overlapping shards": [parts[0], str(overlapping), parts[2]],
        "not a shard": [str(tmp / "whole.json"), parts[1]],
    }
    for words, files in cases.items():
        result = CliRunner().invoke(main, ["merge", *files, "--out", str(tmp_path / "m.json")])
        assert result.exit_code == 1 and words in result.output, (words, result.output)
        assert len(result.output.strip().splitlines()) == 1 and "Traceback" not in result.output
    assert not (tmp_path / "m.json").exists()


def test_shards_run_as_ray_tasks_merge_equal_one_process(sharded, tmp_path):
    pytest.importorskip("ray")
    _, store, whole, _ = sharded
    out = evaluate_sharded("cv-agents", store.path, CONFIG, 3, out=tmp_path / "ray.json",
                           executor="ray")
    from ogmbench.evaluation.evaluate import load_results
    merged = load_results(out)
    assert figures(merged) == figures(whole)
    assert sorted(p.name for p in tmp_path.glob("ray.shard-*.json")) == [
        f"ray.shard-{i}-of-3.json" for i in (1, 2, 3)]


def test_shard_auto_takes_the_rank_and_writes_its_own_file(sharded, tmp_path):
    from ogmbench.cli.main import main
    from ogmbench.evaluation.evaluate import load_results

    tmp, store, whole, _ = sharded
    for rank in range(3):
        result = CliRunner().invoke(main, [
            "evaluate", "--model", "cv-agents", "--store", str(store.path), "--stride", "3",
            "--shard", "auto", "--out", str(tmp_path / "r.json"), "--no-progress"],
            env={"RANK": str(rank), "WORLD_SIZE": "3"})
        assert result.exit_code == 0, result.output
    files = sorted(tmp_path.glob("r.shard-*-of-3.json"))
    assert [f.name for f in files] == [f"r.shard-{i}-of-3.json" for i in (1, 2, 3)]
    merged = merge_shards(files)
    assert merged.metrics.best_of_k.IS["IS_5->30"].mean == pytest.approx(
        whole.metrics.best_of_k.IS["IS_5->30"].mean, abs=0)
    bad = CliRunner().invoke(main, ["evaluate", "--model", "cv-agents", "--store",
                                    str(store.path), "--shard", "4/3"])
    assert bad.exit_code == 2 and "1 <= I <= N" in bad.output
