"""Check that scr_ft's imports flow one way: down the layer order below, with no cycle.

    python scripts/check_imports.py        # prints every violation; exit 1 if there is any

Every module is parsed with `ast` (nothing is imported), and every import counts: top-level and
inside functions, absolute and relative. Importing `scr_ft.a.b` also runs `scr_ft/a/__init__.py`,
so it counts as an import of `scr_ft.a` too (except from inside `scr_ft.a`, already loaded).

Each module belongs to the unit of the most specific entry of `LAYERS` that matches it (an exact
module name, then a glob such as `scr_ft.*.cli`, then the longest package prefix; the top-level
package's own name matches only itself, so a new module must be given a layer). The rules:
- no upward import: a unit imports only units of its own layer or below;
- no cycle between units (peers of one layer may import each other, but not both ways round);
- every module is in a layer, and every named entry still names a module.
`ALLOWED` lists the exceptions, each with its reason.
"""

from __future__ import annotations

import ast
import fnmatch
import sys
from dataclasses import dataclass
from pathlib import Path

# Bottom to top. The last layer, commands, is the only one that composes stages (scr_ft/commands/):
# every library package below it imports downward only. The package root `scr_ft` sits there too:
# it is the package's face (`scr_ft.SCREncoder`, imported on first use, PEP 562), and no module of
# the package imports it (they run inside it already). `scr_ft.cli` is the entry point of `scr-ft`
# and `python -m scr_ft.cli`.
LAYERS: list[tuple[str, list[str]]] = [
    ("foundation", ["scr_ft.fs", "scr_ft.licenses", "scr_ft.errors", "scr_ft.types",
                    "scr_ft.lock", "scr_ft.checksums", "scr_ft.killpoints", "scr_ft.settings", "scr_ft.config.parse",
                    "scr_ft.config.typed", "scr_ft.plots"]),
    ("formats", ["scr_ft.media", "scr_ft.manifest", "scr_ft.models", "scr_ft.demo_format"]),
    ("data", ["scr_ft.sources", "scr_ft.sampling", "scr_ft.config", "scr_ft.sample_data"]),
    ("executors", ["scr_ft.executors"]),
    ("pipeline", ["scr_ft.pipeline", "scr_ft.inspect"]),
    ("train", ["scr_ft.train"]),
    ("encoder", ["scr_ft.encoder"]),
    ("export", ["scr_ft.export"]),
    ("policy", ["scr_ft.policy"]),  # the encoder as a module for policy learners (robomimic, diffusion_policy)
    ("probe envs", ["scr_ft.probe.envs"]),  # simulators, scripted experts, demos: no encoder, no BC
    ("probe", ["scr_ft.probe"]),
    ("commands", ["scr_ft.commands", "scr_ft.cli", "scr_ft"]),
]

# Imports the order allows anyway, each with its reason: (importer, imported) -> why. Empty: the
# layers hold without exceptions; an entry here is a debt to pay, not a design.
ALLOWED: dict[tuple[str, str], str] = {}

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Edge:
    importer: str  # module name
    imported: str  # module or package name
    path: str  # file of the importer, relative to the checkout
    line: int


def module_name(path: Path, package_dir: Path) -> str:
    parts = list(path.relative_to(package_dir.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _resolve(node: ast.ImportFrom, importer: str, is_package: bool) -> str:
    if node.level == 0:
        return node.module or ""
    base = importer.split(".") if is_package else importer.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def import_edges(package_dir: Path) -> list[Edge]:
    """Every import of a module of this package by one of its modules, with ancestor packages."""
    package = package_dir.name
    files = sorted(package_dir.rglob("*.py"))
    modules = {module_name(f, package_dir) for f in files}
    edges: list[Edge] = []
    for f in files:
        importer = module_name(f, package_dir)
        rel = str(f.relative_to(package_dir.parent))
        targets: list[tuple[str, int]] = []
        for node in ast.walk(ast.parse(f.read_text(), filename=str(f))):
            if isinstance(node, ast.Import):
                targets += [(a.name, node.lineno) for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = _resolve(node, importer, f.name == "__init__.py")
                # `from pkg import name` imports the submodule pkg.name when there is one
                subs = [f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in modules]
                targets += [(t, node.lineno) for t in subs or [base]]
        for target, line in targets:
            if target != package and not target.startswith(package + "."):
                continue
            parts = target.split(".")
            for i in range(len(parts), 0, -1):  # the module and every package above it
                name = ".".join(parts[:i])
                if name == importer or importer.startswith(name + "."):
                    break  # the importer's own packages are loaded already
                edges.append(Edge(importer, name, rel, line))
    return edges


def unit_of(module: str, layers: list[tuple[str, list[str]]]) -> tuple[int, str]:
    """(layer index, matching entry) of a module: exact name, then glob, then longest prefix."""
    best: tuple[int, int, str] | None = None  # (rank, layer, entry); higher rank wins
    for index, (_, entries) in enumerate(layers):
        for entry in entries:
            if entry == module:
                rank = 10_000
            elif any(c in entry for c in "*?[") and fnmatch.fnmatchcase(module, entry):
                rank = 5_000
            elif "." in entry and module.startswith(entry + "."):  # the root package: only by name
                rank = len(entry)
            else:
                continue
            if best is None or rank > best[0]:
                best = (rank, index, entry)
    if best is None:
        raise ValueError(f"{module}: in no layer of LAYERS; add it to one")
    layer, entry = best[1], best[2]
    return layer, module if any(c in entry for c in "*?[") else entry  # each glob match is its own unit


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one unit (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def check(package_dir: Path = ROOT / "scr_ft", layers: list[tuple[str, list[str]]] = LAYERS,
          allowed: dict[tuple[str, str], str] = ALLOWED) -> list[str]:
    """Violations of the layer order, one line each (empty when the imports flow one way)."""
    problems: list[str] = []
    graph: dict[str, set[str]] = {}
    witness: dict[tuple[str, str], Edge] = {}
    for e in import_edges(package_dir):
        if (e.importer, e.imported) in allowed:
            continue
        (src_layer, src), (dst_layer, dst) = unit_of(e.importer, layers), unit_of(e.imported, layers)
        if dst_layer > src_layer:
            problems.append(f"upward: {e.path}:{e.line} {e.importer} ({layers[src_layer][0]}) imports "
                            f"{e.imported} ({layers[dst_layer][0]})")
        if src != dst:
            graph.setdefault(src, set()).add(dst)
            witness.setdefault((src, dst), e)
    modules = {module_name(f, package_dir) for f in package_dir.rglob("*.py")}
    for name, entries in layers:
        for entry in entries:  # a glob is a rule for modules to come; a name must name one
            if not any(c in entry for c in "*?[") and not any(m == entry or m.startswith(entry + ".") for m in modules):
                problems.append(f"stale: LAYERS entry {entry} ({name}) matches no module")
    for comp in _cycles(graph):
        members = set(comp)
        via = [witness[(a, b)] for a in comp for b in sorted(graph[a] & members)]
        problems.append(f"cycle: {' <-> '.join(comp)} (" +
                        "; ".join(f"{w.path}:{w.line} imports {w.imported}" for w in via) + ")")
    return problems


def main() -> int:
    problems = check()
    for p in problems:
        print(p)
    print(f"{len(problems)} import-layer violation(s)" if problems else "imports flow one way: no violation")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
