"""README.md stays true: its Python examples run, and CI runs its set-up commands.

The ```python blocks are executed in order in one namespace (later blocks use
names from earlier ones), in a fresh interpreter so that float64 is off as it
is for a reader (the test session enables x64 in conftest). A block that
starts with ``# In a new Python process`` runs alone, in an interpreter of
its own. The set-up block's
commands must appear verbatim as commands in ``.ci/run``, so the README and CI
cannot drift apart. Its ``torusfit`` command block runs in tests/test_cli.py,
after the command's own fits of the same scans, whose programs it loads.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

# With the examples (see tests/test_examples.py).
pytestmark = pytest.mark.xdist_group("fresh-processes")

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
CI = ROOT / ".ci" / "run"

_FENCE = re.compile(r"^```(\w*)[ \t]*\n(.*?)^```[ \t]*$", re.M | re.S)

# exec each block under a name pointing at its README line, so a traceback
# says where the failing example is.
_DRIVER = """
import json, sys
namespace = {"__name__": "__readme__"}
for line, code in json.load(sys.stdin):
    exec(compile(code, f"README.md, block at line {line}", "exec"), namespace)
"""


def fenced_blocks(language: str) -> list[tuple[int, str]]:
    """``(first code line, code)`` of every fenced block in ``language``, in order."""
    text = README.read_text()
    return [
        (text.count("\n", 0, m.start(2)) + 1, m.group(2))
        for m in _FENCE.finditer(text)
        if m.group(1) == language
    ]


def commands(text: str) -> list[str]:
    return [s for s in (line.strip() for line in text.splitlines()) if s and not s.startswith("#")]


_ALONE = "# In a new Python process"


def _run_blocks(blocks, user_env):
    # A reader's environment (conftest's user_env: their own program store).
    env = {k: v for k, v in user_env.items() if k not in ("JAX_ENABLE_X64", "XLA_FLAGS")}
    proc = subprocess.run(
        [sys.executable, "-c", _DRIVER], input=json.dumps(blocks), cwd=ROOT, env=env,
        capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, f"README example failed:\n{proc.stderr[-6000:]}"


def test_readme_python_blocks_run_in_order(user_env):
    blocks = [b for b in fenced_blocks("python") if not b[1].startswith(_ALONE)]
    assert blocks, "README.md has no ```python blocks"
    _run_blocks(blocks, user_env)


def test_readme_python_blocks_that_need_a_new_process(user_env):
    alone = [b for b in fenced_blocks("python") if b[1].startswith(_ALONE)]
    assert alone, f"README.md has no block starting with {_ALONE!r}"
    for block in alone:
        _run_blocks([block], user_env)


def test_ci_runs_the_readme_set_up_commands():
    bash = fenced_blocks("bash")
    assert bash, "README.md has no ```bash block"
    set_up = commands(bash[0][1])  # the "Install and run" block comes first
    assert any("pip install" in c and "examples/" in c for c in set_up), set_up
    assert any(c.startswith("python -m pytest -q") for c in set_up), set_up
    ci = commands(CI.read_text())
    missing = [c for c in set_up if c not in ci]
    assert not missing, f".ci/run does not run the README's set-up commands {missing}"


def test_readme_set_up_names_an_existing_example():
    for cmd in commands(fenced_blocks("bash")[0][1]):
        for script in re.findall(r"examples/\S+\.py", cmd):
            assert (ROOT / script).is_file(), script


# (The ``torusfit`` command block runs in tests/test_cli.py, after the CLI's
# own fits, whose programs it loads.)
