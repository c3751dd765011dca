"""`ogmbench simulate`: bad arguments give one line and exit status 2, never a traceback."""
import os
import subprocess
import sys

import pytest
from click.testing import CliRunner

from ogmbench.cli.simulate import simulate

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _run(args):
    r = CliRunner().invoke(simulate, args)
    return r.exit_code, r.output


@pytest.mark.parametrize("args, needle", [
    (["--scenes", "-1"], "--scenes must be a positive integer"),
    (["--scenes", "0"], "--scenes must be a positive integer"),
    (["--seconds", "-3"], "--seconds must be between"),
    (["--workers", "-2"], "--workers must be >= 0"),
    (["--seed", "-1"], "--seed must be >= 0"),
    (["--camera-size", "big"], "--camera-size"),
])
def test_bad_numbers(tmp_path, args, needle):
    code, out = _run(["--out", str(tmp_path / "o")] + args)
    assert code == 2, out
    assert needle in out and "Traceback" not in out
    assert len(out.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()  # nothing written for a bad request


def test_unwritable_out(tmp_path):
    f = tmp_path / "a_file"
    f.write_text("x")
    code, out = _run(["--out", str(f / "sub"), "--scenes", "1", "--seconds", "1"])
    assert code == 2 and "cannot write to output directory" in out and "Traceback" not in out
    assert len(out.strip().splitlines()) == 1
    code, out = _run(["--out", str(f), "--scenes", "1", "--seconds", "1"])
    assert code == 2 and "not a directory" in out


def test_non_empty_out_needs_overwrite(tmp_path):
    (tmp_path / "keep.txt").write_text("user data")
    code, out = _run(["--out", str(tmp_path), "--scenes", "1", "--seconds", "1"])
    assert code == 2 and "--overwrite" in out and len(out.strip().splitlines()) == 1
    code, out = _run(["--out", str(tmp_path), "--scenes", "1", "--seconds", "1", "--overwrite", "--no-progress",
                      "--camera-size", "64x36", "--format", "waymo", "--workers", "1"])
    assert code == 0, out
    assert (tmp_path / "keep.txt").read_text() == "user data"   # only our own outputs are replaced
    assert len(list(tmp_path.glob("*.tfrecord"))) == 1


def test_subprocess_one_line_exit_2(tmp_path):
    cmd = [sys.executable, "-c", "from ogmbench.cli.simulate import simulate; simulate()",
           "--out", str(tmp_path / "x"), "--scenes", "-4"]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=60)
    assert r.returncode == 2
    assert r.stderr.strip() == "Error: --scenes must be a positive integer, got -4"
    assert "Traceback" not in r.stdout + r.stderr
