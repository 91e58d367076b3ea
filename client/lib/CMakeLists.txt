# The V+M+C agent alone: the model code and the messages, no gRPC (the
# Python extension, client/python, links it).
add_library(metaadapt_agent STATIC agent.cc)
add_library(metaadapt::agent ALIAS metaadapt_agent)
target_include_directories(metaadapt_agent PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(metaadapt_agent
  PUBLIC metaadapt::world_model metaadapt::learning metaadapt::proto_messages opencv_core
  PRIVATE metaadapt::warnings)
if(METAADAPT_MODEL_ONLY)
  return()
endif()

# The client library: recorder (resumable Record stream, optionally
# spooled on disk), the model fetchers, synthetic scenes; and the agent.
add_library(metaadapt_client_lib STATIC
  channel.cc
  client.cc
  dataset_folder.cc
  models.cc
  recorder.cc
  spool.cc
  synthetic.cc
)
add_library(metaadapt::client_lib ALIAS metaadapt_client_lib)
target_include_directories(metaadapt_client_lib PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(metaadapt_client_lib
  PUBLIC metaadapt::agent metaadapt::common metaadapt::proto metaadapt::world_model metaadapt::learning metaadapt::sqlite gRPC::grpc++ absl::synchronization absl::time
         absl::flat_hash_map Threads::Threads
  PRIVATE nlohmann_json::nlohmann_json metaadapt::warnings)

# The TLS and token flags of every client binary (channel_flags.h).
add_library(metaadapt_channel_flags STATIC channel_flags.cc)
add_library(metaadapt::channel_flags ALIAS metaadapt_channel_flags)
target_link_libraries(metaadapt_channel_flags PUBLIC metaadapt::client_lib absl::flags PRIVATE metaadapt::warnings)
