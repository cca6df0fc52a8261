#!/usr/bin/env bash
# Set up .venv and run the main job; extra arguments go to the omniform command.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/omniform baseline paper-line --out out/paper-line "$@"
