"""How much scenes differ: per-seed statistics of layout, traffic and the ego's speed profile.

``python scripts/sim_stats.py --seeds 20 --seconds 20`` prints the table that
docs/simulator.md reports. ``ped_freezes`` counts pedestrians deadlocked for 3 s or more
(:func:`ogmbench.data.sim.agents.pedestrian_freezes`). "Visible moving agents" counts agents that move (peak speed > 0.5
m/s) and put at least 5 LIDAR_TOP points on their box in at least one key frame (2 Hz), i.e.
what the sweeps themselves show, not what exists in the world.
"""
from __future__ import annotations

import argparse
import statistics

import numpy as np

from ogmbench.data.sim import lidar
from ogmbench.data.sim.agents import pedestrian_freezes
from ogmbench.data.sim.scene import make_scene


def scene_stats(seed: int, seconds: float = 20.0, index: int = 0) -> dict:
    """Statistics of scene ``index`` under ``seed``."""
    sc = make_scene(seed, index, seconds)
    tr = sc.traj
    rng = np.random.default_rng(seed)
    seen = np.zeros(len(tr.specs), np.int64)
    for k in range(0, len(tr.time), 10):
        t = float(tr.time[k])
        boxes, _ = sc.boxes_at(t)
        ret = lidar.nuscenes_sweep(lidar.HDL32E, sc.global_from_ego(t), boxes, sc.world, rng)
        c = np.bincount(ret.instance[ret.instance > 0], minlength=len(tr.specs))
        seen = np.maximum(seen, c)
    moving = tr.speed.max(axis=0) > 0.5
    visible = (seen >= 5) & moving
    visible[0] = False
    kinds = [tr.specs[i].kind for i in np.where(visible)[0]]
    v = tr.speed[:, 0]
    return {"seed": seed, "layout": sc.world.layout, "lanes": "/".join(map(str, sc.world.lanes_per_direction)),
            "visible_moving": int(visible.sum()),
            "visible_vehicles": sum(k in ("car", "van", "truck", "bus") for k in kinds),
            "visible_pedestrians": kinds.count("pedestrian"), "visible_cyclists": kinds.count("cyclist"),
            "ego_mean_speed": float(v.mean()), "ego_max_speed": float(v.max()),
            "ego_stopped_fraction": float(np.mean(v < 0.2)), "ego_stops": int(tr.ego_stops),
            "ego_distance": float(np.sum(v) * (tr.time[1] - tr.time[0])), "guard_events": tr.guard_events,
            "ped_freezes": len(pedestrian_freezes(tr)),
            "guard_max_speed": float(tr.extra.get("guard_max_speed", 0.0))}


def table(rows: list[dict]) -> str:
    """Markdown table of :func:`scene_stats` rows plus a summary line."""
    cols = ["seed", "layout", "lanes", "visible_moving", "visible_vehicles", "visible_pedestrians",
            "visible_cyclists", "ego_mean_speed", "ego_max_speed", "ego_stopped_fraction", "ego_stops",
            "ego_distance", "guard_events", "ped_freezes"]
    out = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        out.append("| " + " | ".join(f"{r[c]:.2f}" if isinstance(r[c], float) else str(r[c]) for c in cols) + " |")
    vm = [r["visible_moving"] for r in rows]
    ms = [r["ego_mean_speed"] for r in rows]
    lay = {k: sum(r["layout"] == k for r in rows) for k in sorted({r["layout"] for r in rows})}
    out.append("")
    out.append(f"layouts: {lay}; visible moving agents: min {min(vm)}, median {statistics.median(vm)}, "
               f"max {max(vm)}; ego mean speed: min {min(ms):.2f}, median {statistics.median(ms):.2f}, "
               f"max {max(ms):.2f} m/s; scenes where the ego stops at least once: "
               f"{sum(r['ego_stops'] > 0 for r in rows)}/{len(rows)}; guard events: "
               f"{sum(r['guard_events'] for r in rows)} in {sum(r['guard_events'] > 0 for r in rows)} scenes, "
               f"at speeds up to {max(r['guard_max_speed'] for r in rows):.2f} m/s; frozen pedestrians: "
               f"{sum(r['ped_freezes'] for r in rows)} in {sum(r['ped_freezes'] > 0 for r in rows)} scenes")
    return "\n".join(out)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=20)
    p.add_argument("--seconds", type=float, default=20.0)
    a = p.parse_args(argv)
    print(table([scene_stats(s, a.seconds) for s in range(a.seeds)]))


if __name__ == "__main__":
    main()
