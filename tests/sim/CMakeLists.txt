# Tests of the car-racing simulator (client/sim), and its benchmark.
metaadapt_test(sim_test
  SOURCES
    car_test.cc
    env_test.cc
    expert_test.cc
    overrides_test.cc
    render_test.cc
    tasks_test.cc
    track_test.cc
  LIBS metaadapt::sim metaadapt::sim_cli)

# A trial recorded through the real server and read back.
metaadapt_test(sim_record_test SOURCES record_test.cc LIBS metaadapt::sim_cli metaadapt::client_lib
               LABEL integration)
add_dependencies(sim_record_test metaadapt-server)
metaadapt_test(sim_trial_test SOURCES trial_test.cc LIBS metaadapt::sim_cli metaadapt::client_lib)
metaadapt_test(sim_trial_server_test SOURCES trial_server_test.cc LIBS metaadapt::sim_cli metaadapt::client_lib
               LABEL integration)
add_dependencies(sim_trial_server_test metaadapt-server)

# The experiment runner: config validation (no server), and the tiny scale
# end to end (the metaadapt-sim binary against the real server).
metaadapt_test(experiment_test SOURCES experiment_test.cc LIBS metaadapt::experiment)
target_compile_definitions(experiment_test PRIVATE
  METAADAPT_EXPERIMENTS_DIR="${PROJECT_SOURCE_DIR}/client/sim/experiments"
  METAADAPT_TINY_CONFIG="${PROJECT_SOURCE_DIR}/client/sim/experiments/tiny.textproto")
metaadapt_test(experiment_run_test SOURCES experiment_run_test.cc LIBS metaadapt::experiment LABEL integration)
add_dependencies(experiment_run_test metaadapt-server metaadapt-sim)
target_compile_definitions(experiment_run_test PRIVATE
  METAADAPT_SIM_BINARY="$<TARGET_FILE:metaadapt-sim>"
  METAADAPT_EXPERIMENTS_DIR="${PROJECT_SOURCE_DIR}/client/sim/experiments"
  METAADAPT_TINY_CONFIG="${PROJECT_SOURCE_DIR}/client/sim/experiments/tiny.textproto")
