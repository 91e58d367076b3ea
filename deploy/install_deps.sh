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
  clang-14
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
