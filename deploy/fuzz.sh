#!/usr/bin/env bash
# Fuzzing with libFuzzer (Debian's clang-14): builds the fuzz targets of
# tests/fuzz/ with address and undefined-behaviour sanitizers into
# build/fuzz (the "fuzz" preset).
#
#   deploy/fuzz.sh            replay the kept inputs, then fuzz each target
#                             for METAADAPT_FUZZ_RUNS inputs (20000) from a
#                             fixed seed: what deploy/test.sh runs
#   deploy/fuzz.sh SECONDS    fuzz each target for SECONDS (the documented
#                             long run: 3600), with a random seed
#
# A crash leaves its input in build/fuzz/tests/fuzz/artifacts/; new inputs
# go to build/fuzz/tests/fuzz/corpus_work/<target>/. A crash, once fixed,
# is kept in tests/fuzz/corpus/<target>/, which every build replays.
set -euo pipefail
cd "$(dirname "$0")/.."
targets=(image_fuzz weights_blob_fuzz world_model_fuzz record_session_fuzz)
cmake --preset fuzz > /dev/null
cmake --build build/fuzz -j "${METAADAPT_JOBS:-2}" --target "${targets[@]}"
if [ $# -eq 0 ]; then
  # One target at a time: two libFuzzer processes would share 2 cores.
  exec ctest --test-dir build/fuzz -R '_fuzz_(regression|short)$' --output-on-failure -j 1 --timeout 900
fi
seconds="$1"
dir=build/fuzz/tests/fuzz
for t in "${targets[@]}"; do
  echo "== $t, ${seconds} s"
  "$dir/$t" -max_total_time="$seconds" -timeout=10 -rss_limit_mb=2048 -print_final_stats=1 \
    -artifact_prefix="$dir/artifacts/$t-" "$dir/corpus_work/$t" "tests/fuzz/corpus/$t"
done
