"""Imports only point down (docs/architecture.md, "Layers"): interfaces <- runtime <- sim_bridge, services <- tt.

The analysis is tests/import_graph.py (`python tests/import_graph.py` prints the graph); these tests run it
on the tree, and on planted upward imports so that they cannot pass by finding nothing.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from tests import import_graph
from tests import import_graph as ig
from tests.import_graph import ROOT, analyze, upward_reason, violations_in

SCRIPT = Path(import_graph.__file__)


@pytest.fixture(scope="module")
def analysis() -> import_graph.Analysis:
    return analyze(ROOT)


def test_no_import_runs_up_a_floor(analysis):
    assert analysis.ok, "imports that run up a floor:\n" + "\n".join(str(v) for v in analysis.violations)


def test_the_analysis_sees_the_whole_project(analysis):
    files = sorted(p for pkg in import_graph.PACKAGES for p in (ROOT / pkg).rglob("*.py"))
    assert {info.path for info in analysis.modules.values()} == set(files)
    assert set(analysis.imports) == set(analysis.modules), "every module was parsed"
    for name in ("interfaces.messages", "runtime.lockstep", "sim_bridge.world", "services.planner.core",
                 "services.vision.core", "services.wam_driver.core", "services.arm_model", "tt.inprocess"):
        assert name in analysis.modules
    for edge in (("runtime", "interfaces"), ("sim_bridge", "runtime"), ("services.planner", "services.arm_model"),
                 ("services.wam_driver", "interfaces"), ("tt", "services.planner"), ("tt", "sim_bridge")):
        assert analysis.edges[edge] > 0, f"expected an import {edge[0]} -> {edge[1]}"
    project = [i for imports in analysis.imports.values() for i in imports if import_graph.unit_of(i.module)]
    assert any(i.function_level for i in project), "function-level imports are collected"
    assert any(i.type_checking for i in project), "TYPE_CHECKING imports are collected"


def test_the_rules():
    allowed = [
        ("interfaces.keys", "interfaces.codec"),
        ("runtime.bus", "runtime.config"), ("runtime.lockstep", "interfaces.messages"),
        ("sim_bridge.node", "runtime.service"), ("sim_bridge.world", "sim_bridge.launcher"),
        ("services.planner.core", "services.arm_model"), ("services.planner.core", "services.planner.fsm"),
        ("services.vision.core", "interfaces.codec"), ("services.wam_driver.node", "runtime.deployment"),
        ("services.wam_driver.backends.sim", "services"), ("services.arm_model", "interfaces.trajectory"),
        ("tt.bench", "services.planner.core"), ("tt.up", "sim_bridge.world"), ("tt.cli", "tt.up"),
        ("interfaces.codec", "numpy"), ("runtime.bus", "zenoh"), ("services.vision.core", "cv2"),
    ]
    for importer, imported in allowed:
        assert upward_reason(importer, imported) is None, (importer, imported)
    upward = [
        ("interfaces.codec", "runtime.config"), ("interfaces", "tt"), ("interfaces.graph", "services.arm_model"),
        ("runtime.service", "sim_bridge.world"), ("runtime.lockstep", "services.planner"), ("runtime", "tt.up"),
        ("sim_bridge.world", "services.arm_model"), ("sim_bridge.node", "tt.inprocess"),
        ("services.planner.ik", "sim_bridge.world"), ("services.vision.node", "tt.recording"),
        ("services.vision.core", "services.planner.core"), ("services.planner.node", "services.wam_driver"),
        ("services.wam_driver.core", "services.planner.trajectory_planner"),
        ("services.arm_model", "services.planner.ik"), ("services", "services.vision"),
    ]
    for importer, imported in upward:
        assert upward_reason(importer, imported) is not None, (importer, imported)


def test_a_planted_upward_import_in_source_text_is_found():
    source = textwrap.dedent("""\
        from __future__ import annotations

        import numpy as np
        from interfaces.messages import CONTROL_PERIOD_NS

        import runtime.bus
        from runtime.config import load_config


        def later():
            import services.arm_model
            from tt.report import summarize
            return summarize
        """)
    found = violations_in(source, "interfaces.planted", path="interfaces/planted.py")
    assert [(v.lineno, v.imported) for v in found] == [
        (6, "runtime.bus"), (7, "runtime.config"), (11, "services.arm_model"), (12, "tt.report")]
    assert str(found[0]).startswith("interfaces/planted.py:6: interfaces.planted imports runtime.bus")
    assert "in a function" in found[3].reason


def _write(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text))


PLANTED_TREE = {
    "interfaces/__init__.py": "",
    "interfaces/messages.py": """\
        import math

        from interfaces import codec
        """,
    "interfaces/codec.py": """\
        from typing import TYPE_CHECKING

        if TYPE_CHECKING:
            from runtime.bus import BusConfig
        else:
            import msgpack
        """,
    "runtime/__init__.py": "",
    "runtime/bus.py": """\
        import zenoh

        from . import config
        from ..interfaces import messages
        """,
    "runtime/config.py": """\
        try:
            import tomllib
        except ImportError:
            from sim_bridge import world
        """,
    "sim_bridge/__init__.py": "",
    "sim_bridge/world.py": """\
        from interfaces.messages import math
        from runtime import bus
        from .launcher import Launcher


        class World:
            def arm(self):
                from services.arm_model import load_arm_model
                return load_arm_model
        """,
    "sim_bridge/launcher.py": "Launcher = object\n",
    "services/__init__.py": "",
    "services/arm_model.py": """\
        from interfaces import messages
        from services import planner
        """,
    "services/planner/__init__.py": "",
    "services/planner/core.py": """\
        from services.arm_model import load_arm_model
        from services.planner import fsm
        from . import fsm as fsm2
        from .. import arm_model
        from ..vision import core
        import services.wam_driver.core
        """,
    "services/planner/fsm.py": "import runtime.config\n",
    "services/vision/__init__.py": "",
    "services/vision/core.py": """\
        import tt
        from sim_bridge.world import World
        """,
    "services/wam_driver/__init__.py": "",
    "services/wam_driver/core.py": "from services import arm_model, vision\n",
    "tt/__init__.py": "",
    "tt/cli.py": """\
        import services.planner.core
        import services.vision.core
        from sim_bridge import world
        """,
}

PLANTED_VIOLATIONS = {  # (file, line, imported module)
    ("interfaces/codec.py", 4, "runtime.bus"),
    ("runtime/bus.py", 4, "..interfaces"),  # beyond the top-level package
    ("runtime/config.py", 4, "sim_bridge.world"),
    ("sim_bridge/world.py", 8, "services.arm_model"),
    ("services/arm_model.py", 2, "services.planner"),
    ("services/planner/core.py", 5, "services.vision.core"),
    ("services/planner/core.py", 6, "services.wam_driver.core"),
    ("services/vision/core.py", 1, "tt"),
    ("services/vision/core.py", 2, "sim_bridge.world"),
    ("services/wam_driver/core.py", 1, "services.vision"),
}


def test_planted_upward_imports_in_a_tree_are_found(tmp_path):
    _write(tmp_path, PLANTED_TREE)
    result = analyze(tmp_path)
    found = {(v.path, v.lineno, v.imported) for v in result.violations}
    assert found == PLANTED_VIOLATIONS, "\n".join(str(v) for v in result.violations)
    by_place = {(v.path, v.lineno): v for v in result.violations}
    assert "under TYPE_CHECKING" in by_place[("interfaces/codec.py", 4)].reason
    assert "in a function" in by_place[("sim_bridge/world.py", 8)].reason
    assert "not another service package" in by_place[("services/planner/core.py", 5)].reason
    assert result.edges[("tt", "services.planner")] == 1
    assert result.edges[("services.planner", "services.arm_model")] == 2  # absolute and relative
    assert result.edges[("runtime", "runtime")] == 1  # `from . import config` resolved


def test_the_script_prints_the_graph_and_fails_on_a_planted_upward_import(tmp_path):
    _write(tmp_path, PLANTED_TREE)
    run = subprocess.run([sys.executable, str(SCRIPT), "--root", str(tmp_path)],
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 1, run.stdout + run.stderr
    assert "  tt -> services.planner (1)" in run.stdout
    assert "services/planner/core.py:5: services.planner.core imports services.vision.core" in run.stdout
    assert "runtime/config.py:4: runtime.config imports sim_bridge.world" in run.stdout


def test_the_script_agrees_with_the_test_on_this_tree(analysis):
    run = subprocess.run([sys.executable, str(SCRIPT)], capture_output=True, text=True, timeout=60)
    assert run.returncode == (0 if analysis.ok else 1), run.stdout + run.stderr
    for violation in analysis.violations:
        assert str(violation) in run.stdout


def _import_cycles(imports: dict[str, list[ig.Import]], modules: set[str]) -> list[list[str]]:
    """Cycles among project modules, counting every import that can run (function-level ones too, since a
    lazy import that closes a circle is a circle all the same) and the parent packages an import runs."""
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for importer, found in imports.items():
        for imp in found:
            if imp.type_checking:
                continue
            parts = imp.module.split(".")
            for n in range(1, len(parts) + 1):  # importing a.b.c runs a/__init__ and a/b/__init__ first
                target = ".".join(parts[:n])
                if target in modules and target != importer and not importer.startswith(target + "."):
                    graph[importer].add(target)
    cycles, state = [], {}

    def visit(node: str, path: list[str]) -> None:
        state[node] = "open"
        for nxt in sorted(graph[node]):
            if state.get(nxt) == "open":
                cycles.append([*path[path.index(nxt):], nxt])
            elif nxt not in state:
                visit(nxt, [*path, nxt])
        state[node] = "done"

    for start in sorted(graph):
        if start not in state:
            visit(start, [start])
    return cycles


def test_no_import_cycles():
    analysis = ig.analyze()
    assert not _import_cycles(analysis.imports, set(analysis.modules))


def test_the_cycle_check_finds_a_lazy_circle():
    imports = {"p.config": [ig.Import("p.backends", 3, "from p.backends import names", function_level=True)],
               "p.backends": [ig.Import("p.config", 1, "from p.config import Config")],
               "p": []}
    assert _import_cycles(imports, {"p", "p.config", "p.backends"}) == [["p.backends", "p.config", "p.backends"]]
