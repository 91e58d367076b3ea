# The car-racing simulator: tracks, car physics, rendering, the
# privileged expert, the override supervisor and the rollout loop, plus the
# metaadapt-sim command-line client.

include(GNUInstallDirs)

set(METAADAPT_SIM_TASKS_INSTALL_DIR ${CMAKE_INSTALL_FULL_DATADIR}/metaadapt/sim)

add_library(metaadapt_sim_lib STATIC
  sim_config.proto
  car.cc
  env.cc
  expert.cc
  overrides.cc
  random.cc
  render.cc
  rollout.cc
  tasks.cc
  track.cc
)
add_library(metaadapt::sim ALIAS metaadapt_sim_lib)
protobuf_generate(TARGET metaadapt_sim_lib LANGUAGE cpp
  IMPORT_DIRS ${CMAKE_CURRENT_SOURCE_DIR}
  PROTOC_OUT_DIR ${CMAKE_CURRENT_BINARY_DIR})
target_include_directories(metaadapt_sim_lib PUBLIC
  ${PROJECT_SOURCE_DIR}
  ${CMAKE_CURRENT_BINARY_DIR})
target_link_libraries(metaadapt_sim_lib
  PUBLIC
    opencv_core opencv_imgproc opencv_imgcodecs
    Eigen3::Eigen
    absl::status absl::statusor absl::strings absl::str_format absl::span
    protobuf::libprotobuf
  PRIVATE
    metaadapt::warnings)
# The default task file: the installed copy if present, else this tree's.
target_compile_definitions(metaadapt_sim_lib PRIVATE
  METAADAPT_SIM_TASKS_SOURCE_PATH="${CMAKE_CURRENT_SOURCE_DIR}/tasks.textproto"
  METAADAPT_SIM_TASKS_INSTALL_PATH="${METAADAPT_SIM_TASKS_INSTALL_DIR}/tasks.textproto")

# The command-line client's logic (subcommands, scripted drivers), so that
# tests and other binaries can call it; main.cc only parses flags.
add_library(metaadapt_sim_cli STATIC
  cli.cc
  drivers.cc
  policy_driver.cc
  record.cc
)
add_library(metaadapt::sim_cli ALIAS metaadapt_sim_cli)
target_link_libraries(metaadapt_sim_cli
  PUBLIC metaadapt::sim metaadapt::client_lib absl::strings absl::str_format absl::time
  PRIVATE metaadapt::warnings)

# The experiment runner: the paper's protocol against a running
# server, the simulator behind the Simulator interface.
add_library(metaadapt_experiment STATIC
  experiment.proto
  experiment.cc
  gym_simulator.cc
  simulator.cc
)
add_library(metaadapt::experiment ALIAS metaadapt_experiment)
protobuf_generate(TARGET metaadapt_experiment LANGUAGE cpp
  IMPORT_DIRS ${CMAKE_CURRENT_SOURCE_DIR} ${PROJECT_SOURCE_DIR}/proto
  PROTOC_OUT_DIR ${CMAKE_CURRENT_BINARY_DIR})
target_include_directories(metaadapt_experiment PUBLIC ${PROJECT_SOURCE_DIR} ${CMAKE_CURRENT_BINARY_DIR})
target_link_libraries(metaadapt_experiment
  PUBLIC metaadapt::sim_cli metaadapt::proto protobuf::libprotobuf absl::strings absl::str_format absl::time
  PRIVATE metaadapt::warnings)
target_compile_definitions(metaadapt_experiment PRIVATE
  METAADAPT_EXPERIMENT_PLOTS_SOURCE_PATH="${CMAKE_CURRENT_SOURCE_DIR}/experiment_plots.py"
  METAADAPT_EXPERIMENT_PLOTS_INSTALL_PATH="${METAADAPT_SIM_TASKS_INSTALL_DIR}/experiment_plots.py")

add_executable(metaadapt-sim main.cc)
target_link_libraries(metaadapt-sim PRIVATE
  metaadapt::experiment metaadapt::sim_cli metaadapt::channel_flags absl::flags absl::flags_parse absl::flags_usage absl::flags_config
  metaadapt::warnings)

install(TARGETS metaadapt-sim RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})
install(FILES tasks.textproto experiment_plots.py DESTINATION ${METAADAPT_SIM_TASKS_INSTALL_DIR})
install(DIRECTORY experiments DESTINATION ${METAADAPT_SIM_TASKS_INSTALL_DIR})
