"""``ogmbench models``: the installed forecasters, one line each."""
from __future__ import annotations

import click


@click.command("models")
def models():
    """List installed forecasters: name, stochastic or deterministic, inputs, shipped
    checkpoint, parameters."""
    from ogmbench.models.registry import describe_forecasters

    infos = describe_forecasters()
    if not infos:
        click.echo("no forecasters installed (entry-point group ogmbench.forecasters is empty)")
        return
    width = max(len(i.name) for i in infos)
    for i in infos:
        if i.error:
            click.echo(f"{i.name:<{width}}  unavailable: {i.error.splitlines()[0]}")
            continue
        kind = "stochastic" if i.stochastic else "deterministic"
        params = ("params unknown" if i.parameters is None
                  else f"{i.parameters:,} params at the default config")
        if i.parameter_groups:
            params += " (" + ", ".join(f"{k} {v:,}" for k, v in i.parameter_groups.items()) + ")"
        weights = (f"shipped: {i.shipped} ({i.shipped_protocol}"
                   + "".join(f"; --protocol {p}" for p in i.other_protocols) + ")"
                   if i.shipped else "no shipped checkpoint" if i.learned else "no weights")
        if i.shipped_parameters is not None:
            params = f"shipped {i.shipped_parameters:,} tensor values; {params}"
        inputs = i.shipped_inputs or i.inputs  # what `evaluate --model` reads by default
        click.echo(f"{i.name:<{width}}  {kind:<13}  inputs: {'+'.join(inputs):<14}  "
                   f"{weights:<46}  {params}")
