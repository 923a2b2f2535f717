"""The house's structure: no import cycle among the project's modules, counting every import
(at module level and inside functions: a function-level import that closes a circle only moves
the cycle to run time), and no test importing ``tools/`` (tools are command lines over the
packages; what a test checks lives in a package)."""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("estimator", "gcs", "link")


def _module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def project_modules(root: Path = ROOT) -> dict[str, Path]:
    """Every module of the packages and of tools/ (scripts, named tools.<name>)."""
    out = {_module_name(p, root): p for pkg in PACKAGES for p in sorted((root / pkg).rglob("*.py"))}
    out.update({_module_name(p, root): p for p in sorted((root / "tools").glob("*.py"))})
    return out


def imports_of(path: Path, name: str, modules) -> list[tuple[str, int]]:
    """(module imported, line) for every import statement in the file, wherever it stands;
    ``from a import b`` names the module ``a.b`` when there is one, else ``a``."""
    is_package = path.name == "__init__.py"
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:   # relative: from the file's package
                pkg = name.split(".") if is_package else name.split(".")[:-1]
                pkg = pkg[:len(pkg) - (node.level - 1)]
                base = ".".join(pkg + ([base] if base else []))
            for a in node.names:
                sub = f"{base}.{a.name}"
                out.append((sub if sub in modules else base, node.lineno))
    return [(m, line) for m, line in out if m in modules]


def import_graph(root: Path = ROOT) -> dict[str, dict[str, int]]:
    modules = project_modules(root)
    graph: dict[str, dict[str, int]] = {}
    for name, path in modules.items():
        edges = graph.setdefault(name, {})
        for target, line in imports_of(path, name, modules):
            if target != name:
                edges.setdefault(target, line)
    return graph


def cycles(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    out: list[list[str]] = []
    counter = 0
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(graph[root]))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is None:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        x = stack.pop()
                        on_stack.discard(x)
                        comp.append(x)
                        if x == v:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))
            elif w not in index:
                index[w] = low[w] = counter
                counter += 1
                stack.append(w)
                on_stack.add(w)
                work.append((w, iter(graph.get(w, {}))))
            elif w in on_stack:
                low[v] = min(low[v], index[w])
    return out


def _describe(comp: list[str], graph, modules) -> str:
    ties = [f"{modules[a].relative_to(ROOT)}:{line} imports {b}"
            for a in comp for b, line in sorted(graph[a].items()) if b in comp]
    return " <-> ".join(comp) + "\n    " + "\n    ".join(ties)


def test_no_import_cycle_among_the_project_modules():
    graph, modules = import_graph(), project_modules()
    found = cycles(graph)
    assert not found, "import cycles (module- or function-level imports):\n" + "\n".join(
        _describe(c, graph, modules) for c in found)


def test_the_cycle_finder_sees_function_level_and_relative_imports(tmp_path):
    pkg = tmp_path / "gcs"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from gcs import b\n")
    (pkg / "b.py").write_text("def f():\n    from .c import g\n")
    (pkg / "c.py").write_text("def g():\n    import gcs.a\n")
    (pkg / "d.py").write_text("import gcs.a\n")
    assert cycles(import_graph(tmp_path)) == [["gcs.a", "gcs.b", "gcs.c"]]


def test_no_test_imports_tools():
    tools = {p.stem for p in (ROOT / "tools").glob("*.py")}
    bad = []
    for path in sorted((ROOT / "tests").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else [])
            bad += [f"{path.relative_to(ROOT)}:{node.lineno} imports {n}" for n in names
                    if n == "tools" or n.startswith("tools.") or n.split(".")[0] in tools]
    assert not bad, "tests import tools/ (move what they check into a package):\n" + "\n".join(bad)
