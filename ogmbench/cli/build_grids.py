"""``ogmbench build-grids`` and ``ogmbench info``."""
from __future__ import annotations

import sys

import click

from ogmbench.cli._user_errors import user_errors

EXIT_SCENES_FAILED = 3


def _names(value: str) -> tuple[str, ...]:
    value = value.strip()
    return () if value.lower() in ("", "none") else tuple(v.strip() for v in value.split(",") if v.strip())


@click.command("build-grids")
@click.option("--dataset", type=click.Choice(["nuscenes", "waymo", "pointclouds", "kitti"]),
              required=True)
@click.option("--dataroot", type=click.Path(file_okay=False), required=True,
              help="nuScenes dataroot, folder of Waymo .tfrecord segments, folder of scans, or "
                   "KITTI folder holding sequences/.")
@click.option("--version", default="v1.0-trainval", show_default=True,
              help="nuScenes version folder (nuscenes only).")
@click.option("--poses", "poses_csv", type=click.Path(dir_okay=False), default=None,
              help="Poses CSV (pointclouds only; default: <dataroot>/poses.csv).")
@click.option("--sensor-extrinsic", default=None,
              help="pointclouds: ego_from_sensor as 'x,y,z,qw,qx,qy,qz' (default: scans are in "
                   "the ego frame).")
@click.option("--sensor-height", default=None, type=float,
              help="pointclouds without --sensor-extrinsic, and kitti (default 1.73): sensor "
                   "height above the ego origin on the ground (m).")
@click.option("--sequences", default=None,
              help="kitti: comma-separated sequences to read, e.g. 00,08 (default: all).")
@click.option("--split", "split", type=click.Choice(["train", "val", "test", "semantickitti"]),
              default=None, help="kitti: the split of every sequence, or semantickitti (train "
              "00-07, 09, 10; val 08; test 11-21); default sha256 of the scene name.")
@click.option("--lasers", default="TOP", show_default=True,
              help="waymo: comma-separated lasers of a sweep (TOP, FRONT, SIDE_LEFT, SIDE_RIGHT, "
                   "REAR) or 'all'.")
@click.option("--returns", default="1", show_default=True, type=click.Choice(["1", "2", "1,2"]),
              help="waymo: range-image returns of a sweep (first, second, or both).")
@click.option("--out", required=True, type=click.Path(), help="Store to create or resume (.zarr).")
@click.option("--workers", default=2, show_default=True, type=click.IntRange(min=1))
@click.option("--executor", type=click.Choice(["process", "ray"]), default="process", show_default=True)
@click.option("--address", default=None, help="Ray cluster address (with --executor ray).")
@click.option("--overwrite", is_flag=True, help="Delete the store and rebuild every scene (only "
              "an ogmbench store is ever deleted).")
@click.option("--strict", is_flag=True, help="Fail a scene on the first unreadable or implausible "
              "sweep or image; refuse unknown --scene names.")
@click.option("--scene", "scenes", multiple=True, help="Build only this scene (repeatable; an "
              "unknown name is skipped and reported, exit 3).")
@click.option("--cameras", default="CAM_FRONT", show_default=True,
              help="Comma-separated camera channels to keep, or 'none'.")
@click.option("--map-layers", default="drivable_area,ped_crossing,stop_line", show_default=True,
              help="Comma-separated map layers, or 'none'.")
@click.option("--grid-size", default=128, show_default=True, type=click.IntRange(min=8))
@click.option("--resolution", default=1 / 3, show_default=True, type=click.FloatRange(min=0, min_open=True),
              help="Metres per cell.")
@click.option("--fusion", type=click.Choice(["dempster_shafer", "log_odds", "single_scan"]),
              default="dempster_shafer", show_default=True)
@click.option("--decay", default=0.9, show_default=True, type=click.FloatRange(0, 1))
@click.option("--conflict-reset", default=0.5, show_default=True,
              type=click.FloatRange(0, 1, min_open=True),
              help="Dempster-Shafer conflict above which a cell takes the new measurement "
                   "(motion); 1 = pure Dempster's rule.")
@click.option("--ego-body", default="-0.85,3.6,-1.05,1.05", show_default=True,
              help="x_min,x_max,y_min,y_max of the ego vehicle in its frame (returns inside "
                   "are dropped), or 'none'.")
@click.option("--progress/--no-progress", default=True, show_default=True)
@click.option("--profile", is_flag=True, help="At the end, print the built scenes' time per "
              "stage (open, read, plausibility, select, ground, ray cast, fusion, camera, map, "
              "boxes, write), summed over the workers.")
def build_grids(dataset, dataroot, version, poses_csv, sensor_extrinsic, sensor_height, sequences,
                split, lasers, returns, out, workers, executor, address, overwrite, strict, scenes,
                cameras, map_layers, grid_size, resolution, fusion, decay, conflict_reset, ego_body,
                progress, profile):
    """Turn raw driving logs into a Zarr store of L-OGMs, camera frames and map rasters.

    Exit status: 0 built (per-frame faults are skipped and counted), 1 a fatal error (bad
    dataroot, an --out that is not a store or overlaps the dataroot, a store of other options
    or locked by another build, a full or read-only disk), 2 bad arguments, 3 some scenes
    failed (under --strict, or an unknown --scene name).
    """
    from ogmbench.data.build import BuildConfig
    from ogmbench.data.build_store import build_store
    from ogmbench.data.fusion import FusionParams
    from ogmbench.grid import GridSpec
    from ogmbench.data.occupancy import OccupancyParams
    from ogmbench.data.sources import open_source

    if grid_size % 2:
        raise click.BadParameter("must be even", param_hint="--grid-size")
    body = None
    if ego_body.strip().lower() != "none":
        try:
            body = tuple(float(v) for v in ego_body.split(","))
        except ValueError:
            body = ()
        if len(body) != 4 or body[0] >= body[1] or body[2] >= body[3]:
            raise click.BadParameter("expected x_min,x_max,y_min,y_max or 'none'",
                                     param_hint="--ego-body")
    options = {}
    if dataset == "nuscenes":
        options["version"] = version
    elif dataset == "waymo":
        options["lasers"] = "all" if lasers.strip().lower() == "all" else _names(lasers)
        options["returns"] = tuple(int(r) for r in returns.split(","))
    elif dataset == "pointclouds":
        if poses_csv:
            options["poses_csv"] = poses_csv
        if sensor_extrinsic:
            options["sensor_extrinsic"] = sensor_extrinsic
        if sensor_height is not None:
            options["sensor_height"] = sensor_height
    elif dataset == "kitti":
        if sequences is not None:
            options["sequences"] = sequences
        if sensor_height is not None:
            options["sensor_height"] = sensor_height
        if split is not None:
            options["split"] = split
    if dataset != "kitti":
        for value, hint in ((sequences, "--sequences"), (split, "--split")):
            if value is not None:
                raise click.BadParameter("only with --dataset kitti", param_hint=hint)
    with user_errors():
        source = open_source(dataset, dataroot, **options)
        occupancy = OccupancyParams(ego_body=body)
        config = BuildConfig(grid=GridSpec(grid_size, grid_size, resolution),
                             occupancy=occupancy,
                             fusion=FusionParams(mode=fusion, decay=decay,
                                                 conflict_reset=conflict_reset),
                             cameras=_names(cameras), map_layers=_names(map_layers), strict=strict)
        summary = build_store(source, out, config, workers=workers, executor=executor,
                              address=address, overwrite=overwrite,
                              scenes=list(scenes) or None, progress=progress)
    click.echo(f"store: {summary.store}")
    click.echo(f"scenes built: {len(summary.built)}, already complete: "
               f"{len(summary.already_complete)}, failed: {len(summary.failed)}")
    click.echo(f"frames: {summary.frames} in {summary.seconds:.1f} s "
               f"({summary.frames_per_second:.1f} frames/s, --workers {workers})")
    for reason, count in sorted(summary.skipped().items()):
        click.echo(f"skipped: {count} x {reason}")
    faults = summary.faults()
    for message in faults[:10]:
        click.echo(f"  {message}")
    if len(faults) > 10:
        click.echo(f"  ... and {len(faults) - 10} more")
    for reason, count in sorted(summary.dropped_points().items()):
        if count:
            click.echo(f"dropped points: {count} x {reason}")
    if profile:
        click.echo("time per stage of the built scenes:")
        click.echo(summary.profile().table())
    for report in summary.failed:
        click.echo(f"failed scene {report.name}: {report.error}", err=True)
    if summary.failed:
        sys.exit(EXIT_SCENES_FAILED)


@click.command()
@click.argument("store", type=click.Path())
@click.option("--verify", is_flag=True,
              help="Read every chunk of every scene and list the missing or damaged ones "
                   "(exit 1 if any).")
@click.option("--wait", is_flag=True, help="If a build is writing the store, wait for it.")
def info(store, verify, wait):
    """Print a store's attributes, scenes per split, frames and size on disk."""
    import json

    from ogmbench.data.store import open_for_reading, store_summary, verify_store

    with user_errors(), open_for_reading(store, wait=wait) as s:
        summary = store_summary(s)
        unchecked = sum(not s.scene(n).has_checksums for n in s.scene_names())
        damage, counts = verify_store(s, progress=True) if verify else (None, None)
    click.echo(json.dumps(s.attrs, indent=2))
    for split, row in sorted(summary["splits"].items()):
        click.echo(f"{split:<6} scenes {row['scenes']:>5}  frames {row['frames']:>8}")
    click.echo(f"incomplete scenes (rebuilt on the next run): {summary['incomplete']}")
    click.echo(f"size on disk: {summary['bytes'] / 2**20:.1f} MiB")
    if unchecked:
        click.echo(f"note: {unchecked} scene(s) were built before chunk checksums: a missing "
                   "chunk is caught, a flipped bit is not (rebuild with --overwrite to add them)")
    if verify:
        for d in damage:
            click.echo(f"damaged: {d}")
        click.echo(f"verified {counts['chunks']} chunks of {counts['scenes']} scenes: "
                   f"{len(damage)} damaged")
        if damage:
            sys.exit(1)
