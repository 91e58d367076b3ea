# Code both server and clients link, in three parts so that a library takes
# only what it needs: the learning core links the base alone (no gRPC, no
# OpenCV).

# Status helpers, stable hash, logging, thread pool: Abseil only.
add_library(metaadapt_base STATIC
  hash.cc
  histogram.cc
  log.cc
  status.cc
  thread_pool.cc
)
add_library(metaadapt::base ALIAS metaadapt_base)
target_include_directories(metaadapt_base PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(metaadapt_base
  PUBLIC absl::status absl::statusor absl::strings absl::synchronization Threads::Threads
  PRIVATE metaadapt::warnings)

# The learning core (policy, importance weights, adaptation).
add_subdirectory(learning)
# The world model (VAE and MDN-RNN, their layers and training).
add_subdirectory(world_model)
# The Python extension's build (client/python) stops here: the model code
# needs neither gRPC nor the observation codecs.
if(METAADAPT_MODEL_ONLY)
  return()
endif()

# The SQLite layer (sqlite.h, file_lock.h, backup.h): the server's store and
# the robot client's spool both stand on it.
add_subdirectory(sqlite)

# absl::Status <-> grpc::Status.
add_library(metaadapt_grpc_status STATIC grpc_status.cc)
add_library(metaadapt::grpc_status ALIAS metaadapt_grpc_status)
target_link_libraries(metaadapt_grpc_status PUBLIC metaadapt::base gRPC::grpc++ PRIVATE metaadapt::warnings)

# Observation codecs: images (OpenCV, libspng) and feature vectors of the
# v1 messages.
add_library(metaadapt_observation STATIC observation.cc)
add_library(metaadapt::observation ALIAS metaadapt_observation)
target_link_libraries(metaadapt_observation
  PUBLIC metaadapt::base metaadapt::proto opencv_core opencv_imgproc opencv_imgcodecs
  PRIVATE PkgConfig::SPNG metaadapt::warnings)

# All of it, for the server and the clients.
add_library(metaadapt_common INTERFACE)
add_library(metaadapt::common ALIAS metaadapt_common)
target_link_libraries(metaadapt_common
  INTERFACE metaadapt::base metaadapt::grpc_status metaadapt::observation Eigen3::Eigen)
