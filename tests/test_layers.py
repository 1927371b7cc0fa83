"""The one-way dependency graph of docs/architecture.md: every import of every module (function-level
imports included) points down the layers, and the pure core and the estimator import no I/O."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# layer -> the layers its modules may import (itself included); a module belongs to the longest prefix
MAY_IMPORT: dict[str, set[str]] = {
    "offboard.core": {"offboard.core"},
    "estimator": {"offboard.core", "estimator"},
    "sim_bridge": {"offboard.core", "sim_bridge"},
    "offboard.records": {"offboard.core", "offboard.records"},
    "offboard.app": {"offboard.core", "estimator", "offboard.records", "offboard.app"},
    "offboard.analysis": {"offboard.core", "estimator", "offboard.records", "offboard.app", "offboard.analysis"},
    "sim_bridge.harness": {"offboard.core", "estimator", "sim_bridge", "sim_bridge.harness"},
    "offboard.cli": set(),  # the composition root: anything
}
OURS = ("offboard", "estimator", "sim_bridge")
# what a pure layer must not import: sockets, event loops, threads, processes, the terminal
IO_MODULES = {"asyncio", "socket", "selectors", "subprocess", "threading", "multiprocessing", "concurrent", "signal",
              "uvloop", "serial", "termios", "tty"}
PURE = ("offboard.core", "estimator")


def layer_of(module: str) -> str | None:
    """The layer a module (or package) belongs to: the longest layer name that is a prefix of it."""
    best = None
    for layer in MAY_IMPORT:
        if (module == layer or module.startswith(layer + ".")) and (best is None or len(layer) > len(best)):
            best = layer
    return best


def imports_of(source: str, module: str, is_package: bool = False) -> list[tuple[int, str]]:
    """Every module an import statement in ``source`` names (relative imports resolved), with its line."""
    package = module if is_package else module.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1] + ([base] if base else []))
            if base.split(".")[0] in OURS:  # ``from pkg import name``: name may be a module of pkg
                found += [(node.lineno, f"{base}.{a.name}") for a in node.names]
            else:
                found.append((node.lineno, base))
    return found


def violations(source: str, module: str, is_package: bool = False) -> list[str]:
    """The imports of ``module`` that break the layers, as 'module:line imports target (why)'."""
    layer = layer_of(module)
    if layer is None:
        return [f"{module} is in no layer"]
    allowed = MAY_IMPORT[layer]
    out = []
    for line, target in imports_of(source, module, is_package):
        top = target.split(".")[0]
        if top in OURS:
            target_layer = layer_of(target)
            if target_layer is None:
                if target not in OURS:  # `from offboard import x` names the package itself
                    out.append(f"{module}:{line} imports {target} (in no layer)")
            elif allowed and target_layer not in allowed:
                out.append(f"{module}:{line} imports {target} (layer {target_layer}; {layer} may import "
                           f"{', '.join(sorted(allowed))})")
        elif layer in PURE and top in IO_MODULES:
            out.append(f"{module}:{line} imports {target} (I/O in the pure layer {layer})")
    return out


def _modules():
    for top in OURS:
        for path in sorted((ROOT / top).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
            yield ".".join(parts), path, rel.name == "__init__"


def test_every_import_points_down_the_layers():
    found = [v for module, path, pkg in _modules() if module != "offboard"
             for v in violations(path.read_text(), module, pkg)]
    assert imports_of((ROOT / "offboard" / "__init__.py").read_text(), "offboard", True) == []
    assert not found, "imports that break docs/architecture.md's layers:\n" + "\n".join(found)


def test_every_module_is_in_a_layer():
    assert [m for m, _, _ in _modules() if m != "offboard" and layer_of(m) is None] == []


@pytest.mark.parametrize(("module", "source", "why"), [
    ("offboard.core.control", "from sim_bridge.plant import X4Plant\n", "layer sim_bridge"),
    ("offboard.core.features", "def f():\n    from offboard.app import link\n", "layer offboard.app"),
    ("estimator.ekf", "import asyncio\n", "I/O in the pure layer"),
    ("sim_bridge.vehicle", "from estimator.ekf import ErrorStateEkf\n", "layer estimator"),
    ("sim_bridge.vehicle", "from sim_bridge.harness import inprocess\n", "layer sim_bridge.harness"),
    ("offboard.app.link", "from ..cli import main\n", "layer offboard.cli"),
    ("offboard.records.writer", "from offboard import app\n", "layer offboard.app"),
])
def test_the_check_finds_a_broken_import(module, source, why):
    found = violations(source, module)
    assert len(found) == 1 and why in found[0], found


def test_the_check_lets_the_composition_root_and_allowed_imports_pass():
    root = "from sim_bridge.harness import inprocess\nfrom offboard.app import app\n"
    assert violations(root, "offboard.cli.main") == []
    assert violations("from offboard.core.config import Fields\nimport socket\n", "sim_bridge.mavlink_sim") == []
    assert violations("from . import geometry\n", "offboard.core", is_package=True) == []


def test_flying_a_real_vehicle_loads_nothing_of_the_simulator():
    """What `offboard run` builds before it flies (settings, extractor, controller, estimator, the app) imports no
    sim_bridge module: the composition root starts the simulator only for `offboard fly` and `offboard sim`."""
    code = (
        "import sys\n"
        "from pathlib import Path\n"
        "import offboard.cli.fly as fly, offboard.app.app\n"
        "from offboard.core.scenario import load_scenario\n"
        "sc = load_scenario('paper_ideal_pixels')\n"
        "settings = fly.app_settings(sc, 'udpin:127.0.0.1:14540', 'rates', 'wall', None, Path('runs'))\n"
        "fly._extractor(sc); fly._controller(sc, settings); fly.make_estimator('ekf', sc)\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] == 'sim_bridge'))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
