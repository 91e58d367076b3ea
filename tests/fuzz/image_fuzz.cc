// Fuzz target: the frame checks a Record step goes through before anything
// is stored (common/observation.h). Arbitrary bytes as a PNG, JPEG or raw
// RGB8 frame, with or without a declared size, under a 256-pixel side
// limit. Checked beyond "no crash, no sanitizer report": what ValidateImage
// accepts DecodeImageRgb decodes, to the validated size (nothing is stored
// that training and clients cannot read back); what DecodeImageRgb refuses
// ValidateImage refuses, and for JPEG and raw frames, the reverse too;
// every refusal is INVALID_ARGUMENT, and no accepted side exceeds the
// limit. A PNG may be refused that OpenCV's libpng still decodes: libpng
// only warns about some violations of the PNG format (IDAT chunks split by
// other chunks, a damaged ancillary chunk) that libspng, which validates,
// refuses. Stricter than the reader is safe; laxer is the bug
// (tests/fuzz/corpus/image_fuzz/png-idat-split-by-chunks).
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
  if (shape.ok() && !rgb.ok()) Fail("validated but does not decode");
  if (!shape.ok() && rgb.ok() && image.encoding() != metaadapt::v1::IMAGE_ENCODING_PNG) {
    Fail("decodes but was refused");
  }
  if (!shape.ok()) {
    if (!absl::IsInvalidArgument(shape.status()) || (!rgb.ok() && !absl::IsInvalidArgument(rgb.status()))) {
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
