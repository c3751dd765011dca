"""The package layout of docs/architecture.md, checked on the source: who may import whom, one
docstring per package, no top-level ``cli`` module, no research code in the installed packages."""
import ast
import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("ogmbench", "baselines", "lopr")


def modules(package: str):
    """(dotted name, path) of every module under ``package``."""
    for path in sorted((ROOT / package).rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        yield name, path


def imported(path: Path) -> set[str]:
    """Every module ``path`` imports, at any depth of the file (functions included)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
    return names


def area(name: str) -> str:
    parts = name.split(".")
    return parts[1] if parts[0] == "ogmbench" and len(parts) > 1 else parts[0]


# The layers of ogmbench: each may import the foundations (the top-level modules) and the
# layers listed for it, never one above it.
MAY_IMPORT = {"data": {"data"}, "models": {"data", "models"},
              "evaluation": {"data", "models", "evaluation"}}


def test_the_core_never_imports_the_models_or_the_cli():
    for name, path in modules("ogmbench"):
        if area(name) == "cli":
            continue
        bad = {m for m in imported(path)
               if m.split(".")[0] in ("lopr", "baselines", "cli") or m.startswith("ogmbench.cli")}
        assert not bad, f"{name} imports {sorted(bad)}"


@pytest.mark.parametrize("layer", sorted(MAY_IMPORT))
def test_a_layer_imports_only_the_layers_below_it(layer):
    inner = {"data", "models", "evaluation", "bench", "cli", "demo"}
    for name, path in modules("ogmbench"):
        if area(name) != layer:
            continue
        above = {m for m in imported(path)
                 if m.startswith("ogmbench.") and area(m) in inner and area(m) not in MAY_IMPORT[layer]}
        assert not above, f"{name} imports {sorted(above)}"


def test_library_code_never_imports_the_benchmarks():
    for name, path in modules("ogmbench"):
        if area(name) in ("bench", "cli"):
            continue
        bench = {m for m in imported(path) if m.startswith("ogmbench.bench")}
        assert not bench, f"{name} imports {sorted(bench)}"


def test_every_package_says_its_job_in_a_docstring():
    for package in PACKAGES:
        for init in (ROOT / package).rglob("__init__.py"):
            doc = ast.get_docstring(ast.parse(init.read_text()))
            assert doc and doc.strip(), f"{init.relative_to(ROOT)} has no docstring"
        for folder in (ROOT / package).rglob("*"):
            if folder.is_dir() and any(folder.glob("*.py")):
                assert (folder / "__init__.py").exists(), f"{folder.relative_to(ROOT)} is no package"


def test_no_top_level_cli_module_and_no_research_code_installed():
    assert importlib.util.find_spec("cli") is None, "a top-level cli module is importable"
    names = [n for package in PACKAGES for n, _ in modules(package)]
    research = [n for n in names if any(w in n.split(".")[-1] for w in
                                        ("experiment", "ship_checkpoint", "step_time", "memory_e3d",
                                         "leaderboard_run", "agent_cost", "agent_thresholds"))]
    assert not research, research


def test_module_names_do_not_repeat_across_the_packages():
    seen: dict[str, str] = {}
    for package in PACKAGES:
        for name, path in modules(package):
            base = path.stem
            # the CLI's modules are named after their commands; every model package has a train
            if area(name) == "cli" or base in ("__init__", "__main__", "train"):
                continue
            assert base not in seen, f"{name} and {seen[base]} share the name {base}.py"
            seen[base] = name
