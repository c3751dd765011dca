"""The shared map raster: its margin rule covers every cell of every frame; sampling is exact."""
import pickle

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from ogmbench.data.formats.tfrecord import TFRecordError
from ogmbench.data.sources.map_raster import MapRaster
from ogmbench.grid import GridSpec, transform_matrix


@settings(max_examples=40, deadline=None)
@given(xy=st.lists(st.tuples(st.floats(-500, 500), st.floats(-500, 500)), min_size=1, max_size=5),
       yaw=st.floats(-np.pi, np.pi))
def test_margin_rule_covers_every_cell_centre(xy, yaw):
    grid = GridSpec()
    positions = np.array(xy, dtype=np.float64)
    x0, y0, rows, cols = MapRaster.bounds(positions, grid)
    raster = MapRaster(np.ones((1, rows, cols), np.uint8), x0, y0, grid)
    q = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
    for p in positions:
        # an all-ones raster: any cell centre outside it would read 0
        assert raster(transform_matrix([p[0], p[1], 0.0], q)).all()


def test_sampling_reads_the_cell_under_each_centre():
    grid = GridSpec(height=8, width=8, resolution=1.0)
    layers = np.arange(20 * 20, dtype=np.uint8).reshape(1, 20, 20)
    raster = MapRaster(layers, -10.0, -10.0, grid)
    out = raster.sample(np.eye(2), np.array([0.0, 0.0]))[0]
    xs, ys = grid.cell_centres()
    # brute force: the cell whose [x0 + j, x0 + j + 1) x [y0 + i, y0 + i + 1) holds the centre
    expect = layers[0, (np.floor(ys) + 10).astype(int), (np.floor(xs) + 10).astype(int)]
    np.testing.assert_array_equal(out, expect)
    far = raster.sample(np.eye(2), np.array([1000.0, 0.0]))
    assert not far.any()          # 0 outside the raster


def test_tfrecord_error_keeps_its_fields_when_pickled():
    e = TFRecordError("a.tfrecord", "data CRC mismatch in record at byte offset 16", 64)
    back = pickle.loads(pickle.dumps(e))
    assert (str(back), back.reason, back.next_offset) == (str(e), e.reason, 64)
