#!/usr/bin/env bash
# The README's test command: installs what is missing, builds, runs every test.
set -euo pipefail
cd "$(dirname "$0")/.."
deploy/install_deps.sh
deploy/build.sh release
ctest --test-dir build/release --output-on-failure -j "${METAADAPT_JOBS:-2}" --timeout 600
