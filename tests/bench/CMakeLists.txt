# Benchmarks: executables that print their figures, their baselines measured
# in the same run, and the ratios. Not ctest tests (timing is not a pass or
# fail condition on shared machines); each is smoke-run once by ctest with a
# tiny workload so that it keeps building and running (label bench).
set_property(DIRECTORY PROPERTY LABELS bench)
add_executable(ingest_bench ingest_bench.cc)
target_link_libraries(ingest_bench PRIVATE metaadapt::client_lib metaadapt::server_lib
                      metaadapt::testing metaadapt::warnings)
add_dependencies(ingest_bench metaadapt-server)
add_test(NAME ingest_bench_smoke COMMAND ingest_bench --reps=1 --frames=400)

# The server's resident memory around a burst of large frames, with and
# without handing free memory back after the streams close.
add_executable(memory_bench memory_bench.cc)
target_link_libraries(memory_bench PRIVATE metaadapt::client_lib metaadapt::testing metaadapt::warnings)
add_dependencies(memory_bench metaadapt-server)
add_test(NAME memory_bench_smoke COMMAND memory_bench --writers=2 --frames=2 --frame_mib=1)

# The C++ Recorder's committed frames per second on a given server: the
# baseline of the Python Recorder's (client/python/bench/recorder_bench.py
# runs both against one server).
add_executable(recorder_rate recorder_rate.cc)
target_link_libraries(recorder_rate PRIVATE metaadapt::client_lib absl::flags absl::flags_parse
                      metaadapt::warnings)

# V training throughput and the agent's per-frame latency, with the PyTorch
# CPU baseline (vae_torch_bench.py, run as a subprocess) in the same run.
add_executable(vae_bench vae_bench.cc)
target_link_libraries(vae_bench PRIVATE metaadapt::world_model metaadapt::client_lib
                      metaadapt::warnings)
target_compile_definitions(vae_bench PRIVATE METAADAPT_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
add_test(NAME vae_bench_smoke COMMAND vae_bench --smoke)
set_tests_properties(vae_bench_smoke PROPERTIES TIMEOUT 120)

# The adaptation engine against the PyTorch reference (adapt_torch_bench.py).
add_executable(adapt_bench adapt_bench.cc)
target_link_libraries(adapt_bench PRIVATE metaadapt::learning metaadapt::warnings)
# Where it finds its PyTorch baseline script (tests/bench/adapt_torch_bench.py).
target_compile_definitions(adapt_bench PRIVATE METAADAPT_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
add_test(NAME adapt_bench_smoke COMMAND adapt_bench --smoke)
set_tests_properties(adapt_bench_smoke PROPERTIES TIMEOUT 60)

if(METAADAPT_BUILD_SIM)
  # The simulator's steps per second with rendering and observations, on
  # one core.
  add_executable(sim_bench sim_bench.cc)
  target_link_libraries(sim_bench PRIVATE metaadapt::sim metaadapt::warnings)
endif()

# The robot client: drive mode's frame-to-action latency against the Agent
# alone, and how many 30 fps robots one TLS server keeps up with against
# its unpaced capacity.
add_executable(robot_bench robot_bench.cc)
target_link_libraries(robot_bench PRIVATE metaadapt::robot metaadapt::testing metaadapt::warnings)
add_dependencies(robot_bench metaadapt-server)
add_test(NAME robot_bench_smoke COMMAND robot_bench --smoke)
set_tests_properties(robot_bench_smoke PROPERTIES TIMEOUT 120)

# Load: 16 simulator-like clients for 60 s with readers and an Adapt job
# running, against the clients alone in the same run (p50/p99 ack latency,
# server memory). The smoke run checks correctness only: no error, every
# step stored once, the job still running.
add_executable(load_bench load_bench.cc)
target_link_libraries(load_bench PRIVATE metaadapt::client_lib metaadapt::testing metaadapt::warnings)
add_dependencies(load_bench metaadapt-server)
add_test(NAME load_bench_smoke COMMAND load_bench --clients=4 --seconds=4 --check)
set_tests_properties(load_bench_smoke PROPERTIES TIMEOUT 180)

# Checkpoints on the Store's own thread against SQLite's automatic
# checkpoint inside a commit (the baseline), in the same run: the ack
# latency of 16 simulator-like clients, optionally with a slow disk flush.
add_executable(checkpoint_bench checkpoint_bench.cc)
target_link_libraries(checkpoint_bench PRIVATE metaadapt::client_lib metaadapt::server_lib
                      metaadapt::testing metaadapt::warnings)
add_test(NAME checkpoint_bench_smoke COMMAND checkpoint_bench --seconds=1 --clients=2 --reps=1 --sync_delay_ms=5)
set_tests_properties(checkpoint_bench_smoke PROPERTIES TIMEOUT 60)
