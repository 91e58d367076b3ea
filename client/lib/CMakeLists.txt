# The client library: recorder (resumable Record stream, optionally
# spooled on disk), the V+M+C agent
# and the model fetchers, synthetic scenes.
add_library(metaadapt_client_lib STATIC
  agent.cc
  channel.cc
  dataset_folder.cc
  recorder.cc
  spool.cc
  synthetic.cc
)
add_library(metaadapt::client_lib ALIAS metaadapt_client_lib)
target_include_directories(metaadapt_client_lib PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(metaadapt_client_lib
  PUBLIC metaadapt::common metaadapt::proto metaadapt::world_model metaadapt::learning metaadapt::sqlite gRPC::grpc++ absl::synchronization absl::time
         absl::flat_hash_map Threads::Threads
  PRIVATE nlohmann_json::nlohmann_json metaadapt::warnings)
