# Shared test support: status matchers, the real server as a child process,
# a loopback TCP proxy that can cut connections, and a SQLite VFS that can
# hold the database file's flush.
add_library(metaadapt_testing STATIC server_process.cc tcp_proxy.cc sync_gate_vfs.cc)
add_library(metaadapt::testing ALIAS metaadapt_testing)
target_include_directories(metaadapt_testing PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(metaadapt_testing PUBLIC gRPC::grpc++ absl::status absl::statusor absl::strings
                      absl::synchronization absl::time GTest::gmock SQLite::SQLite3 Threads::Threads)
# Where tests find the binaries they start.
target_compile_definitions(metaadapt_testing PUBLIC
  METAADAPT_SERVER_BINARY="$<TARGET_FILE:metaadapt-server>")
