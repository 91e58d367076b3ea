# Code both server and clients link.
add_library(metaadapt_common STATIC
  hash.cc
  log.cc
  observation.cc
  status.cc
  thread_pool.cc
)
add_library(metaadapt::common ALIAS metaadapt_common)
target_include_directories(metaadapt_common PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(metaadapt_common
  PUBLIC metaadapt::proto gRPC::grpc++ absl::status absl::statusor absl::strings absl::synchronization Threads::Threads
         opencv_core opencv_imgproc opencv_imgcodecs Eigen3::Eigen
  PRIVATE PkgConfig::SPNG metaadapt::warnings)

# The learning core (policy, importance weights, world model).
if(EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/learning/CMakeLists.txt)
  add_subdirectory(learning)
endif()

# The world model's neural-network layers (VAE and MDN-RNN building blocks).
if(EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/world_model/CMakeLists.txt)
  add_subdirectory(world_model)
endif()
