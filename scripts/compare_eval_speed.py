"""The evaluator's speed at this tree and at an earlier commit, side by side in one run.

    python scripts/compare_eval_speed.py --base 442a4af [--rounds 3]

Checks the base commit out into a temporary git worktree, then alternates, ``--rounds`` times,
the same measurements in a fresh process of each tree (the earlier tree first on PYTHONPATH,
so its ``ogmbench`` is the one imported): a whole last-frame evaluation of 1,000 windows x 30
frames (``ogmbench.bench.eval_timing.bench_evaluate_last_frame``, the figure of ``ogmbench bench
evaluation``) and one 128 x 128 image-similarity pair, as float32 and in the store's uint8
encoding (best of 2,000 calls each). Prints each round
and the medians; the first call of each process (numba compiling or loading its cache) is not
timed.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

PROBE = r"""
import json, tempfile, time
from pathlib import Path
import numpy as np
import ogmbench
from ogmbench.bench.eval_timing import _store, bench_evaluate_last_frame
from ogmbench.grid import GridSpec
from ogmbench.evaluation.metrics import image_similarity
rng = np.random.default_rng(0)
p1, p2 = (rng.choice(np.float32([0.05, 0.5, 0.95]), size=(128, 128), p=[0.3, 0.6, 0.1])
          for _ in range(2))
def best_us(a, b):
    image_similarity(a, b)
    best = float("inf")
    for _ in range(2000):
        t0 = time.perf_counter(); image_similarity(a, b); best = min(best, time.perf_counter() - t0)
    return best * 1e6
q1, q2 = (np.rint(p * 255).astype(np.uint8) for p in (p1, p2))   # the store's encoding
is_f32, is_u8 = best_us(p1, p2), best_us(q1, q2)
with tempfile.TemporaryDirectory() as tmp:
    store = _store(Path(tmp) / "e.zarr", 4, 284, GridSpec())
    bench_evaluate_last_frame(store)                    # compile / load caches, warm the store
    run = bench_evaluate_last_frame(store)
print(json.dumps({"ogmbench": ogmbench.__file__, "is_pair_us": is_f32, "is_pair_u8_us": is_u8,
                  "eval_1000_s": run["wall_s"], "windows": run["windows"]}))
"""


def measure(tree: Path | None) -> dict:
    env = dict(os.environ)
    if tree is not None:
        env["PYTHONPATH"] = str(tree) + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True,
                         check=True, cwd=tempfile.gettempdir())
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", required=True, help="the earlier commit")
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "base"
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(base), args.base],
                       check=True, capture_output=True)
        try:
            rows = {"base": [], "head": []}
            for r in range(args.rounds):
                for name, tree in (("base", base), ("head", None)):
                    m = measure(tree)
                    want = str(base if tree else REPO)
                    if not m["ogmbench"].startswith(want):
                        raise SystemExit(f"{name}: imported {m['ogmbench']}, not from {want}")
                    rows[name].append(m)
                    print(f"round {r + 1} {name}: IS pair {m['is_pair_us']:.1f} us (float32), "
                          f"{m['is_pair_u8_us']:.1f} us (uint8); last-frame 1,000 windows "
                          f"{m['eval_1000_s']:.2f} s", flush=True)
        finally:
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(base)],
                           check=False, capture_output=True)
    keys = ("is_pair_us", "is_pair_u8_us", "eval_1000_s")
    med = {n: {k: statistics.median(m[k] for m in v) for k in keys} for n, v in rows.items()}
    for n, label in (("base", f"base ({args.base})"), ("head", "head")):
        print(f"median {label}: IS pair {med[n]['is_pair_us']:.1f} us (float32), "
              f"{med[n]['is_pair_u8_us']:.1f} us (uint8); evaluation {med[n]['eval_1000_s']:.2f} s")
    print(f"head / base: evaluation {med['head']['eval_1000_s'] / med['base']['eval_1000_s']:.2f}x, "
          f"IS pair {med['head']['is_pair_us'] / med['base']['is_pair_us']:.2f}x (float32), "
          f"{med['head']['is_pair_u8_us'] / med['base']['is_pair_u8_us']:.2f}x (uint8)")


if __name__ == "__main__":
    main()
