#!/usr/bin/env bash
# Clang's thread-safety analysis (-Wthread-safety, as errors) over every
# library with locking annotations (ABSL_GUARDED_BY, ABSL_LOCKS_EXCLUDED,
# ABSL_EXCLUSIVE_LOCKS_REQUIRED): the server, the client library, the robot
# client, the shared code and the test support. Compiles them with
# Debian's clang-14 into build/thread-safety (the "thread-safety" preset);
# nothing is linked or run. deploy/test.sh runs it. A lock taken where an
# annotation says it must not be, or a guarded field touched without its
# mutex, fails the build naming the field and the function.
set -euo pipefail
cd "$(dirname "$0")/.."
# The set-up itself: a guarded field written under its lock compiles, one
# written without it does not.
flags=(-std=c++20 -fsyntax-only -Wthread-safety -Werror=thread-safety $(pkg-config --cflags absl_synchronization))
check=tests/sanitizers/thread_safety_selfcheck.cc
if ! clang++-14 "${flags[@]}" "$check"; then
  echo "thread-safety set-up: the locked counter does not compile" >&2
  exit 1
fi
if clang++-14 "${flags[@]}" -DMETAADAPT_UNLOCKED "$check" 2> /dev/null; then
  echo "thread-safety set-up: an unguarded write compiled: clang's analysis is not on" >&2
  exit 1
fi
echo "thread-safety set-up: an unguarded write of a guarded field is an error"
targets=(metaadapt_base metaadapt_sqlite metaadapt_server_lib metaadapt_client_lib metaadapt_robot metaadapt_testing)
cmake --preset thread-safety > /dev/null
cmake --build build/thread-safety -j "${METAADAPT_JOBS:-2}" --target "${targets[@]}"
echo "thread-safety: ${targets[*]} compile clean under -Wthread-safety -Werror=thread-safety"
