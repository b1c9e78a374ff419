"""A non-editable install ships the check scenes and their references: `raster validate` works from it."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_a_non_editable_install_validates_its_shipped_checks(tmp_path):
    """pip install . (not editable, into a folder of its own, the dependencies from this environment),
    then `raster validate` from an unrelated folder: it finds the installed checks and store, not the
    source tree's, and every check passes."""
    src = tmp_path / "src"
    files = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout.split(b"\0")
    for f in filter(None, files):
        dst = src / f.decode()
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / f.decode(), dst)
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(target), str(src)],
                   check=True, capture_output=True)
    env = dict(os.environ, PYTHONPATH=str(target))
    env.pop("RASTER_STORE", None)
    work = tmp_path / "elsewhere"
    work.mkdir()
    where = subprocess.run([sys.executable, "-c", "import references.store as s; print(s.CHECKS); print(s.STORE)"],
                           cwd=work, env=env, capture_output=True, text=True, check=True).stdout.split()
    assert all(Path(w).is_relative_to(target) for w in where), where
    done = subprocess.run([sys.executable, "-m", "cli.main", "validate"], cwd=work, env=env, capture_output=True,
                          text=True)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    n = len(list((ROOT / "scenes" / "checks").glob("*.toml")))
    assert f"{n} of {n} checks pass" in done.stdout and (work / "validate-report" / "index.html").exists()


def test_the_package_data_patterns_match_every_shipped_file():
    """The quick tier's part of the above (which installs and validates): every tracked file under
    scenes/ and references/store/ matches one of pyproject's package-data patterns for its package
    (a pattern's '*' stops at a '/', as setuptools' glob does), so the wheel carries it."""
    import fnmatch
    import tomllib
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    roots = {"raster_scenes": cfg["package-dir"]["raster_scenes"] + "/", "references": "references/"}
    files = subprocess.run(["git", "ls-files", "scenes", "references/store"], cwd=ROOT, capture_output=True,
                           text=True, check=True).stdout.split()
    assert len(files) > 20
    missed = []
    for f in files:
        package = "raster_scenes" if f.startswith(roots["raster_scenes"]) else "references"
        rel = f[len(roots[package]):]
        if not any(fnmatch.fnmatchcase(rel, p) and rel.count("/") == p.count("/")
                   for p in cfg["package-data"][package]):
            missed.append(f)
    assert not missed, f"not shipped by any package-data pattern: {missed}"
