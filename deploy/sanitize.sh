#!/usr/bin/env bash
# The suite under sanitizers.
#
#   deploy/sanitize.sh asan   the whole suite with AddressSanitizer and
#                             UndefinedBehaviorSanitizer (the "asan" preset,
#                             build/asan); any report fails its test
#   deploy/sanitize.sh tsan   the server and store tests (tests/server: the
#                             store, the writer, the Record sequencer, the
#                             reactors, the job runner, an in-process server)
#                             with ThreadSanitizer (the "tsan" preset,
#                             build/tsan); deploy/test.sh runs this one
#
# Why tsan needs its own Abseil: Debian's libabsl is compiled without
# -fsanitize=thread, so ThreadSanitizer never sees absl::Mutex lock or
# unlock, and every field an absl::Mutex guards (ours and gRPC's) reports
# as a race. This script fetches Debian's own source package of the Abseil
# version that is installed (a private apt list in build/tsan-absl; the
# system's sources are only read), builds it with -fsanitize=thread as
# shared libraries with Debian's sonames, and runs the tests with
# LD_LIBRARY_PATH pointing at them: the test binaries, gRPC and protobuf
# then all lock through the instrumented absl::Mutex. Built once (about
# 6 minutes), then reused while the installed version stays the same.
set -euo pipefail
cd "$(dirname "$0")/.."
root=$PWD
jobs="${METAADAPT_JOBS:-2}"
mode="${1:-}"

case "$mode" in
asan)
  cmake --preset asan > /dev/null
  cmake --build build/asan -j "$jobs"
  # halt_on_error: a report ends the process with an error, so ctest sees
  # it (UBSan alone would print and go on). Child servers inherit these.
  export ASAN_OPTIONS="detect_leaks=1:abort_on_error=0:halt_on_error=1:strict_string_checks=1:detect_stack_use_after_return=1"
  export UBSAN_OPTIONS="halt_on_error=1:print_stacktrace=1"
  # The fuzz regression tests replay inputs through the same code; the
  # benchmarks' smoke runs measure nothing under a sanitizer, but still run.
  exec ctest --test-dir build/asan -j "$jobs" --output-on-failure --timeout 1800
  ;;
tsan)
  ;;
*)
  echo "usage: deploy/sanitize.sh asan|tsan" >&2
  exit 2
  ;;
esac

version=$(dpkg-query -W -f='${Version}' libabsl-dev)
absl="$root/build/tsan-absl"
prefix="$absl/prefix-$version"
if [ ! -f "$prefix/.complete" ]; then
  rm -rf "$absl"
  mkdir -p "$absl/apt/lists/partial" "$absl/apt/parts"
  # deb-src entries for the machine's own Debian sources.
  if [ -f /etc/apt/sources.list.d/debian.sources ]; then
    sed 's/^Types:.*/Types: deb-src/' /etc/apt/sources.list.d/debian.sources > "$absl/apt/parts/debian-src.sources"
  else
    grep -h '^deb ' /etc/apt/sources.list | sed 's/^deb /deb-src /' > "$absl/apt/parts/debian-src.list"
  fi
  apt_opts=(-o Dir::Etc::SourceList=/dev/null -o "Dir::Etc::SourceParts=$absl/apt/parts"
            -o "Dir::State::Lists=$absl/apt/lists" -o Debug::NoLocking=1)
  apt-get "${apt_opts[@]}" -qq update
  (cd "$absl" && apt-get "${apt_opts[@]}" -qq source --download-only "abseil=$version" &&
   dpkg-source -x --no-check abseil_*.dsc src > /dev/null)
  # As Debian builds its shared libraries (debian/rules), plus the sanitizer.
  cmake -S "$absl/src" -B "$absl/build" -DCMAKE_BUILD_TYPE=RelWithDebInfo -DCMAKE_CXX_STANDARD=17 \
    -DBUILD_SHARED_LIBS=ON -DCMAKE_CXX_FLAGS="-fsanitize=thread" \
    -DCMAKE_SHARED_LINKER_FLAGS="-fsanitize=thread" -DCMAKE_INSTALL_PREFIX="$prefix" > /dev/null
  cmake --build "$absl/build" -j "$jobs" > "$absl/build.log"
  cmake --install "$absl/build" > /dev/null
  # The same sonames as the installed package's, or the loader would not
  # take them in its place.
  soname=$(readelf -d "$prefix"/lib/libabsl_synchronization.so | sed -n 's/.*SONAME.*\[\(.*\)\]/\1/p')
  if [ ! -e "/usr/lib/$(gcc -print-multiarch)/$soname" ]; then
    echo "the rebuilt Abseil's soname $soname is not the installed one's" >&2
    exit 1
  fi
  touch "$prefix/.complete"
fi

tests=(sqlite_test schema_test store_test record_session_test server_test training_jobs_test
       tables_test reactors_test jobs_core_test checkpoint_test)
cmake --preset tsan > /dev/null
cmake --build build/tsan -j "$jobs" --target "${tests[@]}"
export LD_LIBRARY_PATH="$prefix/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
# Any report fails the test; tests/sanitizers/tsan.supp lists what is suppressed and why.
export TSAN_OPTIONS="halt_on_error=1:second_deadlock_stack=1:history_size=4:suppressions=$root/tests/sanitizers/tsan.supp"
# The set-up itself: a lock must be seen, a race must be found.
check=build/tsan/tsan_selfcheck
g++ -std=c++20 -O1 -g -fsanitize=thread -U__SANITIZE_THREAD__ -D_GLIBCXX_TSAN=1 \
  tests/sanitizers/tsan_selfcheck.cc -o "$check" $(pkg-config --cflags --libs absl_synchronization)
if ! "$check" locked > /dev/null; then
  echo "ThreadSanitizer set-up: a counter guarded by absl::Mutex reported a race; absl is not the instrumented one" >&2
  exit 1
fi
if TSAN_OPTIONS="halt_on_error=1" "$check" unlocked > /dev/null 2>&1; then
  echo "ThreadSanitizer set-up: an unguarded counter reported no race" >&2
  exit 1
fi
echo "ThreadSanitizer set-up: absl::Mutex is seen, and a race is found"

failed=()
for t in "${tests[@]}"; do
  echo "== $t"
  # Bounded like ctest's runs (tests/CMakeLists.txt: 300 s a test; these
  # binaries run their tests in one process, about 5 to 20 times slower).
  if ! (cd build/tsan/tests/server && timeout 900 "./$t" --gtest_brief=1); then failed+=("$t"); fi
done
if [ ${#failed[@]} -gt 0 ]; then
  echo "ThreadSanitizer: failed: ${failed[*]}" >&2
  exit 1
fi
echo "ThreadSanitizer: ${#tests[@]} test binaries clean"
