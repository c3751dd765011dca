"""Re-run the evaluation, training and results fault cases through the real CLI and print what
each gives, as the Markdown rows of docs/build.md's table "Faults of evaluation, training and
results".

Each case runs ``ogmbench`` as a user would (a subprocess, from a fresh copy of a small
simulated store) and reports the exit status and the one ``Error:`` line, or the result that
shows it was handled. The tests (tests/test_faults_store.py, tests/test_faults_training.py,
tests/test_outputs.py, tests/test_leaderboard.py, tests/test_forecaster.py,
tests/test_shipped_checkpoints.py) check the same cases on every run; this script is the
end-to-end look at them, about five minutes on two cores.

    python scripts/fault_probe.py --work /tmp/fault-probe
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TINY_PREDNET = {"stack_sizes": [1, 4, 8], "r_stack_sizes": [1, 4, 8], "a_filt_sizes": [3, 3],
                "ahat_filt_sizes": [3, 3, 3], "r_filt_sizes": [3, 3, 3], "batch_size": 2,
                "val_windows": 2, "val_every": 1000, "checkpoint_every": 44, "num_threads": 1}


def ogmbench(*args, env: dict | None = None, background: bool = False):
    cmd = [sys.executable, "-m", "ogmbench.cli.main", *map(str, args)]
    environ = {**os.environ, **(env or {})}
    if background:
        return subprocess.Popen(cmd, cwd=REPO, env=environ, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)
    return subprocess.run(cmd, cwd=REPO, env=environ, capture_output=True, text=True)


def outcome(proc) -> str:
    """``exit N: <the Error: line>`` or ``exit N: <last line>``; a traceback is shown as such."""
    text = proc.stdout + proc.stderr
    if "Traceback" in text:
        return f"exit {proc.returncode}: TRACEBACK {text.strip().splitlines()[-1]}"
    errors = [ln for ln in text.splitlines() if ln.startswith("Error:")]
    lines = [ln for ln in text.splitlines() if ln.strip()]
    return f"exit {proc.returncode}: " + (errors[0] if errors else (lines[-1] if lines else ""))


def is_line(results: Path) -> str:
    m = json.loads(results.read_text())["metrics"]["best_of_k"]["IS"]
    return ", ".join(f"{k} {v['mean']:.3f}" for k, v in m.items())


def chunk(store: Path, scene: str, index: int) -> Path:
    return store / "scenes" / scene / "ogm" / "c" / str(index) / "0" / "0"


def test_scene(store: Path) -> str:
    for folder in sorted((store / "scenes").iterdir()):
        if json.loads((folder / "zarr.json").read_text())["attributes"].get("split") == "test":
            return folder.name
    raise SystemExit(f"{store}: no test scene")


def wait_for(path: Path, seconds: float = 300) -> None:
    deadline = time.monotonic() + seconds
    while not path.exists():
        if time.monotonic() > deadline:
            raise SystemExit(f"timed out waiting for {path}")
        time.sleep(0.05)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, required=True, help="scratch folder (emptied)")
    args = parser.parse_args()
    work = args.work.resolve()
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    rows: list[tuple[str, str]] = []

    def row(case: str, result: str) -> None:
        rows.append((case, result))
        print(f"{case}: {result}", flush=True)

    # a small simulated dataset with train, val and test scenes, and its store
    data = work / "data"
    subprocess.run([sys.executable, "-m", "ogmbench.cli.main", "simulate", "--out", str(data),
                    "--scenes", "6", "--seconds", "4", "--seed", "5", "--camera-size", "64x36",
                    "--no-progress"], cwd=REPO, check=True, capture_output=True)
    fast = ("--cameras", "none", "--map-layers", "none", "--no-progress", "--workers", "1")
    build = lambda out, *extra: ogmbench("build-grids", "--dataset", "nuscenes", "--dataroot",
                                         data, "--version", "v1.0-mini", "--out", out, *fast, *extra)
    clean = work / "clean.zarr"
    assert build(clean).returncode == 0
    scene = test_scene(clean)
    ogmbench("evaluate", "--model", "last-frame", "--store", clean, "--out",
             work / "clean.json", "--no-progress")
    clean_is = is_line(work / "clean.json")

    def damaged(name: str, damage) -> Path:
        store = work / f"{name}.zarr"
        shutil.copytree(clean, store)
        damage(store)
        return store

    def flip(store: Path) -> None:
        target = chunk(store, scene, 1)
        data = bytearray(target.read_bytes())
        for i in (len(data) // 3, len(data) // 2, 2 * len(data) // 3):
            data[i] ^= 0x5A
        target.write_bytes(bytes(data))

    def edit_shape(store: Path) -> None:
        meta = store / "scenes" / scene / "ogm" / "zarr.json"
        doc = json.loads(meta.read_text())
        doc["shape"][1] -= 1
        meta.write_text(json.dumps(doc))

    cases = {
        "one `ogm` chunk file of a scene deleted": lambda s: chunk(s, scene, 1).unlink(),
        "3 bytes flipped in a chunk": flip,
        "a chunk truncated": lambda s: chunk(s, scene, 1).write_bytes(
            chunk(s, scene, 1).read_bytes()[:40]),
        "a chunk overwritten with random bytes": lambda s: chunk(s, scene, 1).write_bytes(
            os.urandom(len(chunk(s, scene, 1).read_bytes()))),
        "an array's shape edited in its `zarr.json`": edit_shape,
        "a truncated `zarr.json`": lambda s: (s / "scenes" / scene / "ogm" / "zarr.json")
        .write_text('{"zarr_format": 3, "node'),
    }
    for i, (case, damage) in enumerate(cases.items()):
        store = damaged(f"damaged{i}", damage)
        row(f"{case}: `evaluate`", outcome(ogmbench("evaluate", "--model", "last-frame",
                                                     "--store", store, "--out",
                                                     work / f"d{i}.json", "--no-progress")))
        if i < 2:
            verify = ogmbench("info", store, "--verify")
            line = next((ln for ln in verify.stdout.splitlines() if ln.startswith("damaged:")), "")
            row(f"{case}: `info --verify`", f"exit {verify.returncode}: {line}")

    # evaluate while build-grids --overwrite rebuilds the same store
    busy = work / "busy.zarr"
    shutil.copytree(clean, busy)
    pid_file = work / "build.paused"
    proc = ogmbench("build-grids", "--dataset", "nuscenes", "--dataroot", data, "--version",
                    "v1.0-mini", "--out", busy,
                    *fast, "--overwrite",
                    env={"OGMBENCH_PAUSE_AT": "build-scene-written",
                         "OGMBENCH_PAUSE_FILE": str(pid_file)}, background=True)
    wait_for(pid_file)
    t0 = time.perf_counter()
    refused = ogmbench("evaluate", "--model", "last-frame", "--store", busy, "--out",
                       work / "busy.json", "--no-progress")
    row("`evaluate` while `build-grids --overwrite` rebuilds the store",
        outcome(refused) + f" (after {time.perf_counter() - t0:.1f} s, CLI start included)")
    waiting = ogmbench("evaluate", "--model", "last-frame", "--store", busy, "--out",
                       work / "busy.json", "--no-progress", "--wait", background=True)
    time.sleep(8)   # the evaluate is waiting on the lock by now
    os.kill(int(pid_file.read_text()), signal.SIGCONT)   # the worker that paused
    proc.wait()
    waiting.wait()
    got = is_line(work / "busy.json") if waiting.returncode == 0 else waiting.stdout
    row("the same with `evaluate --wait`", f"exit {waiting.returncode}: {got} "
        f"({'equal to' if got == clean_is else 'NOT equal to'} a clean run: {clean_is})")

    # training
    config = work / "tiny.json"
    config.write_text(json.dumps(TINY_PREDNET))
    train = ["train", "--model", "prednet", "--config", config, "--no-progress"]
    run = work / "run"
    ogmbench(*train, "--store", clean, "--out", run, "--max-steps", "4")
    small = work / "grid64.zarr"
    build(small, "--grid-size", "64")
    row("`train --resume` with another `--store` (a 64x64 grid)",
        outcome(ogmbench(*train, "--store", small, "--out", run, "--max-steps", "4", "--resume")))

    def steps(folder: Path) -> str:
        s = json.loads((folder / "train_summary.json").read_text())
        return f"resumed from step {s['resumed_from_step']}, finished at step {s['steps']}"

    killed = work / "killed"
    proc = ogmbench(*train, "--store", clean, "--out", killed, "--max-steps", "30",
                    background=True)
    wait_for(killed / "checkpoints" / "last.ckpt")
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    moved = work / "moved"
    shutil.copytree(killed, moved)   # a copy of the killed run, for the moved-folder case
    again = ogmbench(*train, "--store", clean, "--out", killed, "--max-steps", "30", "--resume")
    row("`train --max-steps 30` killed after its first checkpoint, `--resume`",
        f"exit {again.returncode}: " + (steps(killed) if again.returncode == 0 else outcome(again)))

    shutil.rmtree(killed)
    first = ogmbench(*train, "--store", clean, "--out", moved, "--max-steps", "30", "--resume")
    after_first = steps(moved) if first.returncode == 0 else outcome(first)
    second = ogmbench(*train, "--store", clean, "--out", moved, "--max-steps", "30", "--resume")
    names = sorted(p.name for p in (moved / "checkpoints").glob("last*"))
    row("a killed run's folder moved, then resumed twice",
        f"exit {first.returncode}: {after_first}; again exit {second.returncode}: "
        f"{steps(moved) if second.returncode == 0 else outcome(second)}; files {names}")

    shm = Path("/dev/shm") / f"ogmbench-fault-probe-{os.getpid()}"
    try:
        pid_file = work / "ckpt.paused"
        proc = ogmbench(*train, "--store", clean, "--out", shm, "--max-steps", "30",
                        env={"OGMBENCH_PAUSE_AT": "checkpoint-before-rename:4",
                             "OGMBENCH_PAUSE_FILE": str(pid_file)}, background=True)
        wait_for(pid_file)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        sizes = {p.name: p.stat().st_size for p in (shm / "checkpoints").iterdir()}
        again = ogmbench(*train, "--store", clean, "--out", shm, "--max-steps", "30", "--resume")
        row("kill -9 while `last.ckpt` is written, run folder on another file system (tmpfs)",
            f"files at the kill {sorted(sizes)}; `--resume` exit {again.returncode}: "
            + (steps(shm) if again.returncode == 0 else outcome(again)))
    finally:
        shutil.rmtree(shm, ignore_errors=True)

    # --out
    results = work / "clean.json"
    notes = work / "notes.txt"
    notes.write_text("my notes\n")
    weights = run / "prednet.safetensors"
    for case, out, extra in (
            ("`evaluate --out` an existing results file", results, ()),
            ("`evaluate --out` a notes file", notes, ()),
            ("`evaluate --out` the `--checkpoint` being evaluated", weights,
             ("--model", "prednet", "--checkpoint", weights)),
            ("`evaluate --out` a store's `zarr.json`", clean / "zarr.json", ())):
        model = () if extra else ("--model", "last-frame")
        row(case, outcome(ogmbench("evaluate", *model, *extra, "--store", clean, "--out", out,
                                   "--no-progress", "--max-windows", "4")))
    row("`leaderboard --out` one of its inputs",
        outcome(ogmbench("leaderboard", results, "--out", results)))
    link_target = work / "target.txt"
    link_target.write_text("keep me\n")
    (work / "r.json.tmp").symlink_to(link_target)
    done = ogmbench("evaluate", "--model", "last-frame", "--store", clean, "--out",
                    work / "r.json", "--no-progress", "--max-windows", "4")
    row("`<out>.tmp` is a symlink", f"exit {done.returncode}; the link's target "
        f"{'unchanged' if link_target.read_text() == 'keep me' + chr(10) else 'OVERWRITTEN'}")

    # leaderboard
    row("the leaderboard given the same results twice",
        outcome(ogmbench("leaderboard", results, results, "--out", work / "lb.csv")))
    other = work / "log_odds.zarr"
    build(other, "--fusion", "log_odds")
    ogmbench("evaluate", "--model", "cv-warp", "--store", other, "--out",
             work / "cv_log_odds.json", "--no-progress")
    row("results of a store built with other options",
        outcome(ogmbench("leaderboard", results, work / "cv_log_odds.json", "--out",
                         work / "lb.csv")))

    # checkpoints
    from safetensors.torch import load_file, save_file

    tensors = load_file(str(weights))
    key = next(k for k in sorted(tensors) if tensors[k].ndim >= 2)
    tensors[key] = tensors[key].reshape(tensors[key].shape[0], -1, 1)
    from safetensors import safe_open

    with safe_open(str(weights), "pt") as f:
        metadata = f.metadata()
    save_file(tensors, str(work / "reshaped.safetensors"), metadata=metadata)
    row("a checkpoint with one tensor reshaped",
        outcome(ogmbench("evaluate", "--model", "prednet", "--checkpoint",
                         work / "reshaped.safetensors", "--store", clean, "--out",
                         work / "x.json", "--no-progress")))
    (work / "random.pt").write_bytes(os.urandom(4096))
    row("a random `.pt` as `--checkpoint`",
        outcome(ogmbench("evaluate", "--model", "prednet", "--checkpoint", work / "random.pt",
                         "--store", clean, "--out", work / "x.json", "--no-progress")))

    print("\n| case | what it gives |\n|---|---|")
    for case, result in rows:   # paths relative to the scratch folder
        result = result.replace(f"{work}/", "").replace(str(shm), "<tmpfs run>")
        result = re.sub(r'"\d{4}-\d\d-\d\dT[\d:+]+"', "<time>", result)
        print(f"| {case} | {result.replace('|', '/')} |")


if __name__ == "__main__":
    main()
