"""``ogmbench selfcheck``: compiled kernels against their NumPy definitions."""
from __future__ import annotations

import sys

import click


@click.command()
def selfcheck() -> None:
    """Check the numba kernels against plain NumPy/Python on synthetic data (a few seconds)."""
    from ogmbench.bench.selfcheck import run_selfcheck

    results = run_selfcheck()
    for r in results:
        click.echo(f"{'PASS' if r.passed else 'FAIL'}  {r.name:<20} {r.detail}  ({r.seconds:.2f} s)")
    failed = [r.name for r in results if not r.passed]
    if failed:
        click.echo(f"selfcheck failed: {', '.join(failed)}", err=True)
        sys.exit(1)
    click.echo(f"selfcheck passed: {len(results)} checks")
