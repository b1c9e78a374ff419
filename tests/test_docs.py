"""The docs stay true: every generated table equals what its data gives, the README stays a page
whose links resolve, and every code block of README.md and docs/ runs as written."""
from __future__ import annotations

import importlib.util
import json
import os
import re
import shutil
import sys
from pathlib import Path

import pytest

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
    shutil.copytree(ROOT / "docs", docs, ignore=shutil.ignore_patterns("images", "*.png", "*.npz"))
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


def test_no_docs_page_is_over_400_lines():
    """A page a user reads: what holds now and how to reproduce it (the history is git's)."""
    long = {md.name: n for md in sorted((ROOT / "docs").glob("*.md")) if (n := len(md.read_text().splitlines())) > 400}
    assert long == {}


# ---------------------------------------------------------------- every code block runs as written
# Each ```bash and ```python block of README.md and docs/*.md runs, as written, in a copy of the
# checkout (its .venv the real one, RASTER_STORE a copy of the store, so that nothing here changes).
# The HTML comment on the line above a block may say
#     <!-- docs-test: slow -->              the full tier runs it (it takes more than a few seconds)
#     <!-- docs-test: skip: REASON -->      it cannot run here (other machines, a GPU, an hour): no test
MARK = re.compile(r"<!-- docs-test: (slow|skip: ([^>]*\S)) -->\s*$")
BLOCK = re.compile(r"^```(bash|python)\n(.*?)^```", re.S | re.M)


def blocks():
    out = []
    for md in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        text = md.read_text()
        for k, m in enumerate(BLOCK.finditer(text)):
            line = text.count("\n", 0, m.start()) + 1
            above = text[:m.start()].rstrip("\n").rsplit("\n", 1)[-1]
            mark = MARK.search(above)
            marks = []
            if mark and mark.group(1) == "slow":
                marks = [pytest.mark.slow]
            elif mark:
                continue             # not a test: it cannot run here, and its mark says why
            else:
                assert "docs-test" not in above, f"{md.name}:{line}: a docs-test mark this test cannot read: {above}"
            out.append(pytest.param(m.group(1), m.group(2), id=f"{md.relative_to(ROOT)}:{line}", marks=marks))
    return out


@pytest.fixture(scope="module")
def checkout(tmp_path_factory):
    """A copy of the tracked files, with this checkout's .venv and a store of its own."""
    import subprocess
    dst = tmp_path_factory.mktemp("checkout")
    files = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout.split(b"\0")
    for f in filter(None, files):
        if (ROOT / f.decode()).is_file():
            (dst / f.decode()).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / f.decode(), dst / f.decode())
    # .venv: this one's entries, and a set-up stamp of its own newer than the copied pyproject.toml,
    # so that a block's `bash setup.sh` finds it installed (it would otherwise install the copy,
    # editable, into this environment)
    venv = dst / ".venv"
    venv.mkdir()
    for entry in Path(sys.prefix).iterdir():
        if entry.name != ".installed":
            (venv / entry.name).symlink_to(entry)
    (venv / ".installed").touch()
    return dst


def installed_from() -> str:
    """Where this environment imports the project from (outside any checkout's folder)."""
    import subprocess
    return subprocess.run([sys.executable, "-c", "import cli; print(cli.__file__)"], cwd="/", capture_output=True,
                          text=True).stdout.strip()


@pytest.mark.parametrize("lang,code", blocks())
def test_every_code_block_runs_as_written(lang, code, checkout, tmp_path):
    import os
    import subprocess
    store_copy = tmp_path / "store"
    shutil.copytree(ROOT / "references" / "store", store_copy)
    env = dict(os.environ, RASTER_STORE=str(store_copy), MPLBACKEND="Agg")
    if lang == "bash":
        cmd = ["bash", "-euo", "pipefail", "-c", code]
    else:
        cmd = [sys.executable, "-c", code]
    p = subprocess.run(cmd, cwd=checkout, env=env, capture_output=True, text=True, timeout=1800)
    if p.returncode and "the renderer cannot run here" in p.stderr:      # the GL adapter without moderngl
        pytest.skip("needs moderngl and Mesa's EGL: bash setup.sh --bench")
    assert p.returncode == 0, f"exit {p.returncode}\n{code}\n--- stdout\n{p.stdout[-3000:]}\n--- stderr\n{p.stderr[-3000:]}"
    assert "Traceback" not in p.stderr, p.stderr[-3000:]
    if lang == "bash":
        assert installed_from() == str(ROOT / "cli" / "__init__.py"), "the block re-installed the environment"

