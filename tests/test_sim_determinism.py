"""Same seed, same bytes (whatever the number of workers); another seed, other bytes."""
import hashlib
import os

import pytest

from ogmbench.data.sim.run import SimConfig, simulate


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
    kinds = (".bin", ".tfrecord", ".jpg")
    data_a = {k: h for k, h in a.items() if k.endswith(kinds)}
    data_c = {k: h for k, h in c.items() if k.endswith(kinds)}
    # another seed: as many data files of each kind (file names carry the seed), and no data
    # file of one run has the bytes of any data file of the other
    count = lambda d: sorted(k.rsplit(".", 1)[-1] for k in d)  # noqa: E731
    assert data_a and count(data_a) == count(data_c)
    assert set(data_a.values()).isdisjoint(data_c.values())
