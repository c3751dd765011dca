"""Where build-grids' time goes: the stage clock, the merged per-stage profile of a build and
``build-grids --profile``, on the tiny simulated nuScenes dataroot."""
from __future__ import annotations

import pytest
from click.testing import CliRunner

from ogmbench.data import stages
from ogmbench.data.stages import STAGES, StageClock, stage, stage_profile


class FakeClock:
    """``time.perf_counter`` that moves only when told."""

    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


def test_nested_stages_are_exclusive(monkeypatch):
    fake = FakeClock()
    monkeypatch.setattr(stages.time, "perf_counter", fake)
    clock = StageClock()
    with clock.active():
        with stage("read"):
            fake.now += 1.0
            with stage("plausibility"):   # as check_sweep inside a source's reader
                fake.now += 0.25
            fake.now += 0.5
        fake.now += 7.0                   # in no stage
        with stage("write"):
            fake.now += 2.0
    assert clock.seconds["read"] == pytest.approx(1.5)
    assert clock.seconds["plausibility"] == pytest.approx(0.25)
    assert clock.seconds["write"] == pytest.approx(2.0)
    assert set(clock.seconds) == set(STAGES)
    profile = stage_profile([clock.seconds], [10.75], 11.0, frames=2)
    assert [r.stage for r in profile.rows] == [*STAGES, "other"]
    assert profile.seconds("other") == pytest.approx(7.0)
    assert sum(r.share for r in profile.rows) == pytest.approx(1.0)


def test_stage_outside_a_clock_costs_nothing_and_a_typo_is_an_error():
    with stage("ground"):   # no active clock (bench ground, tests): a no-op
        pass
    clock = StageClock()
    with pytest.raises(ValueError, match="unknown build stage 'grond'"):
        with clock.active(), stage("grond"):
            pass
    with stage("ground"):   # the clock was deactivated on the way out of the error
        pass
    assert clock.seconds["ground"] == 0.0


def test_a_build_reports_every_stage_and_they_add_up_to_the_scene_time(sim_nuscenes_root, tmp_path):
    from ogmbench.data.build import BuildConfig
    from ogmbench.data.build_store import build_store
    from ogmbench.data.sources.nuscenes import NuScenesSource

    summary = build_store(NuScenesSource(str(sim_nuscenes_root), "v1.0-mini"), tmp_path / "s.zarr",
                          BuildConfig(), workers=1, progress=False)
    assert not summary.failed and summary.frames > 0
    profile = summary.profile()
    assert [r.stage for r in profile.rows] == [*STAGES, "other"]
    for row in profile.rows:   # every stage of this build ran (the simulator writes boxes, maps, a camera)
        assert row.seconds > 0, row
    assert profile.scene_seconds == pytest.approx(sum(r.seconds for r in summary.built))
    assert sum(r.seconds for r in profile.rows) == pytest.approx(profile.scene_seconds)
    # the named stages cover the scenes' time: what is left is bookkeeping between them
    assert profile.seconds("other") < 0.15 * profile.scene_seconds, profile.table()
    assert profile.scene_seconds <= profile.wall_seconds
    assert (profile.scenes, profile.frames) == (len(summary.built), summary.frames)
    assert profile.sweeps == sum(r.sweeps for r in summary.built)
    for report in summary.built:
        assert sum(report.stage_seconds.values()) <= report.seconds


def test_build_grids_profile_prints_the_stage_table(sim_nuscenes_root, tmp_path):
    from ogmbench.cli.main import main

    scene = "scene-sim00011-0000"
    out = CliRunner().invoke(main, [
        "build-grids", "--dataset", "nuscenes", "--dataroot", str(sim_nuscenes_root),
        "--version", "v1.0-mini", "--out", str(tmp_path / "p.zarr"), "--workers", "1",
        "--scene", scene, "--no-progress", "--profile"])
    assert out.exit_code == 0, out.output
    lines = out.output.splitlines()
    start = lines.index("time per stage of the built scenes:")
    table = lines[start + 2:start + 2 + len(STAGES) + 2]
    assert [line.split()[0] for line in table[:len(STAGES)]] == [s.split()[0] for s in STAGES]
    assert table[len(STAGES)].startswith("other")
    assert table[-1].startswith("scenes total")
    shares = [float(line.split()[-2].rstrip("%")) for line in table[:-1]]
    assert sum(shares) == pytest.approx(100.0, abs=0.1 * len(shares))
    assert "1 scenes," in out.output
    # without --profile, no table
    out = CliRunner().invoke(main, [
        "build-grids", "--dataset", "nuscenes", "--dataroot", str(sim_nuscenes_root),
        "--version", "v1.0-mini", "--out", str(tmp_path / "p.zarr"), "--workers", "1",
        "--scene", scene, "--no-progress"])
    assert out.exit_code == 0 and "time per stage" not in out.output
