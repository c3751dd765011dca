"""The CLI's core commands and the README/CI contract."""
import json
import re
import shutil
import subprocess
import sys
from importlib.metadata import entry_points
from pathlib import Path

import pytest
from click.testing import CliRunner

import ogmbench
from ogmbench.cli.main import main

ROOT = Path(__file__).resolve().parents[1]


def test_version_and_help():
    runner = CliRunner()
    out = runner.invoke(main, ["--version"])
    assert out.exit_code == 0 and ogmbench.__version__ in out.output
    out = runner.invoke(main, ["--help"])
    assert out.exit_code == 0
    for command in ("bench", "build-grids", "info", "selfcheck"):
        assert command in out.output


def test_console_script_is_installed():
    """The ``ogmbench`` script pip installs (not ``python -m ogmbench.cli.main``) starts the CLI."""
    exe = shutil.which("ogmbench")
    if exe is None:
        pytest.skip("no `ogmbench` on PATH: the package is not installed (pip install -e .)")
    scripts = [ep for ep in entry_points(group="console_scripts") if ep.name == "ogmbench"]
    assert [ep.value for ep in scripts] == ["ogmbench.cli.main:main"]
    result = subprocess.run([exe, "--version"], capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == f"ogmbench, version {ogmbench.__version__}"
    # a bad argument through the script: exit status 2, no traceback
    result = subprocess.run([exe, "build-grids", "--dataset", "nope"], capture_output=True,
                            text=True, cwd=ROOT)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "nope" in result.stderr


def test_selfcheck_passes():
    out = CliRunner().invoke(main, ["selfcheck"])
    assert out.exit_code == 0, out.output
    assert out.output.count("PASS") == 4


def test_bench_kernels_json_reports_measured_figures():
    out = CliRunner().invoke(main, ["bench", "kernels", "--pairs", "200", "--reference-pairs", "1",
                                    "--json", "--no-cold"])
    assert out.exit_code == 0, out.output
    results = json.loads(out.output)
    occ = results["occupancy"]
    assert occ["n_points"] == 35_000
    for key in ("ground_ms", "ray_cast_ms", "fusion_ms", "naive_ray_cast_ms"):
        assert occ[key] > 0
    assert occ["ground_precision"] > 0.9
    assert results["machine"]["cores"] >= 1
    is_ = results["image_similarity"]
    assert is_["single_pair_us"] > 0 and is_["numpy_two_pass_minimum_accumulate_us"] > 0


def test_ci_runs_exactly_the_readme_test_command():
    readme = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```bash\n(.*?)\n```", readme, flags=re.S)
    test_command = next(b for b in blocks if "pytest" in b).strip()
    ci_lines = [line for line in (ROOT / ".ci/run").read_text().splitlines()
                if line and not line.startswith("#") and not line.startswith(("set ", "cd "))]
    assert ci_lines == [test_command]


def test_bench_latency_times_predict_through_the_evaluator(make_store, tmp_path):
    from conftest import SceneSpec

    store = make_store({"a": SceneSpec(frames=60, split="test")})
    out = CliRunner().invoke(main, ["bench", "latency", "--model", "last-frame", "--store",
                                    str(store.path), "--windows", "3", "--stride", "5",
                                    "--out", str(tmp_path / "lat")])
    assert out.exit_code == 0, out.output
    summary = json.loads((tmp_path / "lat" / "latency_last-frame.json").read_text())
    assert set(summary) == {"15_frames_1_sample", "30_frames_best_of_10"}
    for row in summary.values():
        assert row["batches_timed"] == 2 and row["median_ms"] > 0     # the first batch left out
        assert Path(row["results"]).is_file()
    assert "15_frames_1_sample: median" in out.output
