"""The simulator's output is pinned, and the same on every x86-64 CPU.

``tests/data/sim_reference.json`` holds the decoded content (``ogmbench.data.sim.content``: points,
labels, poses, boxes, image pixels, range images, traffic arrays, per frame) of three small jobs:
one nuScenes scene and one Waymo segment of 2 s, and 20 s of a pedestrian-heavy scene's traffic.
Every array is compared exactly (the simulator is bit-stable, docs/simulator.md); a failure names
the stream, the array and the first differing frame, and says by how much it differs.

Floating-point results and JPEG bytes can differ with other numpy / OpenCV *builds*, so the
golden checks skip (and say so) where those versions differ from the ones the reference was made
with. A deliberate change of what the simulator writes (not of how fast) rewrites the reference
with ``python scripts/cpu_dispatch_probe.py --write-reference tests/data/sim_reference.json`` in
the same commit, with the reason in its message.

The dispatch test runs the same jobs in subprocesses with the CPU-dependent paths restricted or
perturbed (numpy's baseline loops,
numba's generic CPU, OpenCV unoptimised, another OpenBLAS kernel family, and numpy's
transcendental ufuncs nudged by one ulp, which is how an AVX-512 CPU's SVML loops differ from an
AVX2 CPU's), and must give the full dispatch's content (the reference's, or with other builds a
full-dispatch subprocess's).
"""
import importlib.util
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from ogmbench.data.sim.content import (compare_content, content_from_json, dataset_content,
                                       traffic_content)
from ogmbench.data.sim.run import SimConfig, simulate
from ogmbench.data.sim.scene import make_scene

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = json.loads((Path(__file__).parent / "data" / "sim_reference.json").read_text())


def _probe():
    spec = importlib.util.spec_from_file_location("cpu_dispatch_probe", ROOT / "scripts" / "cpu_dispatch_probe.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def same_builds():
    have = {"numpy": np.__version__, "cv2": cv2.__version__}
    if have != REFERENCE["made_with"]:
        pytest.skip(f"the reference was made with {REFERENCE['made_with']}, this environment has {have}")


def _assert_same(want, have):
    diff = compare_content(want, have)
    assert not diff, "content differs from the reference:\n" + "\n".join(diff)


@pytest.mark.parametrize("fmt", ["nuscenes", "waymo"])
def test_content_matches_reference(tmp_path, fmt, same_builds):
    out = tmp_path / "o"
    simulate(SimConfig(out=str(out), format=fmt, scenes=1, seconds=2.0, seed=3, workers=1,
                       camera_width=160, camera_height=90, all_cameras=(fmt == "nuscenes")), progress=False)
    _assert_same(content_from_json(REFERENCE[f"sim-{fmt}"]), dataset_content(str(out)))


def test_traffic_matches_reference(same_builds):
    # 20 s of a pedestrian-heavy scene (seed 12 froze pedestrians before they sidestepped)
    _assert_same(content_from_json(REFERENCE["traffic"]), traffic_content(make_scene(12, 0, 20.0).traj))


def test_compare_names_the_array_and_frame(tmp_path):
    # the failure message is what a maintainer reads: it must point at the difference
    traj = make_scene(12, 0, 4.0).traj
    want = traffic_content(traj)
    traj.speed[7, 3] = np.nextafter(traj.speed[7, 3], np.inf)
    diff = compare_content(want, traffic_content(traj))
    assert len(diff) == 1 and "array speed differs in 1 of" in diff[0] and "first at frame 7" in diff[0]


def test_same_content_under_restricted_dispatch(tmp_path):
    """Restricted and perturbed dispatch in subprocesses gives the full dispatch's content: the
    reference's (made with full dispatch, and matched in-process by the tests above) where the
    builds are the reference's, else a full-dispatch subprocess's.

    The traffic runs under every restriction; the nuScenes scene under all but numba's generic
    CPU, whose compile of the sensor kernels alone would take half a minute of the suite (the
    probe, ``scripts/cpu_dispatch_probe.py --job sim-nuscenes``, checks it: identical). The two
    jobs run side by side."""
    probe = _probe()
    without_generic = "+".join(p for p in probe.RESTRICTED.split("+") if p != "numba-generic")
    runs = {"traffic": probe.RESTRICTED, "sim-nuscenes": without_generic}
    same_builds = {"numpy": np.__version__, "cv2": cv2.__version__} == REFERENCE["made_with"]
    started = []
    for job, restricted in runs.items():
        for variant in ((restricted,) if same_builds else ("host", restricted)):
            res = tmp_path / f"{job}-{len(started)}.json"
            started.append((job, variant, res, probe.start_variant(job, variant, str(res),
                                                                  numba_cache=str(tmp_path / f"numba-{job}"))))
    got = {}
    for job, variant, res, proc in started:
        _, err = proc.communicate()
        assert proc.returncode == 0, err[-2000:]
        got[job, variant] = content_from_json(json.loads(res.read_text()))
    for job, restricted in runs.items():
        full = content_from_json(REFERENCE[job]) if same_builds else got[job, "host"]
        diff = compare_content(full, got[job, restricted])
        assert not diff, f"{job} under {restricted}:\n" + "\n".join(diff)
