"""ogmbench.compile_time: numba compile seconds of a process, and their sum over processes."""
from __future__ import annotations

import importlib.util
import sys
import textwrap

import numpy as np
from numba import njit

from ogmbench.compile_time import (CompileStats, record_compiles, this_process,
                                   total_over_processes)


def test_a_fresh_kernel_counts_once_and_a_second_call_with_the_same_types_not_at_all():
    @njit
    def add_one(x):     # scalars: an array argument would also compile numba's own helpers
        return x + 1

    with record_compiles() as first:
        add_one(1.0)
    assert first.seconds > 0 and first.cpu_seconds > 0 and first.specialisations == 1
    assert first.process == this_process()
    with record_compiles() as again:
        add_one(2.0)                 # same types: the specialisation is there
    assert again.seconds == 0 and again.specialisations == 0
    with record_compiles() as other:
        add_one(np.int32(3))         # other types: one more specialisation
    assert other.seconds > 0 and other.specialisations == 1


def test_nested_compiles_count_every_specialisation_but_their_seconds_once():
    @njit
    def inner(x):
        return x * 2.0

    @njit
    def outer(x):
        return inner(x) + 1.0

    with record_compiles(detail=True) as stats:
        with record_compiles() as nested_recording:
            outer(1.0)
    assert stats.specialisations == 2 and nested_recording.specialisations == 2
    names = {name.rsplit(".", 1)[-1]: f for name, f in stats.functions.items()}
    assert set(names) == {"inner", "outer"}
    assert names["inner"].signatures == ["float64"] and names["outer"].specialisations == 1
    assert names["inner"].within == [names["outer"].name] and names["outer"].within == [""]
    own = sum(f.seconds for f in stats.functions.values())
    # the outermost compile's seconds, split into each dispatcher's own share
    assert abs(own - stats.seconds) < 1e-6 * max(stats.seconds, 1.0) + 1e-9
    assert [f.name for f in stats.top(1)] == [max(stats.functions.values(),
                                                  key=lambda f: f.seconds).name]


def test_a_specialisation_loaded_from_the_disk_cache_counts_zero(tmp_path):
    source = tmp_path / "cached_kernel_for_compile_time_test.py"
    source.write_text(textwrap.dedent("""
        from numba import njit

        @njit(cache=True)
        def triple(x):
            return 3 * x
    """))

    def fresh_module():
        name = source.stem
        sys.modules.pop(name, None)
        spec = importlib.util.spec_from_file_location(name, source)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module

    with record_compiles() as cold:
        assert fresh_module().triple(2) == 6
    assert cold.specialisations == 1 and cold.seconds > 0
    with record_compiles() as warm:      # a new dispatcher: loads the cache beside the source
        assert fresh_module().triple(2) == 6
    assert warm.specialisations == 0 and warm.seconds == 0
    sys.modules.pop(source.stem, None)


def test_the_total_adds_other_processes_and_skips_the_parents_own_reports():
    parent = CompileStats(seconds=2.0, cpu_seconds=1.5, specialisations=3, process="h:1")
    reports = [CompileStats(1.0, 1.0, 2, "h:2"), CompileStats(0.5, 0.5, 1, "h:2"),
               CompileStats(0.25, 0.25, 1, "h:1"),       # ran in the parent: already counted
               CompileStats(0.0, 0.0, 0, "h:3"), None]   # a worker that compiled nothing
    total, processes = total_over_processes(parent, reports)
    assert (total.seconds, total.cpu_seconds, total.specialisations) == (3.5, 3.0, 6)
    assert processes == 2
    warm, none = total_over_processes(CompileStats(process="h:1"), [CompileStats(process="h:2")])
    assert (warm.seconds, warm.specialisations, none) == (0.0, 0, 0)


def test_simulate_and_build_store_report_the_compiles_of_the_process_that_ran_each_scene(
        tmp_path):
    from ogmbench.data.build import BuildConfig
    from ogmbench.data.build_store import build_store
    from ogmbench.data.sim.run import SimConfig, simulate
    from ogmbench.data.sources.nuscenes import NuScenesSource

    compiles: list[CompileStats] = []
    root = tmp_path / "sim"
    simulate(SimConfig(out=str(root), scenes=2, seconds=1.0, seed=1, workers=2,
                       camera_width=32, camera_height=18), progress=False, compiles=compiles)
    assert len(compiles) == 2 and all(isinstance(c, CompileStats) for c in compiles)
    assert all(c.process and c.process != this_process() for c in compiles)  # the workers

    source = NuScenesSource(str(root), "v1.0-mini")
    pooled = build_store(source, tmp_path / "pool.zarr", BuildConfig(), workers=2, progress=False)
    reports = pooled.compiles()
    assert len(reports) == len(pooled.built) == 2
    assert all(r.process and r.process != this_process() for r in reports)  # spawned workers

    with record_compiles() as parent:   # in this process: counted once, by the parent
        summary = build_store(source, tmp_path / "g.zarr", BuildConfig(), workers=1,
                              progress=False)
    reports = summary.compiles()
    assert len(reports) == len(summary.built) == 2
    assert {r.process for r in reports} == {this_process()}
    total, _ = total_over_processes(parent, reports)
    assert total.specialisations == parent.specialisations


def test_the_demo_line_says_what_the_seconds_are():
    from pathlib import Path

    from ogmbench.demo import DemoResult

    result = DemoResult(out=Path("d"), dataroot=Path("d/r"), store=Path("d/s"),
                        seconds={"simulate": 100.0, "build_grids": 200.0, "evaluate": 80.0})
    result.compiles = {"simulate": CompileStats(), "build_grids": CompileStats(),
                       "evaluate": CompileStats()}
    assert result.compile_line() == ("one-time compilation (numba, cached for later runs): 0 s "
                                     "of the 380 s (every kernel came from the numba cache)")
    result.compiles = {"simulate": CompileStats(20.4, 20.0, 30), "build_grids": CompileStats(),
                       "evaluate": CompileStats(6.2, 6.0, 12)}
    result.compile_processes = 1
    assert result.compile_line() == (
        "one-time compilation (numba, cached for later runs): 27 s of the 380 s (simulate 20 s, "
        "evaluate 6.2 s; 42 specialisations compiled)")
    result.compile_processes = 3
    assert result.compile_line(381.0) == (
        "one-time compilation (numba, cached for later runs): 27 s summed over 3 processes that "
        "compile side by side, so no share of the 381 s wall time (simulate 20 s, evaluate 6.2 s; "
        "42 specialisations compiled)")
