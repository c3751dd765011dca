"""The CLI's core commands and the README/CI contract."""
import json
import re
import subprocess
import sys
from pathlib import Path

from click.testing import CliRunner

import ogmbench
from cli.main import main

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
    result = subprocess.run([sys.executable, "-m", "cli.main", "--version"], capture_output=True,
                            text=True, cwd=ROOT)
    assert result.returncode == 0 and "ogmbench" in result.stdout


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


def test_ci_runs_exactly_the_readme_test_command():
    readme = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```bash\n(.*?)\n```", readme, flags=re.S)
    test_command = next(b for b in blocks if "pytest" in b).strip()
    ci_lines = [line for line in (ROOT / ".ci/run").read_text().splitlines()
                if line and not line.startswith("#") and not line.startswith(("set ", "cd "))]
    assert ci_lines == [test_command]
