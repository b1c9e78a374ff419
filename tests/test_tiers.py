"""The suite's own tiers and skip lines (tests/conftest.py, tests/README.md): the quick tier leaves
out exactly the tests marked slow, -m slow runs exactly those, and a platform skip reads as its cause."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import conftest

ROOT = Path(__file__).resolve().parents[1]


def collected(*args) -> tuple[set, str]:
    p = subprocess.run([sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", "no:cacheprovider",
                        "tests/test_fuzz.py", *args], cwd=ROOT, capture_output=True, text=True)
    assert p.returncode == 0, p.stdout + p.stderr
    return {line.split("::")[1] for line in p.stdout.splitlines() if "::" in line}, p.stdout


def test_the_quick_tier_and_the_slow_rest_split_the_suite_once():
    (quick, said), (slow, _) = collected(), collected("-m", "slow")
    assert "test_fuzzed_scenes_never_traceback" in quick and slow == {"test_fuzzed_scenes_never_traceback_full_count"}
    assert not quick & slow and f"({len(slow)} deselected)" in said and "-m slow runs them" in said, said


class _Outcome:
    def __init__(self, rep):
        self.rep = rep

    def get_result(self):
        return self.rep


class _Report:
    skipped = True

    def __init__(self, where, line, reason):
        self.longrepr = (where, line, reason)


def test_a_platform_skip_reads_as_what_enables_it():
    """Skips raised in different places for one cause become one line (-ra counts them together);
    any other skip keeps its place and reason."""
    def rewritten(where, line, reason):
        rep = _Report(where, line, reason)
        hook = conftest.pytest_runtest_makereport(None, None)
        next(hook)
        try:
            hook.send(_Outcome(rep))
        except StopIteration:
            pass
        return rep.longrepr
    gl = {rewritten("tests/test_bench.py", 43, "could not import 'moderngl': No module named 'moderngl'"),
          rewritten("tests/test_suite.py", 41, "no OpenGL context: cannot open display")}
    assert gl == {("platform", None, "needs moderngl and Mesa's EGL: bash setup.sh --bench")}
    assert rewritten("tests/conftest.py", 80, "no cuda backend on this machine")[2].startswith("needs the cuda backend")
    assert "setup.sh --browser" in rewritten("tests/test_report.py", 15, "pip install playwright")[2]
    assert rewritten("tests/test_cli.py", 158, "this machine has a GPU: the cuda backend runs") == \
        ("tests/test_cli.py", 158, "this machine has a GPU: the cuda backend runs")
