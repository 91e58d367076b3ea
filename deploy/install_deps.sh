#!/usr/bin/env bash
# Installs the Debian packages metaadapt builds against, but only those that
# are missing, so that a machine that has them all is left untouched; and
# grpcurl, pinned, from the Go module proxy.
set -euo pipefail

packages=(
  build-essential cmake pkg-config
  libgrpc++-dev protobuf-compiler-grpc libprotobuf-dev protobuf-compiler grpc-proto
  libeigen3-dev libopencv-dev libabsl-dev libsqlite3-dev sqlite3 libspng-dev libssl-dev openssl
  libgtest-dev libgmock-dev libbenchmark-dev libcpp-httplib-dev nlohmann-json3-dev
  clang-14 libclang-rt-14-dev libasan8 libubsan1 libtsan2
  python3-matplotlib
  python3-protobuf python3-grpcio python3-prometheus-client python3-yaml binutils
  dpkg-dev
)

# METAADAPT_DEPS=server: only what building metaadapt-server needs (the
# container's build stage): no test, fuzz, benchmark or plotting packages.
if [ "${METAADAPT_DEPS:-all}" = server ]; then
  packages=(
    build-essential cmake pkg-config
    libgrpc++-dev protobuf-compiler-grpc libprotobuf-dev protobuf-compiler grpc-proto
    libeigen3-dev libopencv-dev libabsl-dev libsqlite3-dev libspng-dev libssl-dev
    libcpp-httplib-dev nlohmann-json3-dev
  )
fi

missing=()
for p in "${packages[@]}"; do
  if ! dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed"; then
    missing+=("$p")
  fi
done

if [ ${#missing[@]} -eq 0 ]; then
  echo "install_deps: all ${#packages[@]} packages present"
else
  echo "install_deps: installing ${missing[*]}"
  sudo_cmd=()
  if [ "$(id -u)" -ne 0 ]; then sudo_cmd=(sudo); fi
  export DEBIAN_FRONTEND=noninteractive
  "${sudo_cmd[@]}" apt-get update -qq || true
  "${sudo_cmd[@]}" apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi

# What the sanitizer stages link against, checked by linking and running a
# one-line program with each, so that a machine without a runtime fails here,
# in the first minute, naming the package, and not half an hour later in
# deploy/fuzz.sh or deploy/sanitize.sh. clang-14 on its own (as apt installs
# it with --no-install-recommends) has no sanitizer or libFuzzer runtime.
if [ "${METAADAPT_DEPS:-all}" != server ]; then
  check_dir="$(mktemp -d)"
  trap 'rm -rf "$check_dir"' EXIT
  printf 'int main() { return 0; }\n' > "$check_dir/main.cc"
  printf '#include <cstddef>\n#include <cstdint>\nextern "C" int LLVMFuzzerTestOneInput(const uint8_t*, size_t) { return 0; }\n' \
    > "$check_dir/fuzz.cc"
  # name | package that provides it | compiler and flags | source | how to run it
  checks=(
    "libFuzzer with ASan and UBSan (deploy/fuzz.sh)|libclang-rt-14-dev|clang++-14 -fsanitize=fuzzer,address,undefined|fuzz.cc|-runs=1"
    "ThreadSanitizer (deploy/sanitize.sh tsan)|libtsan2|g++ -fsanitize=thread|main.cc|"
    "AddressSanitizer and UBSan (deploy/sanitize.sh asan)|libasan8 libubsan1|g++ -fsanitize=address,undefined|main.cc|"
  )
  failed=0
  for c in "${checks[@]}"; do
    IFS='|' read -r what package compile source run_args <<< "$c"
    read -r -a cmd <<< "$compile"
    if ! "${cmd[@]}" "$check_dir/$source" -o "$check_dir/a.out" > "$check_dir/log" 2>&1; then
      echo "install_deps: $what: '$compile' does not link (is $package installed?):" >&2
      head -n 5 "$check_dir/log" | sed 's/^/  /' >&2
      failed=1
    elif ! "$check_dir/a.out" $run_args > "$check_dir/log" 2>&1; then
      echo "install_deps: $what: a program built with '$compile' does not run:" >&2
      tail -n 5 "$check_dir/log" | sed 's/^/  /' >&2
      failed=1
    fi
  done
  if [ "$failed" -ne 0 ]; then exit 1; fi
  echo "install_deps: sanitizer runtimes link and run (libFuzzer+ASan+UBSan on clang-14, TSan and ASan+UBSan on gcc)"
fi

# grpcurl, the tool operators use (the runbook test runs it): not a Debian
# package, so pinned from the Go module proxy into the build's tools folder,
# and skipped when it is there.
GRPCURL_VERSION=v1.9.3
repo="$(cd "$(dirname "$0")/.." && pwd)"
tools="${METAADAPT_TOOLS_DIR:-$repo/build/tools}"
if [ -n "${METAADAPT_SKIP_GRPCURL:-}" ]; then
  echo "install_deps: grpcurl skipped (METAADAPT_SKIP_GRPCURL)"
elif [ -x "$tools/bin/grpcurl" ]; then
  echo "install_deps: grpcurl present ($tools/bin/grpcurl)"
else
  go_cmd="$(command -v go || true)"
  if [ -z "$go_cmd" ] && [ -x /usr/local/go/bin/go ]; then go_cmd=/usr/local/go/bin/go; fi
  if [ -z "$go_cmd" ]; then
    echo "install_deps: grpcurl needs Go to install (go install github.com/fullstorydev/grpcurl/cmd/grpcurl@$GRPCURL_VERSION)" >&2
    exit 1
  fi
  echo "install_deps: go install grpcurl@$GRPCURL_VERSION into $tools/bin"
  GOBIN="$tools/bin" GOFLAGS=-mod=mod "$go_cmd" install "github.com/fullstorydev/grpcurl/cmd/grpcurl@$GRPCURL_VERSION"
fi
