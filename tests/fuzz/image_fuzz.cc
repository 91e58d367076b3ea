// Fuzz target: the frame checks a Record step goes through before anything
// is stored (common/observation.h). Arbitrary bytes as a PNG, JPEG or raw
// RGB8 frame, with or without a declared size, under a 256-pixel side
// limit. Checked beyond "no crash, no sanitizer report": ValidateImage and
// DecodeImageRgb agree (what validates decodes, to the validated size, and
// what is refused by one is refused by the other), every refusal is
// INVALID_ARGUMENT, and no accepted side exceeds the limit.
#include <cstdio>
#include <cstdlib>

#include <opencv2/core.hpp>

#include "common/observation.h"
#include "tests/fuzz/fuzz_input.h"

namespace {

[[noreturn]] void Fail(const std::string& what) { metaadapt::fuzz::Fail("image_fuzz", what); }

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  metaadapt::fuzz::FuzzInput in(data, size);
  metaadapt::v1::EncodedImage image;
  image.set_encoding(static_cast<metaadapt::v1::ImageEncoding>(in.Byte() % 4));
  if (in.Bool()) {
    image.set_width(static_cast<int32_t>(in.Int(-2, 300)));
    image.set_height(static_cast<int32_t>(in.Int(-2, 300)));
  }
  image.set_data(in.Rest());
  metaadapt::ImageLimits limits;
  limits.max_side = 256;
  const absl::StatusOr<metaadapt::ImageShape> shape = metaadapt::ValidateImage(image, limits);
  const absl::StatusOr<cv::Mat> rgb = metaadapt::DecodeImageRgb(image, limits);
  if (shape.ok() != rgb.ok()) Fail(shape.ok() ? "validated but does not decode" : "decodes but was refused");
  if (!shape.ok()) {
    if (!absl::IsInvalidArgument(shape.status()) || !absl::IsInvalidArgument(rgb.status())) {
      Fail("a refusal that is not INVALID_ARGUMENT");
    }
    return 0;
  }
  if (shape->width < 1 || shape->height < 1 || shape->width > limits.max_side || shape->height > limits.max_side) {
    Fail("an accepted frame outside the limit");
  }
  if (rgb->cols != shape->width || rgb->rows != shape->height || rgb->type() != CV_8UC3) {
    Fail("decoded to another size than validated");
  }
  return 0;
}
