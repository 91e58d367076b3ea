# The learning core: softmax policy, importance weights (PAPER.md sections
# 2 to 5), optimisers, and a plain reference implementation for tests and
# benchmarks. Pure computation over Eigen buffers: no gRPC, no storage.
add_library(metaadapt_learning STATIC
  adapt.cc
  importance_weights.cc
  kernels.cc
  manifold.cc
  policy.cc
  reference.cc
  standardize.cc
)
add_library(metaadapt::learning ALIAS metaadapt_learning)
target_include_directories(metaadapt_learning PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(metaadapt_learning
  PUBLIC Eigen3::Eigen absl::status absl::statusor absl::strings absl::synchronization
         metaadapt::base
  PRIVATE metaadapt::warnings)
# The hot loops: contract a * b + c into FMAs where the instruction set has
# them (the AVX2 variant; ISO C++ mode turns contraction off by default).
set_source_files_properties(kernels.cc PROPERTIES COMPILE_OPTIONS "-ffp-contract=fast")
