"""The layering the packages keep: libraries do not import commands, the simulator and the
stereo pipeline do not import calibration file I/O, metrics do not import the service.

Read from the source with `ast` (every import, also those inside functions), so a lazy
import that breaks a layer is caught too, without importing anything.
"""

from __future__ import annotations

import ast
from functools import cache
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("edge", "drivers", "calibration")


def _module(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


@cache
def imports() -> dict[str, set[str]]:
    """module -> the project modules it imports anywhere in its source."""
    graph: dict[str, set[str]] = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            names: set[str] = set()
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
                if isinstance(node, ast.Import):
                    names.update(alias.name for alias in node.names)
                elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
                    names.add(node.module)
                    names.update(f"{node.module}.{alias.name}" for alias in node.names)
            graph[_module(path)] = {name for name in names if name.split(".")[0] in PACKAGES}
    return graph


def _importers(target: str, within: tuple[str, ...]) -> list[str]:
    """The modules under `within` that import `target` or a module below it."""
    return sorted(module for module, names in imports().items()
                  if module.startswith(within)
                  and any(name == target or name.startswith(target + ".") for name in names))


def test_only_the_cli_imports_commands() -> None:
    libraries = tuple(f"{package}." for package in PACKAGES)
    offenders = [module for module in _importers("edge.commands", libraries)
                 if not module.startswith("edge.commands")]
    assert offenders == []


def test_simulator_and_stereo_pipeline_hold_calibrations_without_file_io() -> None:
    # edge.stereo.sensor reads the file on purpose: it finds a pair's calibration
    pure = ("drivers.sim", "edge.stereo.depth", "edge.stereo.rectify", "edge.geometry")
    assert _importers("calibration.calfile", pure) == []
    assert "calibration.model" in imports()["drivers.sim.stereo_camera"]


def test_metrics_do_not_import_the_service() -> None:
    assert _importers("edge.service", ("edge.metrics",)) == []
