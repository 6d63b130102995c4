"""The project's package-to-package import graph, and the imports that run up a floor.

    python tests/import_graph.py [--root DIR]

prints the graph (edges with counts, e.g. ``tt -> services.planner (4)``) and every upward import, and
exits 1 if there is one (2 if a file does not parse). tests/unit/test_layers.py runs the same analysis.

The floors (docs/architecture.md, "Layers"), bottom to top:

    interfaces  <-  runtime  <-  sim_bridge, services  <-  tt

- ``interfaces`` imports only ``interfaces``; ``runtime`` only ``interfaces`` and ``runtime``;
- ``sim_bridge`` imports ``interfaces``, ``runtime`` and ``sim_bridge``, never ``services``;
- ``services`` imports ``interfaces``, ``runtime`` and ``services``, never ``sim_bridge``; inside it each
  service package (``services.planner``, ``services.vision``, ``services.wam_driver``, and any other
  ``services.<name>`` that is not shared) imports only itself and the shared module ``services.arm_model``
  (and the empty ``services`` package), never another service package; the shared module and
  ``services/__init__.py`` import no service package;
- ``tt`` imports anything.

Every import counts, at any depth: module level, inside functions and classes, under ``try`` and under
``if TYPE_CHECKING:``; ``import x.y`` and ``from x.y import z`` (``z`` is taken as the module ``x.y.z``
when that is a project module), relative imports resolved against the importing module. Imports of the
standard library and of third-party packages are not part of the graph. Imports made from strings at run
time (``importlib.import_module(name)``) cannot be seen.

Standard library only, so that it runs with any Python 3.11.
"""

from __future__ import annotations

import argparse
import ast
import sys
from collections import Counter
from collections.abc import Collection, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("interfaces", "runtime", "sim_bridge", "services", "tt")
SHARED_SERVICE_MODULES = ("services.arm_model",)

# What each top-level package may import from the project (tt: anything).
ALLOWED = {
    "interfaces": ("interfaces",),
    "runtime": ("interfaces", "runtime"),
    "sim_bridge": ("interfaces", "runtime", "sim_bridge"),
    "services": ("interfaces", "runtime", "services"),
}
ORDER = ("interfaces", "runtime", "sim_bridge", "services", "tt")  # for sorting the printed graph


@dataclass(frozen=True)
class ModuleInfo:
    """A project module: its dotted name, its file, and whether it is a package's __init__.py."""

    name: str
    path: Path
    is_package: bool


@dataclass(frozen=True)
class Import:
    """One module imported by one statement (a statement importing several modules gives several)."""

    module: str  # absolute dotted name (unresolvable relative imports keep their leading dots)
    lineno: int
    statement: str  # the statement's source text, on one line
    function_level: bool = False  # inside a def (runs only when the function is called)
    type_checking: bool = False  # under `if TYPE_CHECKING:` (never runs)

    @property
    def where(self) -> str:
        notes = [n for n, on in (("in a function", self.function_level),
                                 ("under TYPE_CHECKING", self.type_checking)) if on]
        return f" [{', '.join(notes)}]" if notes else ""


@dataclass(frozen=True)
class Violation:
    """An import that runs up a floor (or a file that cannot be analysed)."""

    path: str  # relative to the root, with '/'
    lineno: int
    importer: str
    imported: str
    reason: str
    statement: str = ""

    def __str__(self) -> str:
        stmt = f" ({self.statement})" if self.statement else ""
        return f"{self.path}:{self.lineno}: {self.importer} imports {self.imported}{stmt}: {self.reason}"


@dataclass
class Analysis:
    root: Path
    modules: dict[str, ModuleInfo]
    imports: dict[str, list[Import]]  # importer -> every import it makes (project or not)
    violations: list[Violation]
    edges: Counter[tuple[str, str]] = field(default_factory=Counter)  # (unit, unit) -> imports, self-edges too

    @property
    def ok(self) -> bool:
        return not self.violations


# --- modules and imports ---------------------------------------------------------------------------------


def collect_modules(root: Path = ROOT, packages: Iterable[str] = PACKAGES) -> dict[str, ModuleInfo]:
    """Every .py file under each package directory of `root`, by dotted module name."""
    modules: dict[str, ModuleInfo] = {}
    for package in packages:
        base = root / package
        if not base.is_dir():
            continue
        for path in sorted(base.rglob("*.py")):
            parts = path.relative_to(root).with_suffix("").parts
            if not all(p.isidentifier() for p in parts):
                continue  # not importable (e.g. a data or scratch file with a dash in its name)
            is_package = parts[-1] == "__init__"
            name = ".".join(parts[:-1] if is_package else parts)
            modules[name] = ModuleInfo(name, path, is_package)
    return modules


def is_type_checking(test: ast.expr) -> bool:
    """`TYPE_CHECKING` or `typing.TYPE_CHECKING` (or any `<x>.TYPE_CHECKING`)."""
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def resolve_relative(module: str | None, level: int, importer: str, is_package: bool) -> str:
    """The absolute name of `from <level dots><module> import ...` written in `importer`."""
    if level == 0:
        return module or ""
    package = importer if is_package else importer.rpartition(".")[0]
    parts = package.split(".") if package else []
    if level - 1 > len(parts) - 1:  # beyond the top-level package: Python refuses it too
        return "." * level + (module or "")
    base = parts[: len(parts) - (level - 1)]
    return ".".join(base + ([module] if module else []))


class _ImportCollector(ast.NodeVisitor):
    def __init__(self, importer: str, is_package: bool, known: Collection[str], lines: list[str]) -> None:
        self.importer = importer
        self.is_package = is_package
        self.known = known
        self.lines = lines
        self.functions = 0
        self.type_checking = 0
        self.found: list[Import] = []

    def _add(self, node: ast.stmt, module: str) -> None:
        text = " ".join(line.strip() for line in self.lines[node.lineno - 1: node.end_lineno or node.lineno])
        self.found.append(Import(module, node.lineno, text, self.functions > 0, self.type_checking > 0))

    def visit_FunctionDef(self, node: ast.FunctionDef | ast.AsyncFunctionDef) -> None:
        self.functions += 1
        self.generic_visit(node)
        self.functions -= 1

    visit_AsyncFunctionDef = visit_FunctionDef

    def visit_If(self, node: ast.If) -> None:
        if not is_type_checking(node.test):
            self.generic_visit(node)
            return
        self.type_checking += 1
        for child in node.body:
            self.visit(child)
        self.type_checking -= 1
        for child in node.orelse:  # the else branch of `if TYPE_CHECKING:` is what runs
            self.visit(child)

    def visit_Import(self, node: ast.Import) -> None:
        for alias in node.names:
            self._add(node, alias.name)

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        base = resolve_relative(node.module, node.level, self.importer, self.is_package)
        targets: list[str] = []
        for alias in node.names:
            candidate = f"{base}.{alias.name}" if base else alias.name
            target = candidate if alias.name != "*" and candidate in self.known else base
            if target not in targets:
                targets.append(target)
        for target in targets:
            self._add(node, target)


def imports_in(source: str, importer: str, *, is_package: bool = False, known: Collection[str] = (),
               filename: str = "<string>") -> list[Import]:
    """Every import in `source`, the text of module `importer` (`known`: the project's module names)."""
    tree = ast.parse(source, filename=filename)
    collector = _ImportCollector(importer, is_package, known, source.splitlines())
    collector.visit(tree)
    return collector.found


# --- floors -----------------------------------------------------------------------------------------------


def unit_of(module: str) -> str | None:
    """The node of the graph a module belongs to: its top package, or `services.<name>`; None if external."""
    parts = module.split(".")
    if parts[0] not in PACKAGES:
        return None
    if parts[0] == "services" and len(parts) > 1:
        return f"services.{parts[1]}"
    return parts[0]


def upward_reason(importer: str, imported: str) -> str | None:
    """Why `importer` may not import `imported`, or None if it may."""
    if imported.startswith("."):
        return "relative import beyond the top-level package"
    src, dst = importer.split(".")[0], imported.split(".")[0]
    if dst not in PACKAGES or src not in ALLOWED:  # external module, or tt (imports anything)
        return None
    if dst not in ALLOWED[src]:
        return f"{src} may import only {', '.join(ALLOWED[src])}"
    if src == dst == "services":
        src_unit, dst_unit = unit_of(importer), unit_of(imported)
        if dst_unit == "services" or dst_unit in SHARED_SERVICE_MODULES or dst_unit == src_unit:
            return None
        shared = ", ".join(SHARED_SERVICE_MODULES)
        if src_unit == "services" or src_unit in SHARED_SERVICE_MODULES:
            return f"the shared {src_unit} may not import a service package"
        return f"service package {src_unit} may import only itself and {shared}, not another service package"
    return None


def violations_in(source: str, importer: str, *, is_package: bool = False, known: Collection[str] = (),
                  path: str = "<string>") -> list[Violation]:
    """The upward imports in one module's source text (used by the self-checks, and by `analyze`)."""
    found = []
    for imp in imports_in(source, importer, is_package=is_package, known=known, filename=path):
        reason = upward_reason(importer, imp.module)
        if reason is not None:
            found.append(Violation(path, imp.lineno, importer, imp.module, reason + imp.where, imp.statement))
    return found


def analyze(root: Path = ROOT, packages: Iterable[str] = PACKAGES) -> Analysis:
    """Parse every module of the packages under `root`: the graph and the upward imports."""
    root = Path(root)
    modules = collect_modules(root, packages)
    analysis = Analysis(root, modules, {}, [])
    for name, info in modules.items():
        rel = info.path.relative_to(root).as_posix()
        try:
            source = info.path.read_text(encoding="utf-8")
            found = imports_in(source, name, is_package=info.is_package, known=modules, filename=rel)
        except (SyntaxError, UnicodeDecodeError) as exc:
            line = getattr(exc, "lineno", None) or 0
            analysis.violations.append(Violation(rel, line, name, "-", f"cannot be parsed: {exc}"))
            continue
        analysis.imports[name] = found
        for imp in found:
            dst = unit_of(imp.module)
            if dst is not None:
                analysis.edges[(unit_of(name) or name, dst)] += 1
            reason = upward_reason(name, imp.module)
            if reason is not None:
                analysis.violations.append(
                    Violation(rel, imp.lineno, name, imp.module, reason + imp.where, imp.statement))
    analysis.violations.sort(key=lambda v: (v.path, v.lineno, v.imported))
    return analysis


# --- the script -------------------------------------------------------------------------------------------


def _sort_key(unit: str) -> tuple[int, str]:
    top = unit.split(".")[0]
    return (ORDER.index(top) if top in ORDER else len(ORDER), unit)


def format_graph(analysis: Analysis) -> Iterator[str]:
    cross = {edge: n for edge, n in analysis.edges.items() if edge[0] != edge[1]}
    internal = {edge[0]: n for edge, n in analysis.edges.items() if edge[0] == edge[1]}
    n_imports = sum(analysis.edges.values())
    yield (f"Project import graph of {analysis.root}: {len(analysis.modules)} modules, "
           f"{n_imports} project imports ({sum(cross.values())} between packages)")
    for (src, dst), n in sorted(cross.items(), key=lambda e: (_sort_key(e[0][0]), _sort_key(e[0][1]))):
        yield f"  {src} -> {dst} ({n})"
    if internal:
        yield "Imports within a package: " + ", ".join(
            f"{unit} ({n})" for unit, n in sorted(internal.items(), key=lambda e: _sort_key(e[0])))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=ROOT, help="the repository (default: this one)")
    args = parser.parse_args(argv)
    analysis = analyze(args.root)
    for line in format_graph(analysis):
        print(line)
    if analysis.ok:
        print("Upward imports: none")
        return 0
    print(f"Upward imports: {len(analysis.violations)}")
    for violation in analysis.violations:
        print(f"  {violation}")
    return 2 if any(v.reason.startswith("cannot be parsed") for v in analysis.violations) else 1


if __name__ == "__main__":
    sys.exit(main())
