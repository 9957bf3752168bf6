"""Imports point one way: from the command line down to the shared vocabulary, never back up.

Each module belongs to one layer (lowest first); a module may import its own layer and the ones
below, never one above, and nothing imports ``cli``. Function-local imports count too: a lazy
import is still a dependency.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# (layer, module prefixes), lowest first: a prefix "pipeline.odometry" holds pipeline.odometry.*
LAYERS: list[tuple[str, tuple[str, ...]]] = [
    ("vocabulary", ("pipeline.types", "pipeline.errors", "pipeline.geometry", "pipeline.stages", "pipeline.chi_square",
                    "pipeline.motion_models", "pipeline.output_config")),
    ("sources", ("pipeline.sources", "pipeline.ros2")),
    ("odometry", ("pipeline.odometry", "pipeline.vision")),
    ("features", ("features", "pipeline.feature_stage")),
    ("backends", ("backends",)),
    ("outputs", ("pipeline.mapping", "pipeline.outputs", "pipeline.run_folder", "pipeline.g2o", "pipeline.report",
                 "pipeline.checkpoint", "pipeline.interrupts",
                 "pipeline.plots", "pipeline.plot_worker", "pipeline.evaluation", "pipeline.relations")),
    ("composition", ("pipeline.config", "pipeline.registry", "pipeline.runner", "pipeline.feature_survey",
                     "pipeline.simulation", "pipeline.batch")),
    ("cli", ("cli",)),
]
PACKAGES = ("pipeline", "features", "backends", "cli")


def layer_of(module: str) -> int:
    """The layer of a module: the one whose longest prefix matches it (the bare ``pipeline``
    package, which holds nothing, is vocabulary)."""
    if module == "pipeline":
        return 0
    best, best_length = -1, -1
    for index, (_, prefixes) in enumerate(LAYERS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best_length:
                best, best_length = index, len(prefix)
    if best < 0:
        raise AssertionError(f"{module} is in no layer: add it to LAYERS in tests/test_layers.py")
    return best


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(path: Path) -> list[tuple[int, str]]:
    """(line, module) of every import of our packages in the file, function-local ones included."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.append((node.lineno, node.module))
    return [(line, name) for line, name in found if name.split(".")[0] in PACKAGES]


def sources() -> list[Path]:
    files = [ROOT / "cli.py"]
    for package in ("pipeline", "features", "backends"):
        files += sorted((ROOT / package).rglob("*.py"))
    return files


def violations(modules: list[tuple[str, Path]]) -> list[str]:
    """Every import of a higher layer (or of ``cli``) by the given (module name, file) pairs."""
    found = []
    for here, path in modules:
        for line, imported in imports_of(path):
            if imported == "cli" or layer_of(imported) > layer_of(here):
                found.append(f"{path.name}:{line}: {here} ({LAYERS[layer_of(here)][0]}) imports "
                             f"{imported} ({LAYERS[layer_of(imported)][0]})")
    return found


def test_no_module_imports_a_higher_layer() -> None:
    assert violations([(module_name(path), path) for path in sources()]) == []


def test_the_check_catches_an_upward_import(tmp_path: Path) -> None:
    """A backend that imports the runner at the top and the CLI inside a function: both reported."""
    path = tmp_path / "upward_example.py"
    path.write_text("from pipeline.runner import run\n\n\ndef f():\n    import cli\n")
    found = violations([("backends.upward_example", path)])
    assert len(found) == 2, found
    assert "imports pipeline.runner (composition)" in found[0] and "imports cli" in found[1]
