#!/usr/bin/env bash
# Quickstart, tests: set up, then run the test suite (the fast tier: scripts/test.sh -m "not slow").
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh
# one worker per core, each test module on one worker (its module-scoped fixtures built once)
exec .venv/bin/python -m pytest tests -n 2 --dist loadfile "$@"
