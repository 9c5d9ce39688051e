"""The package layout (issue 15): nothing outside ``jaxguide`` and ``tests`` uses jaxguide's private names,
``jaxguide`` never imports ``sims`` or ``tuning`` at module level, no module-level import cycle inside
``jaxguide``, and no source module much over 600 lines."""

import ast
import json
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
MAX_LINES = 660  # "no source module over about 600 lines" (10% slack: goals.py 655, planning/_core.py 641)


def _py_sources(*folders):
    for folder in folders:
        yield from sorted((ROOT / folder).rglob("*.py"))


def _notebook_sources():
    for nb in sorted((ROOT / "notebooks").glob("*.ipynb")):
        cells = json.loads(nb.read_text())["cells"]
        code = "\n".join("".join(c["source"]) for c in cells if c["cell_type"] == "code")
        yield nb, "\n".join(line for line in code.splitlines() if not line.lstrip().startswith(("%", "!")))


def private_uses(tree: ast.AST) -> list[str]:
    """Uses of jaxguide's private names in a module: ``from jaxguide.x import _y``, a private module in a
    dotted path (``jaxguide.planning._core``), or ``alias._y`` on a name bound to a jaxguide module."""
    found, aliases = [], set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "jaxguide":
            if any(part.startswith("_") for part in node.module.split(".")):
                found.append(f"from {node.module} import ...")
            for a in node.names:
                if a.name.startswith("_"):
                    found.append(f"from {node.module} import {a.name}")
                else:
                    aliases.add(a.asname or a.name)  # a submodule or a public object: attribute use checked below
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "jaxguide":
                    if any(part.startswith("_") for part in a.name.split(".")):
                        found.append(f"import {a.name}")
                    aliases.add(a.asname or a.name.split(".")[0])
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__"):
            base = node.value
            while isinstance(base, ast.Attribute):
                base = base.value
            if isinstance(base, ast.Name) and base.id in aliases:
                found.append(f"{ast.unparse(node)}")
    return found


def test_private_name_detector_finds_what_it_should():
    src = ("from jaxguide.planning._core import build_grid\nfrom jaxguide.corridors import _common\n"
           "import jaxguide.corridors.bubble_bath as bb\nbb._core(1)\nfrom jaxguide import qp\nqp.solve(1)\n")
    assert private_uses(ast.parse(src)) == ["from jaxguide.planning._core import ...",
                                            "from jaxguide.corridors import _common", "bb._core"]


@pytest.mark.parametrize("folder", ["sims", "benchmarks", "tuning"])
def test_no_private_jaxguide_names_outside(folder):
    bad = {str(p.relative_to(ROOT)): u for p in _py_sources(folder) if (u := private_uses(ast.parse(p.read_text())))}
    assert not bad, bad


def test_no_private_jaxguide_names_in_notebooks():
    bad = {nb.name: u for nb, code in _notebook_sources() if (u := private_uses(ast.parse(code)))}
    assert not bad, bad


def _module_name(path: pathlib.Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _top_level_imports(tree: ast.Module, modules: set[str], here: str) -> set[str]:
    """jaxguide modules imported when ``here`` is imported (module-level statements, not inside functions)."""
    out = set()

    def target(name):
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name

    for node in tree.body:
        stmts = [node]
        if isinstance(node, ast.If | ast.Try):  # e.g. TYPE_CHECKING blocks are skipped below; try: import ...
            stmts = list(ast.walk(node))
        for st in stmts:
            if isinstance(st, ast.ImportFrom) and st.module and st.level == 0 and st.module.startswith("jaxguide"):
                for a in st.names:  # "from pkg import sub" imports pkg.sub when it is a module
                    full = f"{st.module}.{a.name}"
                    out.add(full if full in modules else target(st.module))
            elif isinstance(st, ast.Import):
                out |= {target(a.name) for a in st.names if a.name.startswith("jaxguide")}
    out.discard(here)
    out.discard("")
    return out


def test_no_import_cycle_in_jaxguide_and_no_sims_import():
    files = list(_py_sources("jaxguide"))
    modules = {_module_name(p) for p in files}
    graph, sims_users = {}, []
    for p in files:
        tree = ast.parse(p.read_text())
        name = _module_name(p)
        graph[name] = _top_level_imports(tree, modules, name)
        if name != "jaxguide.cli":
            for node in ast.walk(tree):
                mods = ([node.module] if isinstance(node, ast.ImportFrom) and node.module else
                        [a.name for a in node.names] if isinstance(node, ast.Import) else [])
                if any(m.split(".")[0] in ("sims", "tuning") for m in mods):
                    sims_users.append(name)
    assert not sims_users, f"jaxguide must not import sims or tuning (only jaxguide.cli, lazily): {sims_users}"
    # a package's __init__ importing its own submodules is the normal pattern, not a cycle
    for name in graph:
        graph[name] = {m for m in graph[name] if not (name.startswith(m + ".") and m != "jaxguide")}
    state, cycle = {}, []

    def visit(u, stack):
        state[u] = 1
        for v in sorted(graph.get(u, ())):
            if state.get(v) == 1 and not cycle:
                cycle.extend(stack[stack.index(v):] + [v])
            elif v not in state:
                visit(v, stack + [v])
        state[u] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert not cycle, " -> ".join(cycle)


def test_source_modules_are_small():
    big = {str(p.relative_to(ROOT)): n for p in _py_sources("jaxguide", "sims", "tuning")
           if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not big, big
