"""Add a trained checkpoint to the package that ships it: ``<package>/weights/`` + manifest.

``python scripts/ship_checkpoint.py --model NAME --checkpoint C.safetensors
--run-dir DIR --command "ogmbench train ..." [--store-recipe bench]``

Copies the checkpoint to ``<package>/weights/<model>.safetensors`` (the package of the model's
entry point: ``lopr``, ``baselines``) as the model's default checkpoint, checks it loads as that
model and fits the 15 MB limit, records the protocol it declares (``ogmbench.models.frames``)
and, if the default it replaces was of another protocol, keeps that one as
``<model>@<protocol>`` (file ``<model>-<protocol>.safetensors``: what ``ogmbench evaluate
--protocol`` picks). ``--variant`` ships it as ``<model>@<protocol>`` instead of the default,
and records it in ``<package>/weights/manifest.json`` (read by
``ogmbench.models.registry.shipped_checkpoint``): sha256, the training command, the benchmark store
recipe it was trained on (from ``docs/benchmark_store.json``), steps, wall seconds of all the
run's attempts (and each stage's), the machine, all read from ``DIR/train_summary.json``, the
step and val score the checkpoint was selected on, and the setting a calibration on val chose
afterwards. Only what identifies and reproduces the checkpoint: no load averages, no
calibration sweep (that stays in the checkpoint's own metadata), no histories or notes.
"""
from __future__ import annotations

import argparse
import json
import shutil
from importlib.resources import files
from pathlib import Path

from ogmbench.models.frames import describe_protocol
from ogmbench.models.registry import (MANIFEST, SHIPPED_DIR, _entry_points, file_sha256,
                                      load_forecaster)

MAX_BYTES = 15 * 2 ** 20


def ship(model: str, checkpoint: str | Path, run_dir: str | Path | list, command: str,
         store_recipe: dict, package_dir: Path | None = None, variant: bool = False) -> dict:
    """Copy ``checkpoint`` into the shipping package and record it; return the record.

    ``run_dir`` may be a list of the run folders of every stage the checkpoint came from
    (LOPR: the autoencoder's, then the predictor's); steps, machine and load are the last
    one's, and ``stages`` records each folder's own summary."""
    checkpoint = Path(checkpoint)
    if checkpoint.stat().st_size > MAX_BYTES:
        raise SystemExit(f"{checkpoint}: {checkpoint.stat().st_size} bytes, over the 15 MB limit")
    forecaster, loaded = load_forecaster(model, checkpoint=checkpoint)  # refuses a foreign file
    protocol = describe_protocol(forecaster)["name"]
    if variant and protocol not in ("paper", "compensated"):
        raise SystemExit(f"{checkpoint}: its protocol is {protocol!r}; only a paper or "
                         "compensated checkpoint can ship as a --protocol variant")
    # read everything the record needs before a file is moved or copied
    run_dirs = [Path(d) for d in (run_dir if isinstance(run_dir, (list, tuple)) else [run_dir])]
    summaries = [json.loads((d / "train_summary.json").read_text()) for d in run_dirs]
    summary = summaries[-1]
    stages = [_stage(d, sm) for d, sm in zip(run_dirs, summaries)]
    if package_dir is None:
        package = _entry_points()[model].module.split(".")[0]
        package_dir = Path(str(files(package)))
    weights = package_dir / SHIPPED_DIR
    weights.mkdir(parents=True, exist_ok=True)
    manifest_path = weights / MANIFEST
    manifest = json.loads(manifest_path.read_text()) if manifest_path.is_file() else {}
    records = manifest.setdefault("checkpoints", {})
    key = f"{model}@{protocol}" if variant else model
    old = records.get(model)
    old_protocol = (old or {}).get("protocol", "paper")
    if not variant and old and old_protocol != protocol and old_protocol in ("paper",
                                                                              "compensated"):
        # the displaced default stays available under its protocol's key
        kept = f"{model}-{old_protocol}.safetensors"
        shutil.move(weights / old["file"], weights / kept)
        records[f"{model}@{old_protocol}"] = {**old, "file": kept, "protocol": old_protocol}
    target = weights / (f"{model}-{protocol}.safetensors" if variant else f"{model}.safetensors")
    shutil.copyfile(checkpoint, target)
    record = {"file": target.name, "sha256": file_sha256(target), "protocol": protocol,
              "command": command,
              "store_recipe": store_recipe,
              "steps": stages[-1]["steps"],
              "train_wall_s": sum(st["wall_s"] for st in stages),
              "machine": _machine(summary.get("machine")),
              "selected": (loaded.extra or {}).get("selected_by")
              or (loaded.extra or {}).get("selected_on_val"),
              "bytes": target.stat().st_size}
    if len(stages) > 1:
        record["stages"] = stages
    calibration = (loaded.extra or {}).get("calibration")
    if calibration:  # a post-training choice made on val (ogmbench calibrate's sharpness)
        record["calibration"] = {k: calibration.get(k) for k in
                                 ("split", "stride", "samples", "criterion", "chosen")}
    records[key] = record
    manifest_path.write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return record


def _stage(run_dir: Path, summary: dict) -> dict:
    """One stage's figures as its ``train_summary.json`` has them (a resumed stage's wall
    is of its last attempt unless the summary holds all attempts')."""
    wall_all = summary.get("wall_s_all_attempts")
    return {"run": run_dir.name, "stage": summary.get("stage"),
            "steps": summary.get("steps", summary.get("iterations")),
            "wall_s": summary.get("wall_s") if wall_all is None else wall_all,
            "wall_covers": "all attempts" if wall_all is not None or not summary.get("resumed")
            else "the last attempt only"}


def _machine(machine: dict | None) -> dict | None:
    """The machine a summary names (CPU, platform, torch, threads), without its load."""
    if machine is None:
        return None
    return {k: v for k, v in machine.items() if k != "load_average_1_5_15"}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--run-dir", required=True, action="append",
                    help="the run folder with train_summary.json (repeat for each stage)")
    ap.add_argument("--command", required=True, help="the training command, as run")
    ap.add_argument("--store-recipe", default="bench",
                    help="recipe name in docs/benchmark_store.json")
    ap.add_argument("--fingerprints", default="docs/benchmark_store.json")
    ap.add_argument("--variant", action="store_true",
                    help="ship as <model>@<protocol>, leaving the default as it is")
    args = ap.parse_args(argv)
    recipes = json.loads(Path(args.fingerprints).read_text())
    recipe = {"name": args.store_recipe, **recipes[args.store_recipe]["recipe"],
              "rebuild": "ogmbench bench store --out DIR --check"}
    print(json.dumps(ship(args.model, args.checkpoint, args.run_dir, args.command, recipe,
                          variant=args.variant), indent=1))


if __name__ == "__main__":
    main()
