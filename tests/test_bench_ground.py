"""``ogmbench bench ground`` end to end on a tiny simulated dataroot, and its bad input."""
import json

import pytest
from click.testing import CliRunner

from ogmbench.bench.ground_bench import BANDS, band_name, bench_ground
from ogmbench.cli.main import main
from ogmbench.data.sim.run import SimConfig, simulate


@pytest.fixture(scope="module")
def varied_root(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("g") / "varied")
    simulate(SimConfig(out=out, scenes=1, seconds=1.0, seed=7, workers=1, terrain="varied",
                       camera_width=16, camera_height=16), progress=False)
    return out


def test_bench_ground_bands_add_up(varied_root):
    r = bench_ground([varied_root], "v1.0-mini", max_sweeps=4)
    m = r["methods"]["ogmbench"]
    assert r["sweeps"] == 4 and set(m["bands"]) == {band_name(*b) for b in BANDS}
    for key in ("ground_points", "nonground_points"):
        assert sum(b[key] for b in m["bands"].values()) == m["all"][key] > 0
    assert 0.9 < m["all"]["ground_recall"] <= 1 and 0.9 < m["all"]["nonground_recall"] <= 1


def test_cli_bench_ground_json(varied_root):
    res = CliRunner().invoke(main, ["bench", "ground", "--dataroot", varied_root, "--max-sweeps", "2", "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.output)
    assert out["ground"]["given"]["sweeps"] == 2


def test_cli_bench_ground_bad_input(tmp_path, varied_root):
    res = CliRunner().invoke(main, ["bench", "ground", "--dataroot", str(tmp_path / "none")])
    assert res.exit_code != 0 and "Traceback" not in res.output
    res = CliRunner().invoke(main, ["bench", "ground", "--compare", "nothing", "--dataroot", varied_root])
    assert res.exit_code == 2 and "nothing" in res.output
    try:
        import pypatchworkpp  # noqa: F401
    except ImportError:
        res = CliRunner().invoke(main, ["bench", "ground", "--compare", "patchworkpp", "--dataroot", varied_root])
        assert res.exit_code == 1 and "pip install" in res.output and "Traceback" not in res.output


def test_compare_patchworkpp_on_the_same_sweeps(varied_root):
    pytest.importorskip("pypatchworkpp")
    r = bench_ground([varied_root], "v1.0-mini", max_sweeps=2, compare=("patchworkpp",))
    a, b = r["methods"]["ogmbench"], r["methods"]["patchworkpp"]
    assert a["all"]["ground_points"] == b["all"]["ground_points"] > 0 and b["ms_per_sweep"] > 0
