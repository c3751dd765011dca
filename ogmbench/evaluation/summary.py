"""Means over windows and their scene-level (block) bootstrap standard errors: the summaries of
a results record (:class:`~ogmbench.evaluation.results.Summary`).
"""
from __future__ import annotations

import math

import numpy as np

from ogmbench import libm
from ogmbench.evaluation import agent_metrics
from ogmbench.evaluation.protocol import IS_CLASSES, EvalConfig, horizon_key, is_key
from ogmbench.evaluation.results import AccStat, AgentSummary, Curve, Stat, Summary


def scene_bootstrap_se(values: np.ndarray, scenes, resamples: int = 1000, seed: int = 0
                       ) -> np.ndarray | float | None:
    """Standard error of the mean over windows from a scene-level (block) bootstrap.

    Windows of one scene overlap and are correlated, so scenes, not windows, are resampled: each
    of ``resamples`` draws picks S scenes with replacement out of the S scenes present (the
    draws are ``numpy.random.default_rng(seed).integers(0, S, (resamples, S))`` over the sorted
    scene names), pools all windows of the drawn scenes (a scene drawn twice counts twice) and
    takes their mean. The SE is the standard deviation (ddof = 1) of those means. NaN values are
    left out (per column); a resample with no finite value is skipped.

    :param values: <np.float64: N> or <np.float64: N, M> per-window values.
    :param scenes: N scene names (or any hashable labels).
    :return: float (or <np.float64: M>) SE; None with fewer than 2 scenes.
    """
    v = np.asarray(values, dtype=np.float64)
    column = v.ndim == 1
    v = v.reshape(len(v), -1)
    names, inverse = np.unique(np.asarray(scenes, dtype=object).astype(str), return_inverse=True)
    s = len(names)
    if s < 2:
        return None
    finite = np.isfinite(v)
    sums = np.zeros((s, v.shape[1]))
    counts = np.zeros((s, v.shape[1]))
    np.add.at(sums, inverse, np.where(finite, v, 0.0))
    np.add.at(counts, inverse, finite)
    draws = np.random.default_rng(seed).integers(0, s, size=(resamples, s))
    weights = np.zeros((resamples, s))  # how often each scene is drawn in each resample
    np.add.at(weights, (np.repeat(np.arange(resamples), s), draws.ravel()), 1.0)
    # libm.matmul, not @: BLAS rounds by CPU, and the SE should be the same bits everywhere
    total, count = libm.matmul(weights, sums), libm.matmul(weights, counts)
    with np.errstate(invalid="ignore", divide="ignore"):
        means = total / count
    se = np.array([np.std(col[np.isfinite(col)], ddof=1) if np.isfinite(col).sum() > 1 else np.nan
                   for col in means.T])
    return float(se[0]) if column else se


def window_stat(values: np.ndarray, scenes: list, config: EvalConfig) -> Stat:
    """Mean over windows (NaNs left out) with its bootstrap and i.i.d. standard errors."""
    v = np.asarray(values, dtype=np.float64)
    finite = np.isfinite(v)
    n = int(finite.sum())
    mean = float(v[finite].mean()) if n else None
    se_iid = float(v[finite].std(ddof=1) / math.sqrt(n)) if n > 1 else None
    used = np.asarray(scenes, dtype=object)[finite]
    # all scenes are resampled (the scene sample is the design); NaN windows count in none
    se = scene_bootstrap_se(v, scenes, config.bootstrap_resamples, config.seed) if n else None
    if se is not None and not math.isfinite(se):
        se = None
    return Stat(mean=mean, se=se, se_iid=se_iid, n=n, scenes=len(set(used.tolist())))


def agent_window_values(counts: np.ndarray, horizon: int) -> dict[str, np.ndarray]:
    """Per window, each agent metric pooled over future frames 1..horizon.

    :param counts: <np.float64: N, F, 10> agent counts of one selection.
    :return: ``{metric: <np.float64: N>}`` (NaN: nothing to score in the window).
    """
    return agent_metrics.ratios(counts[:, :horizon].sum(axis=1))


def summarize_agents(counts: np.ndarray, scenes: list, config: EvalConfig) -> AgentSummary:
    """:param counts: <np.float64: N, F, 10> agent counts of one selection."""
    per_frame = agent_metrics.ratios(counts)  # (N, F) each
    with np.errstate(all="ignore"):
        curves = {m: [None if not np.isfinite(v).any() else float(np.nanmean(v))
                      for v in per_frame[m].T] for m in agent_metrics.AGENT_METRICS}
    horizons = {m: {} for m in agent_metrics.AGENT_METRICS}
    for h in config.is_horizons:
        values = agent_window_values(counts, h)
        for m in agent_metrics.AGENT_METRICS:
            horizons[m][horizon_key(config.past, h)] = window_stat(values[m], scenes, config)
    visible = counts[:, :, 3:6].sum(axis=(0, 1))
    return AgentSummary(horizons=horizons, per_frame=curves,
                        scored={"static": int(visible[0]), "slow": int(visible[1]),
                                "fast": int(visible[2]), "moving": int(visible[1] + visible[2])})


def summarize(is_frames: np.ndarray, is_parts: np.ndarray, acc: np.ndarray,
              missing: np.ndarray, scenes: list, config: EvalConfig,
              agents: np.ndarray | None = None) -> Summary:
    """Summary of one selection (best-of-K or mean over samples).

    :param is_frames: <np.float64: N, F>; is_parts: <N, F, 3>; acc: <N> (NaN = left out);
        missing: <N, F, 3> (1 where the class is absent from the prediction; sample-mean: the
        fraction of samples); scenes: N scene names; agents: <N, F, 10> agent counts or None.
    """
    keys = {h: is_key(config.past, h) for h in config.is_horizons}
    acc_base = window_stat(acc, scenes, config)
    curve_se = scene_bootstrap_se(is_frames, scenes, config.bootstrap_resamples, config.seed)
    f = is_frames.shape[1]
    return Summary(
        IS={key: window_stat(is_frames[:, :h].mean(axis=1), scenes, config)
            for h, key in keys.items()},
        Acc=AccStat(**vars(acc_base), left_out=int(np.sum(~np.isfinite(acc))),
                    frame=config.acc_frame),
        IS_parts={name: {key: window_stat(is_parts[:, :h, c].mean(axis=1), scenes, config)
                         for h, key in keys.items()}
                  for c, name in enumerate(IS_CLASSES)},
        missing_class_rate={name: {key: float(missing[:, :h, c].mean()) for h, key in keys.items()}
                            for c, name in enumerate(IS_CLASSES)},
        IS_per_frame=Curve(frame=list(range(1, f + 1)),
                           seconds=[round(0.1 * t, 1) for t in range(1, f + 1)],
                           mean=is_frames.mean(axis=0).tolist(),
                           se=None if curve_se is None else curve_se.tolist()),
        IS_parts_per_frame={name: is_parts[:, :, c].mean(axis=0).tolist()
                            for c, name in enumerate(IS_CLASSES)},
        missing_class_per_frame={name: missing[:, :, c].mean(axis=0).tolist()
                                 for c, name in enumerate(IS_CLASSES)},
        agents=None if agents is None else summarize_agents(agents, scenes, config))
