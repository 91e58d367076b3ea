add_library(metaadapt_server_lib STATIC
  server.cc
  jobs/dataset.cc
  jobs/job_manager.cc
  jobs/policy_store.cc
  jobs/state_cache.cc
  jobs/training_jobs.cc
  jobs/weights_report.cc
  jobs/world_model_jobs.cc
  jobs/world_model_store.cc
  security/tls.cc
  security/tokens.cc
  service/access.cc
  service/demonstration_service.cc
  service/episode_registry.cc
  service/record_session.cc
  service/auth_service.cc
  service/metrics_http.cc
  service/model_service.cc
  service/ops_service.cc
  service/reflection_service.cc
  service/rpc_metrics.cc
  service/training_service.cc
  storage/job_table.cc
  storage/labelled_steps.cc
  storage/policy_table.cc
  storage/schema.cc
  storage/step_state_table.cc
  storage/store.cc
  storage/token_table.cc
  storage/world_model_table.cc
)
add_library(metaadapt::server_lib ALIAS metaadapt_server_lib)
target_include_directories(metaadapt_server_lib PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(metaadapt_server_lib
  PUBLIC metaadapt::common metaadapt::learning metaadapt::world_model metaadapt::proto metaadapt::health_proto gRPC::grpc++
         metaadapt::reflection_proto metaadapt::reflection_v1_proto metaadapt::descriptor_set metaadapt::sqlite SQLite::SQLite3 OpenSSL::SSL OpenSSL::Crypto PkgConfig::HTTPLIB absl::synchronization absl::flat_hash_map
         absl::flat_hash_set absl::time Threads::Threads
  PRIVATE metaadapt::warnings)

add_executable(metaadapt-server main.cc)
target_link_libraries(metaadapt-server PRIVATE metaadapt::server_lib absl::flags absl::flags_parse
                      absl::flags_usage absl::flags_config metaadapt::warnings)
install(TARGETS metaadapt-server RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})
