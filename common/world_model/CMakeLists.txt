# The world model's neural-network layers (PAPER.md section 1): Conv2d,
# ConvTranspose2d, Dense, activations, LSTM with BPTT, the MDN and VAE
# losses, and the VAE's shape arithmetic; the VAE and MDN-RNN models, their
# training loops, preprocessing and the protobuf form (world_model.h).
# Eigen GEMMs, float32, threads from common/thread_pool.h. No storage.
add_library(metaadapt_world_model STATIC
  activation.cc
  architecture.cc
  conv.cc
  dense.cc
  gradient_check.cc
  losses.cc
  lstm.cc
  mdn_rnn.cc
  tensor.cc
  training.cc
  vae.cc
  world_model.cc
)
add_library(metaadapt::world_model ALIAS metaadapt_world_model)
target_include_directories(metaadapt_world_model PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(metaadapt_world_model
  PUBLIC metaadapt::learning metaadapt::base metaadapt::proto_messages opencv_core opencv_imgproc Eigen3::Eigen absl::status absl::statusor absl::strings
  PRIVATE metaadapt::warnings)
