# Tests against a real server on loopback (see tests/CMakeLists.txt: labels).
set(METAADAPT_TEST_LABEL integration)

# Integration tests: the real metaadapt-server binary on 127.0.0.1 (port 0)
# with a temporary SQLite file, real clients.
metaadapt_test(bad_input_test SOURCES bad_input_test.cc
  LIBS metaadapt::client_lib metaadapt::proto)
add_dependencies(bad_input_test metaadapt-server)
metaadapt_test(record_test SOURCES record_test.cc
  LIBS metaadapt::client_lib metaadapt::proto metaadapt::health_proto metaadapt::reflection_proto
  metaadapt::reflection_v1_proto)
add_dependencies(record_test metaadapt-server)
metaadapt_test(spool_test SOURCES spool_test.cc LIBS metaadapt::client_lib metaadapt::proto)
add_dependencies(spool_test metaadapt-server)
metaadapt_test(training_test SOURCES training_test.cc LIBS metaadapt::client_lib metaadapt::proto)
add_dependencies(training_test metaadapt-server)
metaadapt_test(world_model_integration_test SOURCES world_model_test.cc
  LIBS metaadapt::client_lib metaadapt::proto metaadapt::server_lib)
add_dependencies(world_model_integration_test metaadapt-server)
metaadapt_test(server_lifecycle_test SOURCES server_lifecycle_test.cc
  LIBS metaadapt::client_lib metaadapt::proto metaadapt::health_proto)
add_dependencies(server_lifecycle_test metaadapt-server metaadapt-ctl)
target_compile_definitions(server_lifecycle_test PRIVATE
  METAADAPT_CTL_BINARY="$<TARGET_FILE:metaadapt-ctl>")
if(METAADAPT_BUILD_SIM)
  add_dependencies(server_lifecycle_test metaadapt-sim)
  target_compile_definitions(server_lifecycle_test PRIVATE
    METAADAPT_SIM_BINARY="$<TARGET_FILE:metaadapt-sim>")
endif()

# A Python client generated from proto/ with Debian's protoc and
# grpc_python_plugin, run by Debian's Python (python3-protobuf,
# python3-grpcio), against the real server.
find_program(METAADAPT_GRPC_PYTHON_PLUGIN grpc_python_plugin REQUIRED)
add_test(NAME python_stubs_test
  COMMAND /usr/bin/python3 ${CMAKE_CURRENT_SOURCE_DIR}/python_stubs_test.py
          ${Protobuf_PROTOC_EXECUTABLE} ${METAADAPT_GRPC_PYTHON_PLUGIN}
          ${PROJECT_SOURCE_DIR}/proto $<TARGET_FILE:metaadapt-server>)
set_tests_properties(python_stubs_test PROPERTIES TIMEOUT 120 LABELS integration)

# TLS and mutual TLS on the real server, with certificates made by openssl
# at test time, and the certificate swapped on SIGHUP.
metaadapt_test(tls_test SOURCES tls_test.cc LIBS metaadapt::client_lib metaadapt::proto)
add_dependencies(tls_test metaadapt-server metaadapt-ctl)
target_compile_definitions(tls_test PRIVATE METAADAPT_CTL_BINARY="$<TARGET_FILE:metaadapt-ctl>")

# Bearer tokens and roles on a TLS server: every rule with its status.
metaadapt_test(auth_test SOURCES auth_test.cc
  LIBS metaadapt::client_lib metaadapt::proto metaadapt::health_proto)
add_dependencies(auth_test metaadapt-server)

# Tokens bound to a task: every RPC under every role, aimed at another task.
metaadapt_test(task_binding_test SOURCES task_binding_test.cc LIBS metaadapt::client_lib metaadapt::proto)
add_dependencies(task_binding_test metaadapt-server)

# The robot client: time sync, log parsing, and a synthetic run replayed
# through metaadapt-robot to a TLS server with a robot token.
metaadapt_test(robot_test SOURCES robot_test.cc LIBS metaadapt::robot metaadapt::proto)
add_dependencies(robot_test metaadapt-server metaadapt-robot)
target_compile_definitions(robot_test PRIVATE METAADAPT_ROBOT_BINARY="$<TARGET_FILE:metaadapt-robot>")

# The operator runbook (docs/operations.md), run with the real grpcurl
# (installed by deploy/install_deps.sh into build/tools/bin) against a real
# server; each command's output is compared with the page's (runbook_test.py).
if(METAADAPT_BUILD_SIM)  # the runbook records with the simulator
  find_program(METAADAPT_GRPCURL grpcurl HINTS ${PROJECT_SOURCE_DIR}/build/tools/bin)
  if(NOT METAADAPT_GRPCURL)
    set(METAADAPT_GRPCURL ${PROJECT_SOURCE_DIR}/build/tools/bin/grpcurl)
  endif()
  add_test(NAME runbook_test
    COMMAND /usr/bin/python3 ${CMAKE_CURRENT_SOURCE_DIR}/runbook_test.py --grpcurl=${METAADAPT_GRPCURL}
            --server=$<TARGET_FILE:metaadapt-server> --bin_dir=$<TARGET_FILE_DIR:metaadapt-sim>
            --bin_dir=$<TARGET_FILE_DIR:metaadapt-ctl> --runbook=${PROJECT_SOURCE_DIR}/docs/operations.md)
  set_tests_properties(runbook_test PROPERTIES TIMEOUT 300 LABELS integration)
endif()

metaadapt_test(metrics_test SOURCES metrics_test.cc LIBS metaadapt::client_lib metaadapt::proto PkgConfig::HTTPLIB)
add_dependencies(metrics_test metaadapt-server)
metaadapt_test(backup_test SOURCES backup_test.cc LIBS metaadapt::client_lib metaadapt::proto metaadapt::sqlite)
add_dependencies(backup_test metaadapt-server)
# 20 SIGKILLs during concurrent ingest (METAADAPT_CRASH_KILLS=200 for the
# documented long run).
metaadapt_test(crash_test SOURCES crash_test.cc LIBS metaadapt::client_lib metaadapt::proto metaadapt::sqlite)
add_dependencies(crash_test metaadapt-server)

# deploy/: the systemd unit (systemd-analyze verify and security), the
# Kubernetes manifests and the container file, against the built server.
add_test(NAME deploy_test
  COMMAND /usr/bin/python3 ${CMAKE_CURRENT_SOURCE_DIR}/deploy_test.py ${PROJECT_SOURCE_DIR} $<TARGET_FILE:metaadapt-server>)
set_tests_properties(deploy_test PROPERTIES TIMEOUT 120 LABELS unit)
metaadapt_test(limits_test SOURCES limits_test.cc LIBS metaadapt::client_lib metaadapt::proto)
add_dependencies(limits_test metaadapt-server)

# The portable export folder between two real servers (metaadapt-ctl
# export / import): byte-identical round trip, resume, refusals.
metaadapt_test(dataset_folder_test SOURCES dataset_folder_test.cc
  LIBS metaadapt::client_lib metaadapt::proto ${OpenCV_LIBS})
add_dependencies(dataset_folder_test metaadapt-server)

# A database on a small tmpfs that fills up, then is remounted read-only
# (needs root to mount; skipped, saying so, elsewhere).
metaadapt_test(disk_test SOURCES disk_test.cc
  LIBS metaadapt::client_lib metaadapt::proto metaadapt::health_proto metaadapt::sqlite ${OpenCV_LIBS})
add_dependencies(disk_test metaadapt-server)
