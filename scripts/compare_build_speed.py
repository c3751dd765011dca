"""build-grids' throughput at this tree and at an earlier commit, side by side in one run.

    python scripts/compare_build_speed.py [--base abaf95f ...] [--scenes 8] [--seconds 20]
        [--workers 2] [--rounds 2] [--keep DIR]

Simulates one nuScenes dataroot with this tree (``ogmbench simulate``, seed 5), checks each base
commit (``--base``, repeatable) out into a temporary git worktree, then alternates, ``--rounds``
times, a whole build of every scene into a fresh store by each tree (a fresh process, the tree
first on PYTHONPATH so its ``ogmbench`` is the one imported; a base's command-line entry point is
the one its ``pyproject.toml`` names). A first, untimed build by each tree fills the numba caches
and the page cache, so the rounds compare warm builds. Prints every build's frames/s, the
medians, and the ratio head / base for each base.
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def entry_point(tree: Path | None) -> str:
    """The module:function of the ``ogmbench`` console script in ``tree``'s pyproject.toml."""
    text = ((tree or REPO) / "pyproject.toml").read_text()
    match = re.search(r'^ogmbench\s*=\s*"([\w.]+):(\w+)"', text, re.MULTILINE)
    if match is None:
        raise SystemExit(f"{tree or REPO}: no ogmbench console script in pyproject.toml")
    return f"from {match.group(1)} import {match.group(2)} as m; m()"


def run_cli(tree: Path | None, args: list[str]) -> float:
    """Run ``ogmbench ARGS`` with ``tree``'s code; return the wall seconds."""
    env = dict(os.environ)
    root = tree or REPO
    env["PYTHONPATH"] = str(root) + os.pathsep + env.get("PYTHONPATH", "")
    started = time.perf_counter()
    subprocess.run([sys.executable, "-c", entry_point(tree), *args], env=env, check=True,
                   cwd=str(root), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    return time.perf_counter() - started


def frames_in(store: Path) -> int:
    """Frames of every scene of a store, read with this tree's store reader."""
    from ogmbench.data.store import OgmStore

    opened = OgmStore.open(store)
    return sum(opened.scene(name).num_frames for name in opened.scene_names(None))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", action="append", default=None,
                    help="an earlier commit (repeatable; default abaf95f)")
    ap.add_argument("--scenes", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--keep", default=None, help="keep the simulated dataroot here")
    args = ap.parse_args()
    bases = args.base or ["abaf95f"]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        dataroot = Path(args.keep) if args.keep else tmp / "sim"
        if not (dataroot / "v1.0-mini").is_dir():
            run_cli(None, ["simulate", "--out", str(dataroot), "--format", "nuscenes",
                           "--scenes", str(args.scenes), "--seconds", str(args.seconds),
                           "--seed", "5"])
        trees: dict[str, Path | None] = {}
        for k, commit in enumerate(bases):
            trees[commit] = tmp / f"base{k}"
            subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach",
                            str(trees[commit]), commit], check=True, capture_output=True)
        trees["head"] = None
        build = ["build-grids", "--dataset", "nuscenes", "--dataroot", str(dataroot),
                 "--version", "v1.0-mini", "--workers", str(args.workers), "--no-progress"]
        rates: dict[str, list[float]] = {name: [] for name in trees}
        try:
            for r in range(args.rounds + 1):
                for k, (name, tree) in enumerate(trees.items()):
                    store = tmp / f"store{k}.zarr"
                    shutil.rmtree(store, ignore_errors=True)
                    wall = run_cli(tree, [*build, "--out", str(store)])
                    frames = frames_in(store)
                    if r == 0:   # warm-up: numba caches and the page cache
                        print(f"warm-up {name}: {frames} frames in {wall:.1f} s", flush=True)
                        continue
                    rates[name].append(frames / wall)
                    print(f"round {r} {name}: {frames} frames in {wall:.1f} s = "
                          f"{frames / wall:.1f} frames/s", flush=True)
        finally:
            for name, tree in trees.items():
                if tree is not None:
                    subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force",
                                    str(tree)], check=False, capture_output=True)
    med = {name: statistics.median(v) for name, v in rates.items()}
    for commit in bases:
        print(f"median base ({commit}): {med[commit]:.1f} frames/s; head: {med['head']:.1f} "
              f"frames/s; head / base {med['head'] / med[commit]:.2f}x "
              f"({args.scenes} scenes of {args.seconds:g} s, --workers {args.workers})")


if __name__ == "__main__":
    main()
