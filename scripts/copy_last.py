"""The copy-last-latent reference: LOPR's own autoencoder, no dynamics.

``python scripts/copy_last.py --store S --checkpoint C --write OUT.safetensors
[--protocol compensated]``

Writes a ``lopr-det`` checkpoint with the OGM autoencoder (and latent normalisation) of ``C``
and a fresh predictor, whose zero-initialised residual head makes every predicted latent the
last past frame's (``lopr.predictor``: a residual on frame t). Each forecast is then the decoded
last past frame; under the compensated protocol it is moved into the future ego frames like
every model's (``ogmbench.models.frames``). It is the point where LOPR's predictor training
starts, so a trained predictor has to beat it to have learned anything. Score and calibrate it
with the common commands::

    ogmbench evaluate --model lopr-det --checkpoint OUT.safetensors --label copy-last ...
    ogmbench calibrate --model lopr-det --checkpoint OUT.safetensors --out OUT-cal.safetensors ...
"""
from __future__ import annotations

import argparse

import torch

from ogmbench.data.store import OgmStore
from ogmbench.models.frames import PROTOCOLS
from ogmbench.models.registry import load_forecaster, save_checkpoint
from lopr.forecaster import LoprDeterministic


def copy_last_forecaster(checkpoint: str, grid) -> torch.nn.Module:
    """``lopr-det`` with ``checkpoint``'s OGM autoencoder and a fresh (copying) predictor."""
    return _copy_last(checkpoint, grid)[0]


def _copy_last(checkpoint: str, grid):
    """(the copying forecaster, the source checkpoint)."""
    source, ckpt = load_forecaster("lopr-det", checkpoint=checkpoint, grid=grid)
    source = getattr(source, "model", source)   # the model itself, not its protocol wrapper
    model = LoprDeterministic(grid=grid, ogm_autoencoder=ckpt.config["ogm_autoencoder"],
                              predictor=ckpt.config["predictor"])
    model.autoencoders["ogm"].load_state_dict(source.autoencoders["ogm"].state_dict())
    # the latent normalisation of the source; the head stays zero (copy the last latent)
    for name, buf in source.predictor.named_buffers():
        if name.startswith(("shift_", "scale_")):
            getattr(model.predictor, name).copy_(buf)
    return model.eval(), ckpt


def write_copy_last(checkpoint: str, store: str, out: str, protocol: str = "compensated") -> str:
    """Write the copy-last reference of ``checkpoint`` under ``protocol``; return its sha256."""
    grid = OgmStore.open(store).grid
    model, ckpt = _copy_last(checkpoint, grid)
    config = {"ogm_autoencoder": ckpt.config["ogm_autoencoder"],
              "predictor": ckpt.config["predictor"], **PROTOCOLS[protocol].to_config()}
    return save_checkpoint(out, model, grid, config=config,
                           extra={"copy_last_of": {"path": str(ckpt.path),
                                                   "sha256": ckpt.sha256}})


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", required=True)
    ap.add_argument("--checkpoint", required=True, help="a LOPR forecaster checkpoint")
    ap.add_argument("--write", required=True, help="the reference checkpoint to write")
    ap.add_argument("--protocol", default="compensated", choices=sorted(PROTOCOLS))
    args = ap.parse_args(argv)
    sha = write_copy_last(args.checkpoint, args.store, args.write, args.protocol)
    print(f"wrote {args.write} (sha256 {sha[:12]}, {args.protocol} protocol)")


if __name__ == "__main__":
    main()
