"""The pure cores import no Zenoh, start no threads and read no clock (docs/architecture.md, "Layers").

Two checks per core:

(a) Zenoh, at run time, in a fresh interpreter: importing the core leaves `zenoh` out of `sys.modules`,
    and no project module that uses threads is loaded either (`threading` itself cannot be checked this
    way: the standard library imports it almost always). The first import chain that reaches zenoh is
    reported. An `import zenoh` inside a function of a module the core reaches does not run at import
    time, so those are added from the static walk of (b).
(b) Threads and clocks, statically: the core's module and every project module it imports transitively
    (within interfaces, runtime, services and sim_bridge, parent packages included, imports at any depth,
    `if TYPE_CHECKING:` blocks left out since they never run) contain no `threading` / `_thread` /
    `queue` / `concurrent.futures` import and no clock read (`time.time`, `time.monotonic`,
    `time.perf_counter`, their `_ns` forms, `time.sleep`, `time.clock_gettime(_ns)`, `datetime.now` /
    `utcnow` / `today`, `date.today`), by attribute or by a name imported from `time` / `datetime`.
    (The scan also knows `import zenoh`; (a) is the check for it.)

The in-process harness tt.inprocess is held to (a) and (b) too, except that it may call `time.perf_counter`
itself for its timing statistics (the modules it imports may not).
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests import import_graph
from tests.import_graph import ROOT, Analysis, analyze, is_type_checking

CORES = ("services.planner.core", "services.vision.core", "services.wam_driver.core", "sim_bridge.world",
         "runtime.lockstep", "tt.inprocess")
ALLOWED_IN_CORE = {"tt.inprocess": frozenset({"time.perf_counter"})}
FOLLOWED = ("interfaces", "runtime", "services", "sim_bridge")  # the transitive walk stays in these

THREAD_MODULES = ("threading", "_thread", "queue", "concurrent.futures")
ZENOH_MODULES = ("zenoh",)
CLOCK_READS = frozenset({
    "time.time", "time.time_ns", "time.monotonic", "time.monotonic_ns", "time.perf_counter",
    "time.perf_counter_ns", "time.sleep", "time.clock_gettime", "time.clock_gettime_ns",
    "datetime.datetime.now", "datetime.datetime.utcnow", "datetime.datetime.today", "datetime.date.today",
})


# --- (b) the static scan ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Finding:
    lineno: int
    kind: str  # "zenoh", "threads" or "clock"
    what: str  # the module imported or the clock function used
    text: str  # the source line


def _within(name: str, modules: tuple[str, ...]) -> str | None:
    return next((m for m in modules if name == m or name.startswith(m + ".")), None)


def _forbidden_module(name: str) -> str | None:
    if _within(name, ZENOH_MODULES):
        return "zenoh"
    if _within(name, THREAD_MODULES):
        return "threads"
    return None


class _PurityScan(ast.NodeVisitor):
    """Findings in one module; `aliases` maps a local name to what it stands for ("time", "time.sleep")."""

    def __init__(self, tree: ast.Module, lines: list[str]) -> None:
        self.lines = lines
        self.findings: list[Finding] = []
        self.aliases: dict[str, str] = {}
        for node in ast.walk(tree):  # bindings first, so a use above the import (in a def) is seen too
            if isinstance(node, ast.Import):
                for a in node.names:
                    if a.asname:
                        self.aliases[a.asname] = a.name
                    else:
                        top = a.name.split(".")[0]
                        self.aliases[top] = top
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                for a in node.names:
                    self.aliases[a.asname or a.name] = f"{node.module}.{a.name}"

    def _add(self, node: ast.AST, kind: str, what: str) -> None:
        line = self.lines[node.lineno - 1].strip() if node.lineno <= len(self.lines) else ""
        self.findings.append(Finding(node.lineno, kind, what, line))

    def visit_If(self, node: ast.If) -> None:
        if is_type_checking(node.test):
            for child in node.orelse:
                self.visit(child)
        else:
            self.generic_visit(node)

    def visit_Import(self, node: ast.Import) -> None:
        for a in node.names:
            kind = _forbidden_module(a.name)
            if kind:
                self._add(node, kind, a.name)

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        if node.level or not node.module:
            return  # relative: a project module, scanned on its own
        for a in node.names:
            full = f"{node.module}.{a.name}"
            kind = _forbidden_module(node.module) or _forbidden_module(full)
            if kind:
                self._add(node, kind, node.module if _forbidden_module(node.module) else full)
            elif full in CLOCK_READS:
                self._add(node, "clock", full)

    def _qualname(self, node: ast.expr) -> str | None:
        attrs: list[str] = []
        while isinstance(node, ast.Attribute):
            attrs.append(node.attr)
            node = node.value
        if not isinstance(node, ast.Name) or node.id not in self.aliases:
            return None
        return ".".join([self.aliases[node.id], *reversed(attrs)])

    def visit_Attribute(self, node: ast.Attribute) -> None:
        name = self._qualname(node)
        if name in CLOCK_READS:
            self._add(node, "clock", name)
        else:
            self.generic_visit(node)

    def visit_Name(self, node: ast.Name) -> None:
        if self.aliases.get(node.id) in CLOCK_READS:
            self._add(node, "clock", self.aliases[node.id])


def scan_source(source: str, filename: str = "<string>") -> list[Finding]:
    tree = ast.parse(source, filename=filename)
    scan = _PurityScan(tree, source.splitlines())
    scan.visit(tree)
    return sorted(set(scan.findings), key=lambda f: (f.lineno, f.kind, f.what))


def _parents(module: str) -> list[str]:
    parts = module.split(".")
    return [".".join(parts[:i]) for i in range(1, len(parts) + 1)]


def closure(start: str, graph: Analysis, followed: tuple[str, ...] = FOLLOWED) -> dict[str, list[str]]:
    """`start` and every project module (in `followed`) it imports transitively, each with the import chain
    from `start`. Importing `a.b.c` runs `a` and `a.b` too, so parent packages are part of it."""
    chains: dict[str, list[str]] = {start: [start]}
    todo = [start]

    def reach(module: str, chain: list[str]) -> None:
        for name in _parents(module):
            if name.split(".")[0] in followed and name in graph.modules and name not in chains:
                chains[name] = [*chain, name]
                todo.append(name)

    reach(start, [start])
    while todo:
        module = todo.pop(0)
        for imp in graph.imports.get(module, []):
            if not imp.type_checking:
                reach(imp.module, chains[module])
    return chains


@dataclass(frozen=True)
class Breach:
    module: str
    path: str
    finding: Finding
    chain: list[str]

    def __str__(self) -> str:
        via = " -> ".join(self.chain)
        return (f"{self.path}:{self.finding.lineno}: {self.finding.kind} ({self.finding.what}): "
                f"{self.finding.text}    [{via}]")


def impurities(start: str, graph: Analysis, kinds: tuple[str, ...] = ("zenoh", "threads", "clock"),
               allowed_in_start: frozenset[str] = frozenset()) -> list[Breach]:
    breaches = []
    for module, chain in closure(start, graph).items():
        info = graph.modules[module]
        for finding in scan_source(info.path.read_text(encoding="utf-8"), str(info.path)):
            if finding.kind not in kinds or (module == start and finding.what in allowed_in_start):
                continue
            breaches.append(Breach(module, info.path.relative_to(graph.root).as_posix(), finding, chain))
    return breaches


@pytest.fixture(scope="module")
def graph() -> Analysis:
    return analyze(ROOT)


@pytest.mark.parametrize("core", CORES)
def test_core_uses_no_threads_and_reads_no_clock(core, graph):
    assert core in graph.modules, f"{core} is not a module of the project any more"
    breaches = impurities(core, graph, kinds=("threads", "clock"),
                          allowed_in_start=ALLOWED_IN_CORE.get(core, frozenset()))
    assert not breaches, (f"{core} is not pure; file:line: what  [import chain from {core}]\n"
                          + "\n".join(str(b) for b in breaches))


# --- (a) in a fresh interpreter ----------------------------------------------------------------------------

PROBE = r"""
import importlib, json, os, sys, traceback

root, target = sys.argv[1], sys.argv[2]
chains = []


class ZenohSpy:
    # Records where the first import of zenoh comes from; finds nothing itself.
    def find_spec(self, name, path=None, target=None):
        if (name == "zenoh" or name.startswith("zenoh.")) and not chains:
            here = [f for f in traceback.extract_stack()
                    if f.filename.startswith(root + os.sep) and os.sep + ".venv" + os.sep not in f.filename]
            chains.append([f"{os.path.relpath(f.filename, root)}:{f.lineno}: {f.line}" for f in here])
        return None


sys.meta_path.insert(0, ZenohSpy())
importlib.import_module(target)
print(json.dumps({
    "zenoh": sorted(m for m in sys.modules if m == "zenoh" or m.startswith("zenoh.")),
    "chain": chains[0] if chains else [],
    "modules": sorted(sys.modules),
}))
"""


def probe(module: str, root: Path = ROOT) -> dict:
    """Import `module` in a fresh interpreter (cwd `root`): what ended up in sys.modules, how zenoh got in."""
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    run = subprocess.run([sys.executable, "-c", PROBE, str(root), module], cwd=root, env=env,
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, f"importing {module} failed:\n{run.stderr}"
    return json.loads(run.stdout.strip().splitlines()[-1])


def thread_users(graph: Analysis) -> dict[str, str]:
    """Project modules that use threads (import threading, queue, ...), each with where it does."""
    users = {}
    for name, info in graph.modules.items():
        rel = info.path.relative_to(graph.root).as_posix()
        threads = [f for f in scan_source(info.path.read_text(encoding="utf-8"), rel) if f.kind == "threads"]
        if threads:
            users[name] = f"{rel}:{threads[0].lineno}: {threads[0].text}"
    return users


def runtime_impurities(module: str, graph: Analysis, root: Path = ROOT) -> list[str]:
    seen = probe(module, root)
    problems = []
    if seen["zenoh"]:
        chain = "\n".join(f"    {step}" for step in seen["chain"]) or "    (not from a project file)"
        problems.append(f"importing {module} loads {', '.join(seen['zenoh'])}; first through:\n{chain}")
    users = thread_users(graph)
    for loaded in sorted(set(seen["modules"]) & set(users)):
        problems.append(f"importing {module} loads {loaded}, which uses threads ({users[loaded]})")
    return problems


def lazy_zenoh_imports(core: str, graph: Analysis) -> list[str]:
    """Imports of zenoh inside functions of the modules `core` reaches: they do not run at import time."""
    found = []
    for module, chain in closure(core, graph).items():
        rel = graph.modules[module].path.relative_to(graph.root).as_posix()
        for imp in graph.imports.get(module, []):
            if imp.function_level and not imp.type_checking and _within(imp.module, ZENOH_MODULES):
                found.append(f"{rel}:{imp.lineno}: {imp.statement} (in a function, runs when called)"
                             f"    [{' -> '.join(chain)}]")
    return found


@pytest.mark.parametrize("core", CORES)
def test_core_does_not_load_zenoh_or_thread_users(core, graph):
    assert core in graph.modules, f"{core} is not a module of the project any more"
    problems = runtime_impurities(core, graph)
    # an `import zenoh` inside a function does not run at import time: the static scan catches it
    problems += lazy_zenoh_imports(core, graph)
    assert not problems, "\n".join(problems)


# --- self-checks: the checks find what is planted ----------------------------------------------------------


def test_the_static_scan_finds_planted_threads_zenoh_and_clocks():
    source = textwrap.dedent("""\
        import time
        import time as t
        import datetime
        import concurrent.futures
        from concurrent import futures
        from datetime import datetime as DT, timedelta
        from queue import Queue
        from time import perf_counter_ns as pc, strftime
        from typing import TYPE_CHECKING

        if TYPE_CHECKING:
            import threading
        else:
            import zenoh


        def run(clock=time.monotonic):
            import threading
            stamp = time.strftime("%H:%M") + str(timedelta(seconds=1))
            t.sleep(0.1)
            pc()
            return datetime.datetime.now(), DT.now(), datetime.date.today(), time.time_ns(), stamp
        """)
    found = [(f.lineno, f.kind, f.what) for f in scan_source(source)]
    assert found == [
        (4, "threads", "concurrent.futures"),
        (5, "threads", "concurrent.futures"),
        (7, "threads", "queue"),
        (8, "clock", "time.perf_counter_ns"),
        (14, "zenoh", "zenoh"),
        (17, "clock", "time.monotonic"),
        (18, "threads", "threading"),
        (20, "clock", "time.sleep"),
        (21, "clock", "time.perf_counter_ns"),
        (22, "clock", "datetime.date.today"),
        (22, "clock", "datetime.datetime.now"),
        (22, "clock", "time.time_ns"),
    ]
    assert len([f for f in scan_source(source) if f.lineno == 22]) == 3  # datetime.datetime.now and DT.now: one finding


def _write(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text))


def test_the_transitive_walk_finds_a_planted_breach_deep_down(tmp_path):
    _write(tmp_path, {
        "interfaces/__init__.py": "",
        "interfaces/messages.py": "import time\n\nSTAMP = time.strftime\n\n\ndef later():\n    import zenoh.handlers\n",
        "runtime/__init__.py": "",
        "runtime/lockstep.py": "from interfaces import messages\n",
        "services/__init__.py": "",
        "services/planner/__init__.py": "from services.planner import helper\n",
        "services/planner/core.py": """\
            from typing import TYPE_CHECKING

            from runtime.lockstep import messages
            if TYPE_CHECKING:
                from services.planner import node
            """,
        "services/planner/helper.py": """\
            def later():
                from ..arm_model import go
                return go
            """,
        "services/arm_model.py": "import time\n\n\ndef go():\n    time.sleep(1)\n",
        "services/planner/node.py": "import threading\n",
        "tt/__init__.py": "",
        "tt/inprocess.py": """\
            import time

            import tt.bench
            from services.planner.core import messages

            started = time.perf_counter()
            """,
        "tt/bench.py": "import threading\n",
    })
    graph = analyze(tmp_path)
    chains = closure("services.planner.core", graph)
    assert set(chains) == {"services.planner.core", "services", "services.planner", "services.planner.helper",
                           "services.arm_model", "runtime", "runtime.lockstep", "interfaces",
                           "interfaces.messages"}  # not node (TYPE_CHECKING only), not tt
    assert chains["services.arm_model"] == ["services.planner.core", "services.planner",
                                            "services.planner.helper", "services.arm_model"]
    breaches = impurities("services.planner.core", graph, kinds=("threads", "clock"))
    assert [(b.path, b.finding.lineno, b.finding.what) for b in breaches] == [
        ("services/arm_model.py", 5, "time.sleep")]
    assert [b.finding.lineno for b in impurities("services.planner.core", graph, kinds=("zenoh",))] == [7]
    lazy = lazy_zenoh_imports("services.planner.core", graph)
    assert len(lazy) == 1 and lazy[0].startswith("interfaces/messages.py:7: import zenoh.handlers (in a function")
    assert "services.planner.helper -> services.arm_model" in str(breaches[0])
    harness = impurities("tt.inprocess", graph, kinds=("threads", "clock"),
                         allowed_in_start=frozenset({"time.perf_counter"}))
    assert [(b.path, b.finding.what) for b in harness] == [("services/arm_model.py", "time.sleep")]
    unexcused = impurities("tt.inprocess", graph, kinds=("threads", "clock"))
    assert [b.finding.what for b in unexcused] == ["time.perf_counter", "time.sleep"]


def test_the_probe_finds_a_planted_zenoh_import_and_thread_user(tmp_path):
    pytest.importorskip("zenoh")
    _write(tmp_path, {
        "purity_probe_pkg/__init__.py": "",
        "purity_probe_pkg/core.py": "from purity_probe_pkg import helper\n",
        "purity_probe_pkg/helper.py": "import queue\n\nimport zenoh\n",
        "purity_probe_pkg/clean.py": "import json\n",
    })
    graph = analyze(tmp_path, packages=("purity_probe_pkg",))
    assert thread_users(graph) == {"purity_probe_pkg.helper": "purity_probe_pkg/helper.py:1: import queue"}
    problems = runtime_impurities("purity_probe_pkg.core", graph, root=tmp_path)
    assert len(problems) == 2, problems
    assert "loads zenoh" in problems[0]
    assert "purity_probe_pkg/core.py:1: from purity_probe_pkg import helper" in problems[0]
    assert "purity_probe_pkg/helper.py:3: import zenoh" in problems[0]
    assert "loads purity_probe_pkg.helper, which uses threads" in problems[1]
    assert runtime_impurities("purity_probe_pkg.clean", graph, root=tmp_path) == []


def test_the_checks_look_at_the_real_cores(graph):
    # the walk is not empty and the thread users exist, so a pass means something
    assert {"services.arm_model", "services.planner.fsm", "interfaces.messages"} <= set(
        closure("services.planner.core", graph))
    assert "runtime.lockstep" in closure("tt.inprocess", graph)
    assert not any(m.startswith("tt.") for m in closure("tt.inprocess", graph) if m != "tt.inprocess")
    assert {"runtime.service", "services.planner.node"} <= set(thread_users(graph))
    assert import_graph.unit_of("tt.inprocess") == "tt"
