"""build-grids' throughput at this tree and at an earlier commit, side by side in one run.

    python scripts/compare_build_speed.py [--base abaf95f] [--scenes 8] [--seconds 20]
        [--workers 2] [--rounds 2] [--keep DIR]

Simulates one nuScenes dataroot with this tree (``ogmbench simulate``, seed 5), checks the base
commit out into a temporary git worktree, then alternates, ``--rounds`` times, a whole build of
every scene into a fresh store by each tree (a fresh process, the tree first on PYTHONPATH so
its ``ogmbench`` is the one imported; the base's command-line entry point is the one its
``pyproject.toml`` names). A first, untimed build by each tree fills the numba caches and the
page cache, so the rounds compare warm builds. Prints every build's frames/s and the medians,
and the ratio head / base.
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
    ap.add_argument("--base", default="abaf95f", help="the earlier commit")
    ap.add_argument("--scenes", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--keep", default=None, help="keep the simulated dataroot here")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        base = tmp / "base"
        dataroot = Path(args.keep) if args.keep else tmp / "sim"
        if not (dataroot / "v1.0-mini").is_dir():
            run_cli(None, ["simulate", "--out", str(dataroot), "--format", "nuscenes",
                           "--scenes", str(args.scenes), "--seconds", str(args.seconds),
                           "--seed", "5"])
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(base),
                        args.base], check=True, capture_output=True)
        build = ["build-grids", "--dataset", "nuscenes", "--dataroot", str(dataroot),
                 "--version", "v1.0-mini", "--workers", str(args.workers), "--no-progress"]
        rates: dict[str, list[float]] = {"base": [], "head": []}
        try:
            for r in range(args.rounds + 1):
                for name, tree in (("base", base), ("head", None)):
                    store = tmp / f"{name}.zarr"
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
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(base)],
                           check=False, capture_output=True)
    med = {name: statistics.median(v) for name, v in rates.items()}
    print(f"median base ({args.base}): {med['base']:.1f} frames/s; head: {med['head']:.1f} "
          f"frames/s; head / base {med['head'] / med['base']:.2f}x "
          f"({args.scenes} scenes of {args.seconds:g} s, --workers {args.workers})")


if __name__ == "__main__":
    main()
