#!/usr/bin/env bash
# Quickstart, main job: set up, simulate 10 frames of the exposed knee, then track the femur in them
# (localise -> segment -> register -> filter) with the shipped models: runs/simulate, runs/track.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh
.venv/bin/mreg simulate --config experiments/configs/simulate.py --out runs/simulate
exec .venv/bin/mreg track --source runs/simulate/frames --out runs/track --config.pace=fast \
  --config.output.overlay_every=1 "$@"
