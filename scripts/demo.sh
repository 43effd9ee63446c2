#!/usr/bin/env bash
# Quickstart, main job: set up, then `mreg demo`: the paper's static and dynamic experiments, shortened, on the
# digital twin with the shipped models (no training) -> runs/demo/report.md, plots, results.json.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh
exec .venv/bin/mreg demo --out runs/demo "$@"
