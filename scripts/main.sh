#!/usr/bin/env bash
# Set up .venv and run the main job: the paper's experiment end to end (a Zenoh router, the
# world simulator and one OS process per robot, full vision pipeline) -> out/paper-line/.
# Extra arguments go to `omniform run`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/omniform run paper-line --out out/paper-line "$@"
