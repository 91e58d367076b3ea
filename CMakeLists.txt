cmake_minimum_required(VERSION 3.25)
project(metaadapt VERSION 0.1.0 LANGUAGES CXX)

# metaadapt: a gRPC training service for meta imitation learning with
# importance-weighted demonstrations. Every dependency is a Debian package,
# found here; nothing is vendored or downloaded (deploy/install_deps.sh).

set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()

option(METAADAPT_BUILD_TESTS "Build unit, integration tests and benchmarks" ON)
option(METAADAPT_BUILD_SIM "Build the car-racing simulator and its client" ON)
# Only the model code (messages, learning, world model, the Agent): what the
# Python package's extension links (client/python/CMakeLists.txt sets it).
# No gRPC, SQLite, codecs, server, clients or tests.
option(METAADAPT_MODEL_ONLY "Build only the model code the Python extension links" OFF)
# The world model's Eigen GEMMs run 2-3x faster with AVX2 and FMA than with
# the x86-64 baseline (SSE2) (tests/bench/vae_bench). x86-64-v3 (AVX2, FMA,
# Haswell and Zen onwards) is the default; "native" adds what the build
# machine has beyond it, "" builds for the baseline. Applied to every target
# alike, so that all code sees one Eigen ABI (alignment, vector sizes).
set(METAADAPT_MARCH "x86-64-v3" CACHE STRING "-march for every target (empty: the compiler's default)")
if(METAADAPT_MARCH)
  add_compile_options(-march=${METAADAPT_MARCH})
endif()

include(GNUInstallDirs)
find_package(Threads REQUIRED)
# Debian ships no protobuf CMake config: module mode.
find_package(Protobuf REQUIRED)
find_package(absl CONFIG REQUIRED)
find_package(Eigen3 3.4 CONFIG REQUIRED)
if(METAADAPT_MODEL_ONLY)
  find_package(OpenCV REQUIRED COMPONENTS core imgproc)
else()
  find_package(gRPC CONFIG REQUIRED)
  find_package(OpenCV REQUIRED COMPONENTS core imgproc imgcodecs)
  find_package(SQLite3 REQUIRED)
  # OpenSSL (Debian: libssl-dev): checking TLS certificates and keys, and
  # hashing tokens.
  find_package(OpenSSL REQUIRED)
  # libspng (Debian: libspng-dev) ships a pkg-config file, no CMake package.
  find_package(PkgConfig REQUIRED)
  pkg_check_modules(SPNG REQUIRED IMPORTED_TARGET spng)
  # The Prometheus endpoint's HTTP server (libcpp-httplib-dev).
  pkg_check_modules(HTTPLIB REQUIRED IMPORTED_TARGET cpp-httplib)
  # JSON of the portable export folder (nlohmann-json3-dev, header only).
  find_package(nlohmann_json 3.10 REQUIRED)
endif()

# Warnings for the project's own targets only (generated code is exempt).
add_library(metaadapt_warnings INTERFACE)
target_compile_options(metaadapt_warnings INTERFACE -Wall -Wextra -Wno-unused-parameter)
add_library(metaadapt::warnings ALIAS metaadapt_warnings)

add_subdirectory(proto)
add_subdirectory(common)
if(METAADAPT_MODEL_ONLY)
  add_subdirectory(client/lib)
  return()
endif()
add_subdirectory(server)
add_subdirectory(client)

if(METAADAPT_BUILD_TESTS)
  enable_testing()
  find_package(GTest REQUIRED)
  find_package(benchmark REQUIRED)
  add_subdirectory(tests)
endif()
