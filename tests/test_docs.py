"""The docs stay true: every generated table equals what its data gives, the README stays a page
whose links resolve and whose Python snippet runs."""
from __future__ import annotations

import importlib.util
import json
import re
import shutil
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def tables():
    spec = importlib.util.spec_from_file_location("doc_tables", ROOT / "scripts" / "tables.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_every_committed_table_equals_its_data():
    assert tables().run(check=True) == [], "run: .venv/bin/python scripts/tables.py"


def test_a_table_that_disagrees_with_its_data_is_named(tmp_path, monkeypatch):
    """Change one figure in a copy of the data: --check must name that table and no other."""
    t = tables()
    docs = tmp_path / "docs"
    shutil.copytree(ROOT / "docs", docs, ignore=shutil.ignore_patterns("images", "sweeps"))
    monkeypatch.setattr(t, "DOCS", docs)
    data = json.loads((docs / "data" / "hard_cases.json").read_text())
    data["rows"][4]["error"] = 9.9e-6
    (docs / "data" / "hard_cases.json").write_text(json.dumps(data))
    assert t.run(check=True) == ["hard-cases"]
    t.run(check=False)
    assert "9.9e-06" in (docs / "hard-cases.md").read_text() and t.run(check=True) == []


def test_an_empty_table_is_filled_and_keeps_the_text_after_it():
    """A table written empty (its closing mark on the next line) is filled in place; the prose up to
    the next table stays (an earlier pattern matched on to the next table's closing mark)."""
    t = tables()
    text = ("<!-- table:hard-cases -->\n<!-- /table -->\n\nProse between.\n\n"
            "<!-- table:bench-ratios -->\nold\n<!-- /table -->\n")
    out, seen = t.render(text)
    assert seen == ["hard-cases", "bench-ratios"] and "\n\nProse between.\n\n" in out
    assert out.count("<!-- /table -->") == 2 and "| change |" in out and "| workload |" in out
    assert t.render(out)[0] == out


def test_the_readme_is_a_page_and_its_links_resolve():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 150
    links = re.findall(r"\]\(([^)#]+)\)", text)
    assert len(links) > 8
    for link in links:
        if not link.startswith("http"):
            assert (ROOT / link).exists(), link
    for md in (ROOT / "docs").glob("*.md"):
        for link in re.findall(r"\]\(([^)#]+)\)", md.read_text()):
            if not link.startswith("http"):
                assert (md.parent / link).exists(), f"{md.name}: {link}"


def test_the_readme_python_snippet_runs(monkeypatch):
    """The quick start's library lines, as written (the figure shown to no screen; the two
    primitive lines given a triangle)."""
    import matplotlib
    matplotlib.use("Agg")
    import numpy as np
    text = (ROOT / "README.md").read_text()
    code = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    monkeypatch.chdir(ROOT)
    env = {"clip_pos": np.array([[-0.5, -0.5, 0, 1], [0.5, -0.5, 0, 1], [0, 0.5, 0, 1]]),
           "triangles": [[0, 1, 2]], "uv_per_vertex": np.array([[0, 0], [1, 0], [0.5, 1]])}
    exec(compile(code, "README.md", "exec"), env)
    assert env["img"].rgb.shape == (512, 512, 3) and env["uv"].shape == (480, 640, 4, 2)
    assert (env["rast"].triangle > 0).sum() > 1000


def test_no_docs_page_is_over_400_lines():
    """A page a user reads: what holds now and how to reproduce it (the history is git's)."""
    long = {md.name: n for md in sorted((ROOT / "docs").glob("*.md")) if (n := len(md.read_text().splitlines())) > 400}
    assert long == {}
