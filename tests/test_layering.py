"""The source layout is the stack docs/conventions.md draws: every import of raster/ and references/
(function-local ones too) points down its package's table, and none forms a circle."""
from __future__ import annotations

import ast
import re
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("raster", "references")
OUTSIDE = {"raster": ("references", "cli", "bench"), "references": ("cli", "bench")}


def stacks(text: str) -> dict:
    """package -> [(module, may import)], top to bottom, from the conventions page's stack tables."""
    out = {}
    for pkg, body in re.findall(r"<!-- stack:(\w+) -->\n(.*?)<!-- /stack -->", text, re.S):
        rows = []
        for line in body.splitlines()[2:]:
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            rows.append((cells[0].strip("`"), {m.strip() for m in cells[2].split(",") if m.strip()}))
        out[pkg] = rows
    return out


def imports(path: Path, pkg: str, modules: set) -> set:
    """The modules of ``pkg`` (and "raster", "cli", ... for other packages) that ``path`` imports,
    wherever in the file the import stands."""
    found = set()

    def name(dotted: str, names=()):
        parts = dotted.split(".") if dotted else []
        if parts and parts[0] != pkg:
            found.add(parts[0])                       # another package: raster, cli, bench, ...
            return
        parts = parts[1:]
        if parts:
            found.add(parts[0])
        else:                                         # from . import a, b (modules, or the package's names)
            found.update(n for n in names if n in modules)

    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                name(".".join([pkg] + ([node.module] if node.module else [])), [a.name for a in node.names])
            elif node.module and node.module.split(".")[0] in PACKAGES + ("cli", "bench"):
                name(node.module, [a.name for a in node.names])
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] in PACKAGES + ("cli", "bench"):
                    name(a.name)
    return found - {path.stem}


def graph(root: Path, pkg: str) -> dict:
    files = {p.stem: p for p in (root / pkg).glob("*.py") if p.stem != "__init__"}
    return {m: imports(p, pkg, set(files)) for m, p in files.items()}


def circles(g: dict) -> list:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, on, stack, out, n = {}, {}, set(), [], [], [0]

    def visit(v):
        index[v] = low[v] = n[0]
        n[0] += 1
        stack.append(v)
        on.add(v)
        for w in g.get(v, ()):
            if w not in g:
                continue
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(g):
        if v not in index:
            visit(v)
    return out


def violations(root: Path) -> list:
    """Every way the tree under ``root`` departs from its conventions page's stacks, one line each."""
    tables = stacks((root / "docs" / "conventions.md").read_text())
    bad = []
    for pkg in PACKAGES:
        rows = tables.get(pkg)
        if rows is None:
            bad.append(f"docs/conventions.md draws no stack of {pkg}/")
            continue
        order = [m for m, _ in rows][::-1]            # bottom first
        floor = {m: i for i, m in enumerate(order)}
        allowed = dict(rows)
        g = graph(root, pkg)
        bad += [f"{pkg}/{m}.py is not in the stack" for m in sorted(set(g) - set(floor))]
        bad += [f"the stack names {pkg}/{m}.py, which does not exist" for m in sorted(set(floor) - set(g))]
        for m, targets in sorted(g.items()):
            for t in sorted(targets):
                if t in OUTSIDE[pkg]:
                    bad.append(f"{pkg}/{m}.py imports {t}, a package above {pkg}")
                elif t in floor and m in floor and floor[t] >= floor[m]:
                    bad.append(f"{pkg}/{m}.py imports {t}, which stands above it: an arrow back up")
                elif m in allowed and t not in allowed[m] and (t in floor or t not in PACKAGES):
                    bad.append(f"{pkg}/{m}.py imports {t}, which its row of the stack does not allow")
        for comp in circles(g):
            bad.append(f"a circle in {pkg}/: {' -> '.join(comp)}")
        for m, may in rows:
            for t in sorted(may - {"raster"}):
                if t not in floor or floor[t] >= floor.get(m, -1):
                    bad.append(f"the stack lets {pkg}/{m}.py import {t}, which is not below it")
    return bad


def test_the_tree_is_the_stack_the_conventions_page_draws():
    assert violations(ROOT) == []


@pytest.mark.parametrize("pkg, module, line, expected", [
    # one import back up, function-local (as the circles were hidden): setup reading the fragment stage
    ("raster", "setup", "def _probe():\n    from .fragment import stage\n", "raster/setup.py imports fragment"),
    # a stage importing the shading code of the fragment stage
    ("raster", "interpolate", "from . import shade\n", "raster/interpolate.py imports shade"),
    # the circle references/ had: the Dask module calling back into the sweep
    ("references", "distributed", "def _probe():\n    from . import sweep\n", "a circle in references/"),
])
def test_one_injected_back_import_fails(tmp_path, pkg, module, line, expected):
    """The check catches the smallest error it guards against: one import, anywhere in a file."""
    for sub in PACKAGES:
        (tmp_path / sub).mkdir()
        for src in (ROOT / sub).glob("*.py"):
            shutil.copy(src, tmp_path / sub)
    (tmp_path / "docs").mkdir()
    shutil.copy(ROOT / "docs" / "conventions.md", tmp_path / "docs")
    f = tmp_path / pkg / f"{module}.py"
    f.write_text(f.read_text() + "\n\n" + line)
    found = violations(tmp_path)
    assert any(expected in v for v in found), found
