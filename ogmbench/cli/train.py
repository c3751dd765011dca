"""``ogmbench train``: dispatch to the model's own trainer (entry-point group ogmbench.trainers)."""
from __future__ import annotations

import click

from ogmbench.cli._user_errors import user_errors


@click.command()
@click.option("--model", required=True, help="Model name (see `ogmbench models`).")
@click.option("--store", required=True, type=click.Path(), help="Built store (.zarr) to train on.")
@click.option("--config", default="cpu", show_default=True,
              help="Config preset ('paper', 'cpu', ...) or a JSON file of config fields.")
@click.option("--stage", default=None, help="Training stage, for models that have stages "
              "(lopr: autoencoder | predictor).")
@click.option("--out", default=None, type=click.Path(),
              help="Run folder (default: runs/<model>[-<stage>]).")
@click.option("--resume", is_flag=True, help="Continue from <out>/checkpoints/last.ckpt.")
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--max-steps", default=None, type=click.IntRange(min=1),
              help="Override the config's number of optimizer steps.")
@click.option("--accelerator", default="auto", show_default=True, help="cpu, gpu or auto.")
@click.option("--devices", default="auto", show_default=True,
              help="Devices per node ('auto', a count; more than one trains with DDP).")
@click.option("--num-nodes", default=1, show_default=True, type=click.IntRange(min=1))
@click.option("--progress/--no-progress", default=True, show_default=True)
def train(model, store, config, stage, out, resume, seed, max_steps, accelerator, devices,
          num_nodes, progress):
    """Train a forecaster on a store; prints the checkpoint to pass to `ogmbench evaluate`."""
    from ogmbench.models.training import TrainRequest, train as run_training

    out = out or f"runs/{model}" + (f"-{stage}" if stage else "")
    request = TrainRequest(model=model, store=store, out=out, config=config, stage=stage,
                           resume=resume, seed=seed, max_steps=max_steps,
                           accelerator=accelerator, devices=devices, num_nodes=num_nodes,
                           progress=progress)
    with user_errors():
        checkpoint = run_training(request)
    click.echo(f"checkpoint: {checkpoint}")
