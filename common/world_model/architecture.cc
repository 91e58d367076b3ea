#include "common/world_model/architecture.h"

#include "absl/status/status.h"
#include "absl/strings/str_cat.h"

namespace metaadapt::world_model {

absl::StatusOr<VaeShapes> ComputeVaeShapes(const VaeArchitecture& arch) {
  if (arch.input.size() < 1 || arch.input.channels < 1 || arch.input.height < 1) {
    return absl::InvalidArgumentError(absl::StrCat("input: bad shape ", arch.input.ToString()));
  }
  if (arch.encoder_kernel < 1 || arch.encoder_stride < 1 || arch.decoder_stride < 1 ||
      arch.latent < 1 || arch.decoder_dense < 1 || arch.encoder_channels.empty()) {
    return absl::InvalidArgumentError(
        "kernel, strides, latent, decoder_dense: must be >= 1; encoder_channels: not empty");
  }
  if (arch.decoder_channels.size() != arch.decoder_kernels.size() ||
      arch.decoder_channels.empty()) {
    return absl::InvalidArgumentError(
        absl::StrCat("decoder_channels and decoder_kernels: must be non-empty and of one length, got ",
                     arch.decoder_channels.size(), " and ", arch.decoder_kernels.size()));
  }
  VaeShapes shapes;
  Shape3 s = arch.input;
  shapes.encoder.push_back(s);
  for (size_t i = 0; i < arch.encoder_channels.size(); ++i) {
    const Shape3 next{arch.encoder_channels[i],
                      ConvOutputSize(s.height, arch.encoder_kernel, arch.encoder_stride),
                      ConvOutputSize(s.width, arch.encoder_kernel, arch.encoder_stride)};
    if (next.channels < 1 || next.height < 1 || next.width < 1) {
      return absl::InvalidArgumentError(absl::StrCat("encoder conv ", i, ": input ", s.ToString(),
                                                     " gives no output ", next.ToString()));
    }
    s = next;
    shapes.encoder.push_back(s);
  }
  shapes.encoder_features = s.size();
  s = Shape3{arch.decoder_dense, 1, 1};
  shapes.decoder.push_back(s);
  for (size_t i = 0; i < arch.decoder_channels.size(); ++i) {
    const int k = arch.decoder_kernels[i];
    if (k < 1 || arch.decoder_channels[i] < 1) {
      return absl::InvalidArgumentError(absl::StrCat("decoder deconv ", i, ": bad channels or kernel"));
    }
    s = Shape3{arch.decoder_channels[i], ConvTransposeOutputSize(s.height, k, arch.decoder_stride),
               ConvTransposeOutputSize(s.width, k, arch.decoder_stride)};
    shapes.decoder.push_back(s);
  }
  if (!(s == arch.input)) {
    return absl::InvalidArgumentError(absl::StrCat("decoder output ", s.ToString(),
                                                   " differs from the input ",
                                                   arch.input.ToString()));
  }
  return shapes;
}

}  // namespace metaadapt::world_model
