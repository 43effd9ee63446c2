"""Suite-wide set-up.

The commands' persistent XLA compilation cache (``mreg.cli``: $MREG_CACHE_DIR/jax, else
~/.cache/mreg/jax) also serves the tests, set before any test module imports JAX: a program that
several tests, both workers and the commands' subprocesses compile is compiled once per machine.

A watchdog: a test that has not finished in TEST_WATCHDOG_S seconds ends its process. A call
into a C library that never returns while holding Python's lock (librealsense on a recording it
cannot parse) defeats every Python-level timeout, so the guard is faulthandler's
watchdog thread, which needs no lock: it prints every thread's stack and exits, the worker is
reported as crashed on that test, and the run goes on instead of hanging.
"""

import faulthandler
import os
import sys

import pytest

from mreg.cli import persistent_compilation_cache

persistent_compilation_cache()

TEST_WATCHDOG_S = float(os.environ.get("MREG_TEST_WATCHDOG_S", 900))


@pytest.fixture(autouse=True)
def _watchdog():
    faulthandler.dump_traceback_later(TEST_WATCHDOG_S, exit=True, file=sys.__stderr__)
    yield
    faulthandler.cancel_dump_traceback_later()
