"""The simulator's output is pinned: speed work must not change a byte.

The reference digests were produced by the simulator at the commit "sim: pedestrians sidestep
and yield..." (the one the benchmark store is built from), in this project's environment.
Floating-point results and JPEG bytes can differ with other numpy / OpenCV builds, so the test
skips (and says so) where those versions differ from the ones the digests were made with.
A deliberate change of what the simulator writes (not of how fast) updates a digest here, in
the same commit, with the reason in its message.
"""
import hashlib
import os

import cv2
import numpy as np
import pytest

from ogmbench.sim.run import SimConfig, simulate
from ogmbench.sim.scene import make_scene

MADE_WITH = {"numpy": "1.26.4", "cv2": "4.11.0"}
REFERENCE = {
    "nuscenes": "c2c53115b05c45138530e5b19e2b74acc73aec2dadc6efe4f9259d987028cee7",
    # updated when segments gained second returns, camera projections and "lasers" in the
    # config record (TOP's first return, poses, FRONT images and labels compared unchanged)
    "waymo": "c386368be72ebcf513e30d69c908cdcfb5f61768598310c1b29bb06e1ca283ec",
    "traffic": "03edfbebec40d2c737fdca3d032430058a2cfc87851c413bfe5420d8365b70fb",
}


def tree_digest(root) -> str:
    """SHA-256 over every file's relative path and content, in sorted order."""
    h = hashlib.sha256()
    for d, _, files in sorted(os.walk(root)):
        for f in sorted(files):
            p = os.path.join(d, f)
            h.update(os.path.relpath(p, root).encode() + b"\0")
            with open(p, "rb") as fh:
                h.update(hashlib.sha256(fh.read()).digest())
    return h.hexdigest()


@pytest.fixture(autouse=True)
def _same_environment():
    have = {"numpy": np.__version__, "cv2": cv2.__version__}
    if have != MADE_WITH:
        pytest.skip(f"reference digests were made with {MADE_WITH}, this environment has {have}")


@pytest.mark.parametrize("fmt", ["nuscenes", "waymo"])
def test_files_match_reference(tmp_path, fmt):
    simulate(SimConfig(out=str(tmp_path / "o"), format=fmt, scenes=1, seconds=2.0, seed=3, workers=1,
                       camera_width=160, camera_height=90, all_cameras=(fmt == "nuscenes")), progress=False)
    assert tree_digest(tmp_path / "o") == REFERENCE[fmt]


def test_traffic_matches_reference():
    # 20 s of a pedestrian-heavy scene (seed 12 froze pedestrians before they sidestepped)
    tr = make_scene(12, 0, 20.0).traj
    h = hashlib.sha256()
    for a in (tr.pose, tr.speed, tr.present, tr.extra["blocker"]):
        h.update(np.ascontiguousarray(a).tobytes())
    assert h.hexdigest() == REFERENCE["traffic"]
