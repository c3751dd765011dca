"""Figures: IS against horizon, prediction strips (PNG/GIF), and a store viewer (PNG/GIF).

Rasters are drawn exactly as stored (the grid rule of ``ogmbench/grid.py``): row 0 at the top, so ego-left is up and
forward is right; nothing is flipped or rotated. OGMs are drawn as ``1 - p`` in grey: free white,
unknown grey, occupied black.
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterable, Sequence

import cv2
import matplotlib

matplotlib.use("Agg")  # files only; never a display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from PIL import Image  # noqa: E402

from ogmbench.data.store import OgmStore, StoreError  # noqa: E402
from ogmbench.errors import OgmbenchError  # noqa: E402
from ogmbench.evaluation.evaluate import EvalConfig, frame_scores, load_results  # noqa: E402
from ogmbench.evaluation.results import Results  # noqa: E402
from ogmbench.models.registry import load_forecaster  # noqa: E402
from ogmbench.models.windows import WindowConfig, WindowDataset  # noqa: E402

# Map layer colours (RGB) in layer order: drivable area, pedestrian crossing, stop line, others.
_LAYER_COLOURS = np.array([[150, 150, 150], [60, 120, 220], [220, 50, 50], [60, 180, 75],
                           [240, 170, 30], [145, 30, 180]], dtype=np.float32)


class FigureError(OgmbenchError, ValueError):
    """A figure that cannot be drawn from what was given."""


# --------------------------------------------------------------------------------------------
# Rendering helpers
# --------------------------------------------------------------------------------------------

def ogm_to_rgb(p: np.ndarray) -> np.ndarray:
    """<np.float32: H, W> probabilities -> <np.uint8: H, W, 3> (free white, occupied black)."""
    grey = np.rint(255.0 * (1.0 - np.clip(p, 0.0, 1.0))).astype(np.uint8)
    return np.repeat(grey[..., None], 3, axis=-1)


def map_to_rgb(layers: np.ndarray) -> np.ndarray:
    """<np.uint8: n_layers, H, W> (0 / nonzero) -> <np.uint8: H, W, 3>, later layers on top."""
    h, w = layers.shape[1:]
    rgb = np.full((h, w, 3), 255.0, dtype=np.float32)
    for i, layer in enumerate(layers):
        rgb[layer > 0] = _LAYER_COLOURS[i % len(_LAYER_COLOURS)]
    return rgb.astype(np.uint8)


def camera_to_rgb(image: np.ndarray) -> np.ndarray:
    """<np.uint8: 3, H, W> -> <np.uint8: H, W, 3>."""
    return np.ascontiguousarray(np.moveaxis(image, 0, -1))


def _labelled(tile: np.ndarray, label: str, scale: int) -> np.ndarray:
    """Upscale a tile by ``scale`` (nearest: cells stay square) and put a label strip above it."""
    big = np.repeat(np.repeat(tile, scale, axis=0), scale, axis=1)
    strip = np.full((16, big.shape[1], 3), 255, dtype=np.uint8)
    cv2.putText(strip, label, (2, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([strip, big], axis=0)


def _hstack(tiles: Sequence[np.ndarray], gap: int = 4) -> np.ndarray:
    h = max(t.shape[0] for t in tiles)
    sep = np.full((h, gap, 3), 255, dtype=np.uint8)
    padded = [np.pad(t, ((0, h - t.shape[0]), (0, 0), (0, 0)), constant_values=255) for t in tiles]
    out = [padded[0]]
    for t in padded[1:]:
        out += [sep, t]
    return np.concatenate(out, axis=1)


def _vstack(rows: Sequence[np.ndarray], gap: int = 4) -> np.ndarray:
    w = max(r.shape[1] for r in rows)
    padded = [np.pad(r, ((0, gap), (0, w - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    return np.concatenate(padded, axis=0)


def save_gif(frames: Sequence[np.ndarray], path: str | Path, fps: float = 10.0) -> Path:
    """Write <np.uint8: H, W, 3> frames as a looping GIF."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    images = [Image.fromarray(f) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps),
                   loop=0)
    return path


def _check_out(out: str | Path, allowed: tuple[str, ...]) -> Path:
    out = Path(out)
    if out.suffix.lower() not in allowed:
        raise FigureError(f"{out}: output must end in {' or '.join(allowed)}")
    return out


# --------------------------------------------------------------------------------------------
# IS against horizon
# --------------------------------------------------------------------------------------------

def run_label(run: Results) -> str:
    """Legend/row name of a run: its label, K when sampled, and the inputs beyond the OGM
    (``cv-warp [+ego_pose]``), so rows that use ego motion or other modalities are marked."""
    label = run.label or run.model.name
    if run.protocol.K > 1:
        label += f" (K={run.protocol.K})"
    extra = [m for m in run.model.inputs if m != "ogm"]
    return label + (f" [+{'+'.join(extra)}]" if extra else "")


def _save_figure(fig, out: Path) -> Path:
    """Lay ``fig`` out, write it to ``out`` (creating its folder) and free it."""
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out


def plot_is_vs_horizon(results_paths: Iterable[str | Path], out: str | Path, *,
                       selection: str = "best_of_k", title: str | None = None) -> Path:
    """Mean IS per future frame (± one standard error) for several runs, one line each.

    :param selection: ``"best_of_k"`` or ``"sample_mean"``.
    """
    out = _check_out(out, (".png",))
    if selection not in ("best_of_k", "sample_mean"):
        raise FigureError(f"selection must be best_of_k or sample_mean, got {selection!r}")
    runs = [load_results(p) for p in results_paths]
    if not runs:
        raise FigureError("no results files given")
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    for run in runs:
        curve = run.metrics.select(selection).IS_per_frame
        x, y = np.asarray(curve.seconds), np.asarray(curve.mean, dtype=float)
        line, = ax.plot(x, y, label=run_label(run))
        if curve.se is not None:
            se = np.asarray([np.nan if v is None else v for v in curve.se], dtype=float)
            ax.fill_between(x, y - se, y + se, color=line.get_color(), alpha=0.2, linewidth=0)
    ax.set_xlabel("prediction horizon (s)")
    ax.set_ylabel("IS per frame (lower is better)")
    ax.set_title(title or f"IS vs horizon ({selection.replace('_', ' ')}, "
                          f"{runs[0].windows.count} windows; band: ± scene-bootstrap SE)")
    ax.grid(alpha=0.3)
    ax.legend()
    return _save_figure(fig, out)


def plot_motion_fields(results_paths: Iterable[str | Path], out: str | Path, *,
                       window: int | None = None, every: int = 2,
                       min_arrow_m: float = 0.2) -> Path:
    """Displacement arrows at the motion horizon over the last past grid: the truth (from the
    boxes) beside each run's model field, for one window of the runs.

    Only runs with motion metrics (a model with ``motion_field``, a store with boxes) are
    drawn; the window is ``window`` (an index into the first run's windows) or the one whose
    last past grid has the most moving occupied cells. Arrows are drawn on every ``every``-th
    cell that the last past grid shows occupied (the cells the displacement errors score, and
    the content a forecast moves) where the displacement exceeds ``min_arrow_m``, to scale
    (one cell = one cell).
    """
    from ogmbench.models.motion import window_motion

    out = _check_out(out, (".png",))
    runs = [r for r in (load_results(p) for p in results_paths) if r.motion is not None]
    if not runs:
        raise FigureError("no results file with motion metrics (a model with a motion field "
                          "on a store with boxes)")
    first, proto = runs[0], runs[0].protocol
    frames = int(round(first.motion["horizon_s"] * 10))
    store = OgmStore.open(first.store.path)
    grid = store.grid
    inputs = sorted({i for r in runs for i in r.model.inputs})
    dataset = WindowDataset(store, first.split, WindowConfig.for_inputs(
        inputs, past=proto.past, future=proto.future, stride=proto.stride),
        scenes=sorted(set(first.per_window["scene"])))
    where = {w: i for i, w in enumerate(dataset.windows())}
    keys = [where[(s, st)] for s, st in zip(first.per_window["scene"], first.per_window["start"])
            if (s, st) in where]
    if window is None:
        def moving_cells(i):
            truth = window_motion(dataset, i, [frames])
            last = dataset.read_past(i)["ogm"][-1]
            speed = np.hypot(*truth.displacement[0]) / first.motion["horizon_s"]
            return int(((speed > 0.5) & (last >= proto.occupied_threshold)).sum())
        index = max(keys, key=moving_cells)
    else:
        if not 0 <= window < len(keys):
            raise FigureError(f"window {window} outside the run's 0..{len(keys) - 1}")
        index = keys[window]
    past = dataset.read_past(index)
    batch = {k: torch.from_numpy(np.asarray(v))[None] for k, v in past.items()}
    fields = [("truth (boxes)", window_motion(dataset, index, [frames]).displacement[0])]
    for run in runs:
        model, _ = load_forecaster(run.model.name, grid=grid, checkpoint=run.model.checkpoint,
                                   **run.model.config)
        with torch.inference_mode():
            fields.append((run_label(run), model.motion_field(batch, first.motion["horizon_s"])
                           .numpy()[0]))
    last = past["ogm"][-1]
    h, w = last.shape
    rows, cols = np.mgrid[0:h:every, 0:w:every]
    fig, axes = plt.subplots(1, len(fields), figsize=(3.6 * len(fields), 3.9), dpi=120,
                             squeeze=False)
    for ax, (label, field) in zip(axes[0], fields):
        ax.imshow(1.0 - last, cmap="gray", vmin=0.0, vmax=1.0)
        d = field[:, rows, cols]
        show = (np.hypot(d[0], d[1]) > min_arrow_m) & (last[rows, cols] >= proto.occupied_threshold)
        # metres to cells on the image: +x is +col, +y is -row
        ax.quiver(cols[show], rows[show], d[0][show] / grid.resolution,
                  -d[1][show] / grid.resolution, color="tab:red", angles="xy",
                  scale_units="xy", scale=1.0, width=0.004)
        ax.set_title(label, fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    scene, start = dataset.window(index)
    fig.suptitle(f"where each cell is {first.motion['horizon_s']:g} s after the last past frame "
                 f"({scene}, window start {start}; forward is right)", fontsize=9)
    return _save_figure(fig, out)


def plot_agent_recall_vs_horizon(results_paths: Iterable[str | Path], out: str | Path, *,
                                 selection: str = "best_of_k", metric: str = "moving_recall",
                                 title: str | None = None) -> Path:
    """An agent metric per future frame (default: moving-agent recall) for every run that has
    agent metrics, one line each; runs without them (stores without boxes, format-2 results) are
    named in the title as left out, and none at all is a ``FigureError``.

    :param metric: one of :data:`ogmbench.evaluation.results.AGENT_METRICS`.
    """
    from ogmbench.evaluation.results import AGENT_METRICS

    out = _check_out(out, (".png",))
    if selection not in ("best_of_k", "sample_mean"):
        raise FigureError(f"selection must be best_of_k or sample_mean, got {selection!r}")
    if metric not in AGENT_METRICS:
        raise FigureError(f"metric must be one of {', '.join(AGENT_METRICS)}, got {metric!r}")
    paths = list(results_paths)
    runs = [load_results(p) for p in paths]
    if not runs:
        raise FigureError("no results files given")
    with_agents = [r for r in runs if r.metrics.select(selection).agents is not None]
    if not with_agents:
        raise FigureError(f"{paths[0]}: no run has agent metrics (evaluate on a store built with "
                          "ground-truth boxes, store format 2)")
    left_out = [run_label(r) for r in runs if r.metrics.select(selection).agents is None]
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    for run in with_agents:
        agents = run.metrics.select(selection).agents
        y = np.asarray([np.nan if v is None else v for v in agents.per_frame[metric]], float)
        x = 0.1 * np.arange(1, len(y) + 1)
        ax.plot(x, y, label=f"{run_label(run)} (n={agents.scored['moving']})")
    ax.set_xlabel("prediction horizon (s)")
    ax.set_ylabel(metric.replace("_", " ") + " (higher is better)")
    ax.set_ylim(-0.02, 1.02)
    text = title or (f"{metric.replace('_', ' ')} vs horizon ({selection.replace('_', ' ')}, "
                     f"{with_agents[0].windows.count} windows)")
    if left_out:
        text += f"\nno agent metrics: {', '.join(left_out)}"
    ax.set_title(text, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save_figure(fig, out)


# --------------------------------------------------------------------------------------------
# Prediction strips
# --------------------------------------------------------------------------------------------

def box_outline_pixels(boxes: np.ndarray, grid, moving_speed: float = 0.5) -> list[np.ndarray]:
    """Footprint corners of the MOVING boxes (speed > ``moving_speed``) in image coordinates
    (x = column, y = row, pixel centres at integers) of a grid raster.

    :param boxes: <np.float32: n, 9> rows of ``ogmbench.data.store.BOX_COLUMNS``.
    :return: one <np.float64: 4, 2> corner array per moving box.
    """
    out = []
    for b in np.asarray(boxes, dtype=np.float64):
        if not np.hypot(b[7], b[8]) > moving_speed:
            continue
        c, s = np.cos(b[6]), np.sin(b[6])
        half = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * [b[3] / 2, b[4] / 2]
        x = b[0] + c * half[:, 0] - s * half[:, 1]
        y = b[1] + s * half[:, 0] + c * half[:, 1]
        col = x / grid.resolution + grid.width / 2 - 0.5
        row = grid.height / 2 - y / grid.resolution - 0.5
        out.append(np.stack([col, row], axis=1))
    return out


def _outline_rgb(tile: np.ndarray, corners: list[np.ndarray]) -> np.ndarray:
    """``tile`` <np.uint8: H, W, 3> with the box outlines drawn in magenta."""
    import cv2

    if not corners:
        return tile
    tile = np.ascontiguousarray(tile).copy()
    polys = [np.round(c).astype(np.int32).reshape(-1, 1, 2) for c in corners]
    cv2.polylines(tile, polys, isClosed=True, color=(255, 0, 255), thickness=1)
    return tile

def predict_windows(results: dict | str | Path, windows: Sequence[int], *,
                    seed: int | None = None) -> list[dict]:
    """Re-run the model of a results file on some of its windows.

    Samples are redrawn (seeded with ``seed``, default the run's seed), so for a stochastic
    model they are new draws of the same model, not the evaluation's exact samples.

    :param windows: Indices into the run's window list (``per_window``).
    :return: per window: {"scene", "start", "index", "past" <np.float32: P, H, W>,
        "truth" <F, H, W>, "samples" <K, F, H, W>, "best" (sample index), "random" (sample index),
        "model" (the run's label with its extra inputs, see :func:`run_label`), "boxes" (the
        future frames' ground-truth boxes, F arrays <np.float32: n, 9>, or None), "grid"}.
    """
    run = results if isinstance(results, Results) else load_results(results)
    count = run.windows.count
    bad = [w for w in windows if not 0 <= w < count]
    if bad:
        raise FigureError(f"window indices {bad} outside the run's 0..{count - 1}")
    proto = run.protocol
    store = OgmStore.open(run.store.path)
    if store.grid.to_dict() != run.store.grid:
        raise StoreError(f"{store.path}: grid changed since the evaluation run")
    model, _ = load_forecaster(run.model.name, grid=store.grid,
                               checkpoint=run.model.checkpoint, **run.model.config)
    wanted = [(run.per_window["scene"][w], run.per_window["start"][w]) for w in windows]
    dataset = WindowDataset(store, run.split, WindowConfig.for_inputs(
        model.inputs, past=proto.past, future=proto.future, stride=proto.stride),
        scenes=sorted({s for s, _ in wanted}))
    where = {w: i for i, w in enumerate(dataset.windows())}
    config = EvalConfig(split=run.split, past=proto.past, future=proto.future,
                        is_horizons=tuple(proto.is_horizons), acc_frame=proto.acc_frame,
                        occupied_threshold=proto.occupied_threshold,
                        free_threshold=proto.free_threshold,
                        empty_class_rule=proto.empty_class_rule)
    seed = proto.seed if seed is None else seed
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    out = []
    for w, key in zip(windows, wanted):
        if key not in where:
            raise StoreError(f"{store.path}: window {key} of the run is no longer in the store")
        past = dataset.read_past(where[key])
        future = dataset.read_future(where[key])
        batch = {k: torch.from_numpy(np.asarray(v))[None] for k, v in past.items()}
        with torch.inference_mode():
            pred = model.predict(batch, proto.future, proto.K)
        samples = pred[0].detach().cpu().numpy().astype(np.float32)
        is_total, _, _ = frame_scores(samples[None], future["ogm"][None], config)
        best = int(np.argmin(is_total[0].mean(axis=1)))
        others = [k for k in range(len(samples)) if k != best] or [best]
        boxes = dataset.future_boxes(where[key]) if dataset.has_boxes else None
        out.append({"scene": key[0], "start": key[1], "index": w, "past": past["ogm"],
                    "truth": future["ogm"], "samples": samples, "best": best,
                    "random": int(rng.choice(others)), "model": run_label(run),
                    "boxes": boxes, "grid": store.grid})
    return out


def _strip_rows(p: dict) -> list[tuple[str, np.ndarray]]:
    """(label, <F, H, W>) rows of one window: truth, best and a random sample; a deterministic
    model (K = 1) has one prediction row."""
    if len(p["samples"]) == 1:
        return [("truth", p["truth"]), ("prediction", p["samples"][0])]
    return [("truth", p["truth"]), (f"best #{p['best']}", p["samples"][p["best"]]),
            (f"random #{p['random']}", p["samples"][p["random"]])]


def draw_prediction_strip(predictions: list[dict], out: str | Path, *,
                          frames: Sequence[int] = (1, 5, 10, 15, 20, 25, 30),
                          fps: float = 10.0) -> Path:
    """Ground truth vs best and random sample for each window.

    PNG: per window three rows (truth, best, random; two for K = 1: truth, prediction) over the
    chosen future ``frames`` (1-based), the last past frame first. GIF: every future frame in
    time, each window a row of (truth | best | random). Where the store has ground-truth boxes,
    every future tile (truth and predictions) outlines the moving agents' true boxes (magenta),
    so a forecast that lets an agent fade shows an empty outline.
    """
    out = _check_out(out, (".png", ".gif"))
    if not predictions:
        raise FigureError("no windows to draw")
    horizon = predictions[0]["truth"].shape[0]
    frames = [t for t in frames if 1 <= t <= horizon] or [horizon]
    if out.suffix.lower() == ".gif":
        images = []
        for t in range(horizon):
            rows = []
            for p in predictions:
                name = f"{p['scene']}@{p['start']}"
                corners = _corners(p, t)
                tiles = [_labelled(_outline_rgb(ogm_to_rgb(seq[t]), corners), label, 2)
                         for label, seq in _strip_rows(p)]
                tiles[0] = _labelled(_outline_rgb(ogm_to_rgb(p["truth"][t]), corners),
                                     f"truth {name} +{(t + 1) / 10:.1f}s", 2)
                rows.append(_hstack(tiles))
            images.append(_vstack(rows))
        return save_gif(images, out, fps)
    per_window = len(_strip_rows(predictions[0]))
    n_rows, n_cols = per_window * len(predictions), len(frames) + 1
    fig, axes = plt.subplots(n_rows, n_cols, figsize=(1.3 * n_cols, 1.4 * n_rows), dpi=110,
                             squeeze=False)
    for i, p in enumerate(predictions):
        for r, (name, seq) in enumerate(_strip_rows(p)):
            ax_row = axes[per_window * i + r]
            first = p["past"][-1] if r == 0 else None
            for c in range(n_cols):
                ax = ax_row[c]
                ax.set_xticks([]), ax.set_yticks([])
                if c == 0:
                    if first is not None:
                        ax.imshow(ogm_to_rgb(first), interpolation="nearest")
                        ax.set_title("last past", fontsize=7)
                    else:
                        ax.axis("off")
                    ax.text(-0.08, 0.5, f"{p['scene']}@{p['start']}\n{name}" if r == 0 else name,
                            transform=ax.transAxes, ha="right", va="center", fontsize=7)
                    continue
                t = frames[c - 1]
                ax.imshow(ogm_to_rgb(seq[t - 1]), interpolation="nearest")
                for corner in _corners(p, t - 1):
                    ax.add_patch(plt.Polygon(corner, closed=True, fill=False, lw=0.6,
                                             edgecolor="magenta"))
                if r == 0:
                    ax.set_title(f"+{t / 10:.1f} s", fontsize=7)
    models = sorted({p["model"] for p in predictions if "model" in p})
    if models:
        fig.suptitle(", ".join(models), fontsize=8)
    return _save_figure(fig, out)


def _corners(p: dict, t: int) -> list[np.ndarray]:
    """Outlines of the moving boxes at future frame index ``t`` (0-based) of one window."""
    if p.get("boxes") is None or p.get("grid") is None:
        return []
    return box_outline_pixels(p["boxes"][t], p["grid"])


def visualize_results(results: str | Path, out: str | Path, *,
                      windows: Sequence[int] | None = None, num_windows: int = 3,
                      seed: int | None = None) -> Path:
    """Prediction strip of a results file (default: ``num_windows`` windows evenly spaced over
    the run)."""
    run = load_results(results)
    if windows is None:
        count = run.windows.count
        spread = np.linspace(0, count - 1, min(num_windows, count))
        windows = sorted({int(round(x)) for x in spread})
    return draw_prediction_strip(predict_windows(run, list(windows), seed=seed), out)


# --------------------------------------------------------------------------------------------
# Store viewer
# --------------------------------------------------------------------------------------------

def visualize_scene(store: OgmStore | str | Path, scene: str, out: str | Path, *,
                    frames: Sequence[int] | None = None, png_frames: int = 8,
                    fps: float = 10.0) -> Path:
    """OGM, camera(s) and map of one scene side by side over time.

    GIF: one image per frame (``frames``, default all). PNG: a strip of ``png_frames`` frames
    evenly spaced (or ``frames``), one row per modality.
    """
    out = _check_out(out, (".png", ".gif"))
    store = store if isinstance(store, OgmStore) else OgmStore.open(store)
    sc = store.scene(scene)
    t_total = sc.num_frames
    if frames is None:
        frames = (range(t_total) if out.suffix.lower() == ".gif"
                  else np.unique(np.linspace(0, t_total - 1, min(png_frames, t_total)).round()))
    frames = [int(t) for t in frames]
    bad = [t for t in frames if not 0 <= t < t_total]
    if bad or not frames:
        raise FigureError(f"scene {scene!r} has frames 0..{t_total - 1}; asked {bad or frames}")
    ogm, cam, mp = sc.ogm, sc.camera, sc.map
    ts = np.asarray(sc.timestamp_us[:])

    def tiles(t: int) -> list[np.ndarray]:
        from ogmbench.data.store import uint8_to_probability
        label_t = f"{(ts[t] - ts[0]) / 1e6:.1f}s"
        row = [_labelled(ogm_to_rgb(uint8_to_probability(ogm[t])), f"OGM #{t} {label_t}", 2)]
        if cam is not None:
            images = np.asarray(cam[t])
            for c in range(images.shape[0]):
                row.append(_labelled(camera_to_rgb(images[c]), f"camera {c}", 2))
        if mp is not None:
            row.append(_labelled(map_to_rgb(np.asarray(mp[t])), "map", 2))
        return row

    if out.suffix.lower() == ".gif":
        return save_gif([_hstack(tiles(t)) for t in frames], out, fps)
    columns = [tiles(t) for t in frames]  # per frame: one tile per modality
    rows = [_hstack([col[m] for col in columns]) for m in range(len(columns[0]))]
    out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(_vstack(rows)).save(out)
    return out
