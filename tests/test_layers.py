"""Layers that only point down (issue 20): the import graph of ``safemm``, read from the
source with :mod:`ast`, every import counted (module level, inside functions, under
``if``/``try``).

- Nothing outside ``safemm/campaign/`` imports ``safemm.campaign``: campaigns sit on the
  core (scenarios, the loop, plants, logging), never under it. The one exception is the
  ``safemm`` command (:mod:`safemm.cli`), the top of the stack, which hands
  ``safemm campaign ...`` to :mod:`safemm.campaign.cli`.
- The graph has no cycle, function-level imports included: a function-level import may
  defer a cost (MuJoCo, Ray), not hide a circle.

Importing ``a.b.c`` runs the package ``a.b`` first, so an edge to ``a.b.c`` also counts as
an edge to ``a.b`` (unless the importer lives inside ``a.b``, whose ``__init__`` is then
already running).
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "safemm"
CAMPAIGN = "safemm.campaign"
ABOVE_CAMPAIGN = {"safemm.cli": "the `safemm` command dispatches `safemm campaign ...`"}


def _modules(package: Path = PACKAGE) -> dict[str, tuple[Path, bool]]:
    """Module name -> (file, is a package)."""
    out = {}
    for f in sorted(package.rglob("*.py")):
        parts = list(f.relative_to(package.parent).with_suffix("").parts)
        is_pkg = parts[-1] == "__init__"
        out[".".join(parts[:-1] if is_pkg else parts)] = (f, is_pkg)
    return out


def _within(name: str, package: str) -> bool:
    return name == package or name.startswith(package + ".")


def import_graph(package: Path = PACKAGE) -> dict[str, dict[str, list[str]]]:
    """``{importer: {imported: ["file:line (module level|in a function)", ...]}}`` over
    the modules of ``package``."""
    mods = _modules(package)

    def resolve(name: str) -> str | None:
        parts = name.split(".")
        while parts:
            if ".".join(parts) in mods:
                return ".".join(parts)
            parts.pop()
        return None

    graph: dict[str, dict[str, list[str]]] = {m: {} for m in mods}
    for mod, (path, is_pkg) in mods.items():
        here = mod.split(".") if is_pkg else mod.split(".")[:-1]
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))

        def add(target: str | None, node: ast.AST, in_func: bool, mod=mod, path=path) -> None:
            if target is None:
                return
            where = f"{path.relative_to(package.parent)}:{node.lineno} " + (
                "(in a function)" if in_func else "(module level)")
            parts = target.split(".")
            for k in range(1, len(parts) + 1):  # the packages run on the way, then the module
                t = ".".join(parts[:k])
                if t in mods and t != mod and not _within(mod, t):
                    seen = graph[mod].setdefault(t, [])
                    if where not in seen:
                        seen.append(where)

        def walk(node: ast.AST, in_func: bool, add=add, here=here) -> None:
            for child in ast.iter_child_nodes(node):
                if isinstance(child, ast.Import):
                    for alias in child.names:
                        add(resolve(alias.name), child, in_func)
                elif isinstance(child, ast.ImportFrom):
                    base = here[: len(here) - child.level + 1] if child.level else []
                    name = ".".join(base + ([child.module] if child.module else []))
                    if not name:
                        continue
                    for alias in child.names:  # `from pkg import submodule` imports it
                        full = f"{name}.{alias.name}"
                        add(full if full in mods else resolve(name), child, in_func)
                walk(child, in_func or isinstance(
                    child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)))

        walk(tree, False)
    return graph


def cycles(graph: dict[str, dict[str, list[str]]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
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
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(out)


def _describe(graph, comp: list[str]) -> str:
    inside = set(comp)
    return "; ".join(f"{a} -> {b} at {', '.join(where)}" for a in comp
                     for b, where in sorted(graph[a].items()) if b in inside)


def test_the_graph_sees_every_kind_of_import():
    g = import_graph()
    assert "safemm.plants.truthdata" in g and "safemm.campaign.episodes" in g
    # module level, relative to nothing
    assert "safemm.box" in g["safemm.loop"]
    # inside a function
    assert any("in a function" in w for w in g["safemm.cli"][CAMPAIGN + ".cli"])
    # `from safemm.plants.truthdata import ...` also runs the package safemm.plants
    assert {"safemm.plants", "safemm.plants.truthdata"} <= set(g["safemm.campaign.episodes"])


def test_nothing_below_the_campaigns_imports_them():
    g = import_graph()
    bad = [f"{a} -> {b} at {', '.join(where)}"
           for a, targets in sorted(g.items()) if not _within(a, CAMPAIGN) and a not in ABOVE_CAMPAIGN
           for b, where in sorted(targets.items()) if _within(b, CAMPAIGN)]
    assert not bad, "modules below safemm.campaign import it:\n" + "\n".join(bad)


def test_no_import_cycle_through_the_campaigns():
    g = import_graph()
    bad = [c for c in cycles(g) if any(_within(m, CAMPAIGN) for m in c)]
    assert not bad, "\n".join(_describe(g, c) for c in bad)


def test_the_import_graph_has_no_cycle():
    g = import_graph()
    found = cycles(g)
    assert not found, "import cycles (function-level imports counted):\n" + "\n".join(
        _describe(g, c) for c in found)


def test_the_checks_fail_on_a_circle(tmp_path):
    """A tiny package with the old layout (the core importing a truth module of the
    campaign layer inside a function, which imports the core back) is caught."""
    pkg = tmp_path / "safemm"
    (pkg / "campaign").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "loop.py").write_text(
        "def make_plant():\n    from safemm.campaign.truthdata import plant_with_truth\n")
    (pkg / "campaign" / "__init__.py").write_text("")
    (pkg / "campaign" / "truthdata.py").write_text("from .episodes import paint_ice\n")
    (pkg / "campaign" / "episodes.py").write_text("import safemm.loop\n")
    g = import_graph(pkg)
    assert g["safemm.loop"].keys() == {"safemm.campaign", "safemm.campaign.truthdata"}
    assert cycles(g) == [["safemm.campaign.episodes", "safemm.campaign.truthdata", "safemm.loop"]]


def test_only_the_campaigns_need_the_campaign_extra():
    """ray, pyarrow and matplotlib are the ``campaign`` extra (pyproject.toml): the core
    must run without them."""
    from safemm.campaign.cli import EXTRA

    bad = []
    for mod, (path, _) in _modules().items():
        if _within(mod, CAMPAIGN):
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                     [node.module] if isinstance(node, ast.ImportFrom) and not node.level else [])
            bad += [f"{path.relative_to(ROOT)}:{node.lineno} imports {n}" for n in names
                    if n and n.split(".")[0] in EXTRA]
    assert not bad, "\n".join(bad)
