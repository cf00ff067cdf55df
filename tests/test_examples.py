"""Every script in ``examples/`` runs to completion (exit code 0) as a user would run it.

Scripts are discovered by glob, so a new example is picked up without editing
this file. Each runs in a fresh interpreter (``sys.executable``, so float64
stays off as for a user) from the repository root, as the README shows. They see the
environment the session started with (conftest's ``user_env``), so they use
the user's program store, as a user's run would. Scripts
that take ``--rays`` get a small count: their defaults are sized to measure
throughput, not to check that they work.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

# The examples and the README's blocks run on one worker, one after the
# other (pyproject's --dist loadgroup). Some fit scans of the same shapes
# (examples/fit_depth_scan.py and the README's first Python block), so a
# later process reads an earlier one's programs from the user's program
# store (conftest's user_env) instead of compiling them at the same time.
pytestmark = pytest.mark.xdist_group("fresh-processes")

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = sorted((ROOT / "examples").glob("*.py"))
SMALL_RAYS = ["--rays", "200000"]
TIMEOUT_S = 600


def _arguments(script: Path) -> list[str]:
    return SMALL_RAYS if '"--rays"' in script.read_text() else []


def test_there_are_examples():
    assert EXAMPLES, f"no scripts in {ROOT / 'examples'}"


@pytest.mark.parametrize("script", EXAMPLES, ids=lambda p: p.name)
def test_example_exits_cleanly(script, user_env):
    # With the user's own environment (conftest), so the user's program store.
    cmd = [sys.executable, str(script.relative_to(ROOT)), *_arguments(script)]
    proc = subprocess.run(cmd, cwd=ROOT, env=user_env, capture_output=True, text=True, timeout=TIMEOUT_S)
    assert proc.returncode == 0, (
        f"{' '.join(cmd)} exited with {proc.returncode}\n"
        f"--- stdout (tail)\n{proc.stdout[-3000:]}\n--- stderr (tail)\n{proc.stderr[-6000:]}"
    )
