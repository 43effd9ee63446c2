"""Suite-wide guard: a test that has not finished in TEST_WATCHDOG_S seconds ends its process.

A call into a C library that never returns while holding Python's lock (librealsense on a
recording it cannot parse) defeats every Python-level timeout, so the guard is faulthandler's
watchdog thread, which needs no lock: it prints every thread's stack and exits, the worker is
reported as crashed on that test, and the run goes on instead of hanging.
"""

import faulthandler
import os
import sys

import pytest

TEST_WATCHDOG_S = float(os.environ.get("MREG_TEST_WATCHDOG_S", 900))


@pytest.fixture(autouse=True)
def _watchdog():
    faulthandler.dump_traceback_later(TEST_WATCHDOG_S, exit=True, file=sys.__stderr__)
    yield
    faulthandler.cancel_dump_traceback_later()
