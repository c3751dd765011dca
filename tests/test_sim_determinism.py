"""Same seed, same bytes (whatever the number of workers); another seed, other bytes."""
import hashlib
import os

import pytest

from ogmbench.sim.run import SimConfig, simulate


def _digest(root):
    out = {}
    for d, _, files in os.walk(root):
        for f in files:
            p = os.path.join(d, f)
            with open(p, "rb") as fh:
                out[os.path.relpath(p, root)] = hashlib.sha256(fh.read()).hexdigest()
    return out


@pytest.mark.parametrize("fmt", ["nuscenes", "waymo"])
def test_same_seed_byte_identical(tmp_path, fmt):
    kw = dict(format=fmt, scenes=2, seconds=1.0, camera_width=96, camera_height=54)
    a = _digest(simulate(SimConfig(out=str(tmp_path / "a"), seed=7, workers=1, **kw), progress=False) and tmp_path / "a")
    b = _digest(simulate(SimConfig(out=str(tmp_path / "b"), seed=7, workers=2, **kw), progress=False) and tmp_path / "b")
    assert len(a) >= (3 if fmt == "waymo" else 20) and a == b
    c = _digest(simulate(SimConfig(out=str(tmp_path / "c"), seed=8, workers=1, **kw), progress=False) and tmp_path / "c")
    data = [k for k in a if k.endswith((".bin", ".tfrecord", ".jpg"))]
    assert data and all(a[k] != c.get(k) for k in data if k in c)
    assert set(a) != set(c) or any(a[k] != c[k] for k in data)
