"""Agent metrics: a car crossing at a known speed, a brute-force NumPy computation on a built
store, the boxes never reaching a model, and older stores / results still read."""
from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
import torch

from ogmbench.data.agent_boxes import scene_boxes
from ogmbench.data.sources.base import AgentBoxes
from ogmbench.data.store import OgmStore, probability_to_uint8, uint8_to_probability
from ogmbench.evaluation.evaluate import EvalConfig, evaluate
from ogmbench.evaluation.results import Results
from ogmbench.grid import GridSpec
from ogmbench.models.windows import WindowConfig, WindowDataset
from baselines.last_frame import LastFrame

GRID = GridSpec(64, 64, 0.5)
CAR_LENGTH, CAR_WIDTH = 4.5, 2.0


def footprint(grid, x, y, length, width, yaw=0.0):
    """<np.bool_: H, W> cells whose centre lies inside the box (brute force over all cells)."""
    xs, ys = grid.cell_centres()
    c, s = np.cos(yaw), np.sin(yaw)
    dx, dy = xs - x, ys - y
    return (np.abs(c * dx + s * dy) <= length / 2) & (np.abs(-s * dx + c * dy) <= width / 2)


def crossing_car_store(path, speed=3.0, frames=50, boxes_fn=None):
    """One test scene: a static wall, and a car of 4.5 x 2 m driving along +x at ``speed`` m/s
    (ego at rest); the truth grid has every cell of the car occupied, the rest free."""
    return crossing_cars_store(path, [("crossing", "test", speed, 5.0, -12.0)], frames, boxes_fn)


def crossing_cars_store(path, scenes, frames=50, boxes_fn=None):
    """Scenes ``(name, split, speed, y, x0)``: each a static wall and a car of 4.5 x 2 m driving
    along +x at ``speed`` m/s from ``x0`` at ``y`` (ego at rest), every box tracked."""
    store = OgmStore.create(path, source="synthetic-test", grid=GRID)
    for k, (name, split, speed, y, x0) in enumerate(scenes):
        ts = 1_000_000 * (k + 1) + 100_000 * np.arange(frames, dtype=np.int64)
        ogm = np.full((frames, *GRID.shape), 0.05, np.float32)
        per_frame = []
        for t in range(frames):
            x = x0 + speed * 0.1 * t
            ogm[t][footprint(GRID, x, y, CAR_LENGTH, CAR_WIDTH)] = 0.97
            ogm[t, 2, 10:50] = 0.97  # a wall (static structure)
            boxes = AgentBoxes(center=np.array([[x, y, 0.8]]),
                               size=np.array([[CAR_LENGTH, CAR_WIDTH, 1.6]]), yaw=np.zeros(1),
                               velocity=np.array([[speed, 0.0]]), category=("vehicle.car",),
                               instance=(f"car-{k + 1}",))
            if boxes_fn is not None:
                boxes = boxes_fn(t, boxes)
            per_frame.append((boxes, np.full(len(boxes), 40, np.int32)))
        store.write_scene(name, ogm=probability_to_uint8(ogm), timestamp_us=ts,
                          ego_pose=np.tile(np.eye(4), (frames, 1, 1)), split=split,
                          boxes=scene_boxes(per_frame))
    return store


class Oracle:
    """Predicts the truth itself (looked up in the store by the last past timestamp)."""

    name = "oracle"
    stochastic = False
    inputs = ("ogm",)

    def __init__(self, store):
        scene = store.scene("crossing")
        self.ogm = uint8_to_probability(np.asarray(scene.ogm[:]))
        self.ts = np.asarray(scene.timestamp_us[:])

    def predict(self, batch, horizon, num_samples):
        out = []
        for ts in batch["timestamp_us"].numpy():
            last = int(np.searchsorted(self.ts, ts[-1]))
            out.append(self.ogm[last + 1:last + 1 + horizon])
        return torch.from_numpy(np.stack(out)[:, None].copy())


def test_a_crossing_car_fades_from_last_frame_once_it_has_moved_a_box_length(tmp_path):
    speed = 3.0
    store = crossing_car_store(tmp_path / "s.zarr", speed=speed)
    cfg = EvalConfig(bootstrap_resamples=10)
    last = evaluate(LastFrame(), store, cfg, progress=False).metrics.best_of_k.agents
    truth = evaluate(Oracle(store), store, cfg, progress=False).metrics.best_of_k.agents
    moved = speed * 0.1 * np.arange(1, 31)  # metres travelled since the last past frame
    curve = np.array(last.per_frame["moving_recall"])
    assert np.all(curve[moved >= CAR_LENGTH] == 0.0)       # a whole box length: gone
    assert np.all(curve[moved < CAR_LENGTH / 2] == 1.0)  # half of it still overlapping
    assert truth.per_frame["moving_recall"] == [1.0] * 30
    assert truth.horizons["moving_recall"]["5->30"].mean == 1.0
    assert truth.horizons["agent_cell_recall"]["5->30"].mean == 1.0
    # the car is "slow" (<= 5 m/s): the fast group has nothing to score
    assert truth.scored["slow"] > 0 and truth.scored["fast"] == 0
    assert truth.horizons["recall_fast"]["5->30"].mean is None
    # the static wall is kept by last-frame in every frame
    assert last.horizons["static_cell_recall"]["5->30"].mean == 1.0


def test_a_fast_car_counts_in_the_fast_group(tmp_path):
    store = crossing_car_store(tmp_path / "s.zarr", speed=8.0, frames=40)
    agents = evaluate(LastFrame(), store, EvalConfig(bootstrap_resamples=10),
                      progress=False).metrics.best_of_k.agents
    assert agents.scored["fast"] > 0 and agents.scored["slow"] == 0
    assert agents.per_frame["recall_fast"] == agents.per_frame["moving_recall"]


def brute_force_agent_metrics(store, split, past, future, pred_fn, thr=0.85, share=0.25,
                              margin_cells=0.5):
    """Per window, pooled over frames 1..future: moving-agent recall, agent-cell and
    static-cell occupied recall, from the store's arrays, box by box over every cell."""
    grid = store.grid
    out = {"moving_recall": [], "agent_cell_recall": [], "static_cell_recall": []}
    for name in store.scene_names(split):
        scene = store.scene(name)
        ogm = uint8_to_probability(np.asarray(scene.ogm[:]))
        b = scene.boxes()
        for start in range(scene.num_frames - past - future + 1):
            pred = pred_fn(ogm[start:start + past], future)
            kept = scored = a_hit = a_tot = s_hit = s_tot = 0
            for t in range(future):
                frame = start + past + t
                truth_occ = ogm[frame] >= thr
                pred_occ = pred[t] >= thr
                moving_any = np.zeros(grid.shape, bool)
                moving_visible = np.zeros(grid.shape, bool)
                for row in b.boxes[b.frame(frame)]:
                    m = 2 * margin_cells * grid.resolution
                    mask = footprint(grid, row[0], row[1], row[3] + m, row[4] + m, row[6])
                    if not mask.any():
                        r, c, ok = grid.cells_from_ego(np.array([[row[0]], [row[1]]]))
                        if ok[0]:
                            mask[r[0], c[0]] = True
                    speed = np.hypot(row[7], row[8])
                    if not speed > 0.5:
                        continue
                    moving_any |= mask
                    n_truth = (truth_occ & mask).sum()
                    if n_truth == 0:
                        continue
                    moving_visible |= mask
                    scored += 1
                    kept += (pred_occ & mask).sum() >= share * n_truth
                a_tot += (truth_occ & moving_visible).sum()
                a_hit += (truth_occ & moving_visible & pred_occ).sum()
                s_tot += (truth_occ & ~moving_any).sum()
                s_hit += (truth_occ & ~moving_any & pred_occ).sum()
            out["moving_recall"].append(kept / scored if scored else None)
            out["agent_cell_recall"].append(a_hit / a_tot if a_tot else None)
            out["static_cell_recall"].append(s_hit / s_tot if s_tot else None)
    return out


def test_agent_metrics_agree_with_a_numpy_computation_on_a_built_store(sim_nuscenes_store):
    store = OgmStore.open(sim_nuscenes_store)
    split = store.scene(store.scene_names()[0]).split
    past, future = 5, 30
    res = evaluate(LastFrame(), store, EvalConfig(split=split, bootstrap_resamples=10),
                   progress=False)
    want = brute_force_agent_metrics(store, split, past, future,
                                     lambda p, f: np.repeat(p[-1:], f, axis=0))
    assert len(want["moving_recall"]) == res.windows.count
    assert sum(v is not None for v in want["moving_recall"]) > 0  # moving agents were scored
    for metric, values in want.items():
        got = res.per_window[f"{metric}_5->30_best"]
        assert [v is None for v in got] == [v is None for v in values], metric
        np.testing.assert_allclose([v for v in got if v is not None],
                                   [v for v in values if v is not None], atol=1e-12)
        finite = [v for v in values if v is not None]
        assert res.metrics.best_of_k.agents.horizons[metric]["5->30"].mean == \
            pytest.approx(np.mean(finite))


def test_best_of_k_agent_metrics_are_the_best_is_samples(tmp_path):
    """A stochastic model whose sample 1 is the truth and sample 0 an empty grid: best-of-K
    picks sample 1 (lower IS) and its agent recall is 1; the sample mean is the mean of both."""
    store = crossing_car_store(tmp_path / "s.zarr")
    oracle = Oracle(store)

    class TwoSamples:
        name, stochastic, inputs = "two", True, ("ogm",)

        def predict(self, batch, horizon, num_samples):
            good = oracle.predict(batch, horizon, 1)
            empty = torch.full_like(good, 0.05)
            return torch.cat([empty, good] * (num_samples // 2), dim=1)

    res = evaluate(TwoSamples(), store, EvalConfig(samples=2, bootstrap_resamples=10),
                   progress=False)
    assert set(res.per_window["best_sample"]) == {1}
    assert res.metrics.best_of_k.agents.horizons["moving_recall"]["5->30"].mean == 1.0
    assert res.metrics.sample_mean.agents.horizons["moving_recall"]["5->30"].mean == 0.5


def test_future_boxes_reach_the_evaluator_only(tmp_path):
    """Boxes encode their frame in x; no batch part a model gets carries boxes, and the
    evaluator's future_boxes are exactly those of frames start+P .. start+P+F-1."""
    def stamp(t, boxes):
        return AgentBoxes(center=np.array([[1000.0 + t, 0.0, 0.0]]), size=boxes.size,
                          yaw=boxes.yaw, velocity=boxes.velocity, category=boxes.category,
                          instance=boxes.instance)

    store = crossing_car_store(tmp_path / "s.zarr", boxes_fn=stamp)
    seen = []

    class Spy:
        name, stochastic, inputs = "spy", False, ("ogm", "ego_pose")

        def predict(self, batch, horizon, num_samples):
            seen.append(batch)
            last = batch["ogm"][:, -1]
            return last[:, None, None].expand(-1, 1, horizon, -1, -1).contiguous()

    evaluate(Spy(), store, EvalConfig(batch_size=4, bootstrap_resamples=10), progress=False)
    for batch in seen:
        assert set(batch) == {"ogm", "timestamp_us", "ego_pose"}
        for key in ("ogm", "ego_pose"):  # nothing holds a box value (x = 1000 + frame)
            assert not torch.any(batch[key].double() >= 1000.0)
    ds = WindowDataset(store, "test", WindowConfig.for_evaluation())
    assert ds.has_boxes and "boxes" not in ds[0]["past"] and "boxes" not in ds[0]["future"]
    for i in range(len(ds)):
        _, start = ds.window(i)
        xs = [float(b[0, 0]) for b in ds.future_boxes(i)]
        assert xs == [1000.0 + f for f in range(start + 5, start + 35)]


def test_agent_metrics_off_and_stores_without_boxes(tmp_path, make_store):
    from conftest import SceneSpec

    store = crossing_car_store(tmp_path / "s.zarr")
    off = evaluate(LastFrame(), store, EvalConfig(agent_metrics=False, bootstrap_resamples=10),
                   progress=False)
    assert off.metrics.best_of_k.agents is None and off.protocol.agent_metrics is None
    plain = make_store({"a": SceneSpec(frames=40)})  # written without boxes
    res = evaluate(LastFrame(), plain, EvalConfig(bootstrap_resamples=10), progress=False)
    assert res.metrics.best_of_k.agents is None
    path = res.to_json(tmp_path / "r.json")
    assert Results.from_json(path).metrics.best_of_k.agents is None


def test_format_2_results_are_read_without_agent_metrics(tmp_path):
    store = crossing_car_store(tmp_path / "s.zarr")
    res = evaluate(LastFrame(), store, EvalConfig(bootstrap_resamples=10), progress=False)
    data = res.to_dict()
    assert data["format_version"] == 3
    data["format_version"] = 2
    for sel in ("best_of_k", "sample_mean"):
        del data["metrics"][sel]["agents"]
    del data["protocol"]["agent_metrics"]
    old = tmp_path / "old.json"
    old.write_text(json.dumps(data))
    back = Results.from_json(old)
    assert back.format_version == 2 and back.metrics.best_of_k.agents is None
    assert back.metrics.best_of_k.IS == res.metrics.best_of_k.IS
    again = Results.from_json(res.to_json(tmp_path / "new.json"))
    assert again.metrics.best_of_k.agents == res.metrics.best_of_k.agents


def test_leaderboard_agent_columns_and_the_recall_figure(tmp_path, make_store):
    import csv

    from click.testing import CliRunner
    from conftest import SceneSpec

    from ogmbench.cli.main import main
    from ogmbench.evaluation.figures import plot_agent_recall_vs_horizon
    from ogmbench.evaluation.leaderboard import write_leaderboard

    store = crossing_car_store(tmp_path / "s.zarr")
    a = evaluate(LastFrame(), store, EvalConfig(bootstrap_resamples=10), progress=False)
    a.to_json(tmp_path / "a.json")
    csv_path, md_path = write_leaderboard([tmp_path / "a.json"], tmp_path / "lb.csv")
    row = next(csv.DictReader(open(csv_path)))
    want = a.metrics.best_of_k.agents.horizons["moving_recall"]["5->30"].mean
    assert float(row["MAR_5->30"]) == pytest.approx(want)
    assert float(row["static_cell_recall_5->30"]) == 1.0 and row["MAR_fast_5->30"] == ""
    assert "Agents (best-of-K)" in md_path.read_text()
    png = plot_agent_recall_vs_horizon([tmp_path / "a.json"], tmp_path / "mar.png")
    assert png.stat().st_size > 1000
    # through the CLI; a store without boxes gives a run without agent metrics: one line
    plain = make_store({"x": SceneSpec(frames=40)})
    evaluate(LastFrame(), plain, EvalConfig(bootstrap_resamples=10),
             progress=False).to_json(tmp_path / "plain.json")
    result = CliRunner().invoke(main, ["plot", str(tmp_path / "plain.json"), "--metric",
                                       "moving_recall", "--out", str(tmp_path / "x.png")])
    assert result.exit_code == 1 and "no run has agent metrics" in result.output
    assert len(result.output.strip().splitlines()) == 1


def test_strip_outlines_the_true_moving_boxes():
    from ogmbench.evaluation.figures import _outline_rgb, box_outline_pixels, ogm_to_rgb

    grid = GridSpec(64, 64, 0.5)
    moving = np.array([[2.0, 3.0, 0, 4.0, 2.0, 1.5, 0.0, 3.0, 0.0]], np.float32)
    parked = np.array([[-8.0, -8.0, 0, 4.0, 2.0, 1.5, 0.0, 0.0, 0.0]], np.float32)
    corners = box_outline_pixels(np.concatenate([moving, parked]), grid)
    assert len(corners) == 1  # only the moving box
    # x in [0, 4], y in [2, 4] m -> columns 32..40, rows 24..28 (pixel centres, -0.5)
    np.testing.assert_allclose(corners[0][:, 0].min(), 31.5)
    np.testing.assert_allclose(corners[0][:, 0].max(), 39.5)
    np.testing.assert_allclose(corners[0][:, 1].min(), 23.5)
    np.testing.assert_allclose(corners[0][:, 1].max(), 27.5)
    tile = _outline_rgb(ogm_to_rgb(np.full(grid.shape, 0.05, np.float32)), corners)
    magenta = np.all(tile == (255, 0, 255), axis=-1)
    assert magenta.any() and not magenta[:20].any() and not magenta[:, :28].any()


def test_scene_slices_count_what_each_frame_counts_alone(sim_nuscenes_store):
    """SceneAgents.window_counts (one slice per window) equals FrameAgents.counts frame by
    frame, for random predictions over every window start."""
    from ogmbench.evaluation.agent_metrics import FrameAgents, SceneAgents

    store = OgmStore.open(sim_nuscenes_store)
    rng = np.random.default_rng(0)
    for name in store.scene_names():
        scene = store.scene(name)
        truth = uint8_to_probability(np.asarray(scene.ogm[:]))
        b = scene.boxes()
        frames = [FrameAgents.prepare(b.boxes[b.frame(t)], truth[t], store.grid, 0.85)
                  for t in range(len(truth))]
        joined = SceneAgents.join(frames)
        f = 7
        for first in range(0, len(truth) - f + 1, 5):
            pred = np.where(rng.random((3, f, *store.grid.shape)) < 0.3, 0.9, 0.1).astype(np.float32)
            pred[0] = truth[first:first + f]
            got = joined.window_counts(first, f, pred.reshape(3, -1), 0.85)
            for t in range(f):
                want = frames[first + t].counts(pred[:, t].reshape(3, -1), 0.85)
                np.testing.assert_array_equal(got[:, t], want)


@settings(max_examples=60, deadline=None)
@given(k=st.integers(1, 3), n=st.integers(1, 40), m=st.integers(0, 60),
       cuts=st.lists(st.integers(0, 60), max_size=8), seed=st.integers(0, 2**16))
def test_count_at_least_equals_numpy_gather_and_segment_sums(k, n, m, cuts, seed):
    """The numba segmented count equals the NumPy gather + cumulative-sum oracle, including
    empty segments, repeated indices and values exactly at the threshold."""
    from ogmbench.evaluation.agent_metrics import count_at_least

    def segment_sums(hit, bounds):  # the NumPy oracle: cumulative sums at the bounds
        cs = np.zeros((hit.shape[0], hit.shape[1] + 1), dtype=np.int64)
        np.cumsum(hit, axis=1, out=cs[:, 1:])
        return cs[:, bounds[1:]] - cs[:, bounds[:-1]]

    rng = np.random.default_rng(seed)
    thr = np.float32(0.85)
    pred = rng.choice(np.array([0.1, 0.85, 0.9], np.float32), size=(k, n))
    idx = rng.integers(0, n, size=m).astype(np.int64)
    bounds = np.array(sorted({0, m, *[c for c in cuts if c <= m]}), dtype=np.int64)
    want = segment_sums(pred[:, idx] >= thr, bounds)
    got = count_at_least(pred, idx, bounds, thr)
    np.testing.assert_array_equal(got, want)
    assert got.sum() == (pred[:, idx] >= thr).sum()
