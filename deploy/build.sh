#!/usr/bin/env bash
# Configures and builds metaadapt (Release by default) into build/<preset>.
# Usage: deploy/build.sh [preset] ; the presets are in CMakePresets.json.
set -euo pipefail
cd "$(dirname "$0")/.."
preset="${1:-release}"
cmake --preset "$preset" >/dev/null
cmake --build --preset "$preset" -j "${METAADAPT_JOBS:-2}"
