"""Test configuration.

- float64 is enabled in JAX for the whole test session (never in the library).
- The scripts the tests run in fresh interpreters (examples, the README's
  commands, the two-device checks) share one persistent JAX compilation cache
  for the session, through ``JAX_COMPILATION_CACHE_DIR`` in the environment
  they inherit: they fit scans of the same shapes, so the second script reuses
  the first one's programs instead of compiling them again. The directory is
  new for each session and removed at its end; set ``JAX_COMPILATION_CACHE_DIR``
  yourself to keep one across sessions.
- The examples run as a user runs them, with the environment the session
  started with (the ``user_env`` fixture): torusfit's program store is then
  the user's own (by default under ``~/.cache``), where the README's first
  command, which runs ``examples/fit_depth_scan.py``, has left that
  example's programs (its test then takes about 4 s rather than 25).
"""

import atexit
import os
import shutil
import tempfile

import jax
import pytest

jax.config.update("jax_enable_x64", True)

# The variables this file adds, named in the environment itself: xdist's
# workers inherit the controller's environment (where this file ran first),
# and user_env must leave them out there too.
_ADDED = "TORUSFIT_TESTS_ADDED_ENV"
_added = []
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="torusfit-test-jax-cache-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)
    _added.append("JAX_COMPILATION_CACHE_DIR")
# Where a test turns JAX's cache off, torusfit's program store goes there too,
# not under the home directory.
if "TORUSFIT_PROGRAM_CACHE" not in os.environ:
    os.environ["TORUSFIT_PROGRAM_CACHE"] = os.path.join(os.environ["JAX_COMPILATION_CACHE_DIR"], "torusfit-programs")
    _added.append("TORUSFIT_PROGRAM_CACHE")
if _added:
    os.environ[_ADDED] = ",".join(_added)


@pytest.fixture
def user_env() -> dict:
    """The environment the test session started with (without the caches
    this file set): what a user's own process would see."""
    env = dict(os.environ)
    for name in env.pop(_ADDED, "").split(","):
        env.pop(name, None)
    return env
