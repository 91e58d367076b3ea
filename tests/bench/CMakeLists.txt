# Benchmarks: executables that print their figures, their baselines measured
# in the same run, and the ratios. Not ctest tests (timing is not a pass or
# fail condition on shared machines); each is smoke-run once by ctest with a
# tiny workload so that it keeps building and running.
add_executable(ingest_bench ingest_bench.cc)
target_link_libraries(ingest_bench PRIVATE metaadapt::client_lib metaadapt::server_lib
                      metaadapt::testing metaadapt::warnings)
add_dependencies(ingest_bench metaadapt-server)
add_test(NAME ingest_bench_smoke COMMAND ingest_bench --reps=1 --frames=400)
