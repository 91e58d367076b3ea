#!/usr/bin/env bash
# The front page's test command (README.md): installs what is missing, builds, runs every test.
set -euo pipefail
cd "$(dirname "$0")/.."
deploy/install_deps.sh
deploy/build.sh release
ctest --test-dir build/release --output-on-failure -j "${METAADAPT_JOBS:-2}" --timeout 600
# The Python client (client/python): its virtual environment and package
# (deploy/python.sh, pinned from PyPI), then its tests against real servers
# of build/release. METAADAPT_SKIP_PYTHON=1 skips.
if [ "${METAADAPT_SKIP_PYTHON:-0}" != 1 ]; then
  deploy/python.sh
  METAADAPT_SERVER="$PWD/build/release/server/metaadapt-server" \
    timeout 1200 build/venv/bin/python -m pytest -q -p no:cacheprovider client/python/tests
fi
# Clang's thread-safety analysis over the libraries with locking
# annotations (build/thread-safety; compiled, not linked).
# METAADAPT_SKIP_THREAD_SAFETY=1 skips.
if [ "${METAADAPT_SKIP_THREAD_SAFETY:-0}" != 1 ]; then
  deploy/thread_safety.sh
fi
# The fuzz targets under libFuzzer with ASan and UBSan (clang-14, build/fuzz):
# the kept inputs, then a fixed-seed run of each. METAADAPT_SKIP_FUZZ=1 skips.
if [ "${METAADAPT_SKIP_FUZZ:-0}" != 1 ]; then
  deploy/fuzz.sh
fi
# The server and store tests under ThreadSanitizer, against Debian's Abseil
# rebuilt with -fsanitize=thread (deploy/sanitize.sh says why; build/tsan,
# build/tsan-absl). METAADAPT_SKIP_TSAN=1 skips. The whole suite under ASan
# and UBSan is deploy/sanitize.sh asan, run by hand (about 30 minutes).
if [ "${METAADAPT_SKIP_TSAN:-0}" != 1 ]; then
  deploy/sanitize.sh tsan
fi
