"""Write protocol fields into a shipped checkpoint's config, weights untouched.

``python scripts/declare_protocol.py --model NAME key=json-value ...``

For checkpoints trained before their protocol was declared apart from the model
(``ogmbench.models.frames``): e.g. ``lopr-all`` was trained with each past frame's own map
(``map_frame="ego"``), ``lopr-det`` is scored at the extrapolated speed alone
(``speed_scales=[1.0]``). Rewrites ``<package>/weights/<model>.safetensors`` and its manifest
entry's sha256 and size; refuses keys that are not protocol fields.
"""
from __future__ import annotations

import argparse
import json

from safetensors import safe_open
from safetensors.torch import save_file

from ogmbench.models.frames import PROTOCOL_KEYS, split_config
from ogmbench.models.registry import MANIFEST, file_sha256, load_forecaster, shipped_checkpoint


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True)
    parser.add_argument("fields", nargs="+", help="key=value, value as JSON")
    args = parser.parse_args(argv)
    updates = {}
    for item in args.fields:
        key, _, value = item.partition("=")
        if key not in PROTOCOL_KEYS:
            raise SystemExit(f"{key!r} is not a protocol field ({', '.join(PROTOCOL_KEYS)})")
        updates[key] = json.loads(value)
    shipped = shipped_checkpoint(args.model)
    if shipped is None:
        raise SystemExit(f"{args.model}: no shipped checkpoint")
    with safe_open(str(shipped.path), framework="pt") as f:
        meta = dict(f.metadata())
        state = {k: f.get_tensor(k) for k in f.keys()}
    header = json.loads(meta["ogmbench"])
    header["config"] = {**header["config"], **updates}
    split_config(header["config"])  # the fields must make a valid protocol
    meta["ogmbench"] = json.dumps(header)
    save_file(state, str(shipped.path), metadata=meta)
    load_forecaster(args.model, checkpoint=shipped.path)
    manifest_path = shipped.path.parent / MANIFEST
    manifest = json.loads(manifest_path.read_text())
    record = manifest["checkpoints"][args.model]
    record["sha256"], record["bytes"] = file_sha256(shipped.path), shipped.path.stat().st_size
    manifest_path.write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    print(f"{shipped.path}: {updates}, sha256 {record['sha256'][:12]}")


if __name__ == "__main__":
    main()
