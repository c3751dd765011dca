"""``ogmbench simulate``: write a simulated driving dataset in nuScenes or Waymo format."""
from __future__ import annotations

import click


WAYMO_PROTOS_INSTALL = "pip install --no-deps waymo-open-dataset-tf-2-12-0==1.6.7"


def _check_waymo_protos() -> None:
    """One line naming the install command when the Waymo protos cannot be imported."""
    try:
        from waymo_open_dataset import dataset_pb2, label_pb2  # noqa: F401
        from waymo_open_dataset.protos import map_pb2  # noqa: F401
    except ImportError as exc:
        raise click.ClickException(f"--format waymo needs the Waymo Open Dataset protos "
                                   f"({exc.name or 'waymo_open_dataset'} cannot be imported): "
                                   f"{WAYMO_PROTOS_INSTALL}") from None


class _BadRequest(click.ClickException):
    """A bad argument or an unusable --out: one line on stderr, exit status 2 (as click's usage errors)."""

    exit_code = 2


@click.command("simulate")
@click.option("--out", required=True, type=click.Path(), help="Output directory (nuScenes dataroot or folder of Waymo segments).")
@click.option("--format", "fmt", type=click.Choice(["nuscenes", "waymo"]), default="nuscenes", show_default=True)
@click.option("--scenes", default=8, show_default=True, type=int, help="Number of scenes.")
@click.option("--seconds", default=20.0, show_default=True, type=float, help="Length of each scene.")
@click.option("--seed", default=0, show_default=True, type=int, help="Master seed; same seed, same bytes.")
@click.option("--workers", default=0, show_default=True, type=int, help="Processes (0 = one per CPU).")
@click.option("--overwrite", is_flag=True, help="Replace what a previous run wrote in --out.")
@click.option("--all-cameras", is_flag=True, help="nuScenes: render all six cameras, not only CAM_FRONT.")
@click.option("--camera-size", default="800x450", show_default=True, help="Image size WIDTHxHEIGHT.")
@click.option("--version", default="v1.0-mini", show_default=True, help="nuScenes version folder.")
@click.option("--lasers", type=click.Choice(["top", "all"]), default="top", show_default=True,
              help="waymo: the TOP laser, or all five (TOP, FRONT, SIDE_LEFT, SIDE_RIGHT, REAR).")
@click.option("--terrain", type=click.Choice(["flat", "varied"]), default="flat", show_default=True,
              help="flat: the ground plane z = 0 (what the benchmark store is built from); varied: "
                   "grades, crown, curbs, ramps, rough verges, vehicle clearance (docs/simulator.md).")
@click.option("--progress/--no-progress", default=True, show_default=True)
def simulate(out, fmt, scenes, seconds, seed, workers, overwrite, all_cameras, camera_size, version, lasers,
             terrain, progress):
    """Simulate driving scenes (procedural world, IDM traffic, ray-cast lidar and cameras) and
    write them in the real nuScenes or Waymo Open Dataset format.

    Exit status: 0 written, 1 a missing dependency (the Waymo protos), 2 bad arguments or an
    unusable --out.
    """
    from ogmbench.data.sim.run import SimConfig, SimulationError, simulate as run

    try:
        w, h = (int(v) for v in camera_size.lower().split("x"))
    except ValueError:
        raise _BadRequest(f"--camera-size: expected WIDTHxHEIGHT, got {camera_size!r}") from None
    cfg = SimConfig(out=out, format=fmt, scenes=scenes, seconds=seconds, seed=seed, workers=workers,
                    overwrite=overwrite, all_cameras=all_cameras, camera_width=w, camera_height=h,
                    version=version, lasers=lasers, terrain=terrain)
    try:
        cfg.validate()
    except SimulationError as exc:
        raise _BadRequest(str(exc).splitlines()[0]) from None
    if fmt == "waymo":
        _check_waymo_protos()  # before anything is written to --out
    try:
        summary = run(cfg, progress=progress)
    except SimulationError as exc:
        raise _BadRequest(str(exc).splitlines()[0]) from None
    layouts = ", ".join(sorted({s["layout"] for s in summary["scenes"]}))
    click.echo(f"wrote {len(summary['scenes'])} {fmt} scenes to {out} (layouts: {layouts})")
