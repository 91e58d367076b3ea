// The VAE's layer sizes (PAPER.md section 1, World Models): configurable,
// with a check that they compose.
//
//   encoder: input C x S x S -> conv (channels[i], k, stride) ReLU ... ->
//            features = C_last * h * w (2 x 2 x 256 = 1024 for 64x64x3)
//            -> Dense to mu and to logvar (latent each)
//   decoder: z -> Dense (decoder_dense) viewed as decoder_dense x 1 x 1 ->
//            deconv (channels[i], kernels[i], stride) ReLU ..., the last
//            sigmoid -> must give back the input shape exactly.
#ifndef METAADAPT_COMMON_WORLD_MODEL_ARCHITECTURE_H_
#define METAADAPT_COMMON_WORLD_MODEL_ARCHITECTURE_H_

#include <cstdint>
#include <vector>

#include "absl/status/statusor.h"
#include "common/world_model/tensor.h"

namespace metaadapt::world_model {

struct VaeArchitecture {
  Shape3 input{3, 64, 64};
  std::vector<int> encoder_channels{32, 64, 128, 256};
  int encoder_kernel = 4;
  int encoder_stride = 2;
  int latent = 32;
  int decoder_dense = 1024;
  std::vector<int> decoder_channels{128, 64, 32, 3};
  std::vector<int> decoder_kernels{5, 5, 6, 6};
  int decoder_stride = 2;
};

struct VaeShapes {
  std::vector<Shape3> encoder;  // the input, then each conv's output
  int64_t encoder_features = 0; // size of the last conv output, flattened
  std::vector<Shape3> decoder;  // decoder_dense x 1 x 1, then each deconv's output
};

// InvalidArgument if a size is < 1, a conv has no output, the decoder's
// lists differ in length, or the decoder does not end at the input shape.
absl::StatusOr<VaeShapes> ComputeVaeShapes(const VaeArchitecture& arch);

}  // namespace metaadapt::world_model

#endif  // METAADAPT_COMMON_WORLD_MODEL_ARCHITECTURE_H_
