// Observation codecs: validating and decoding the frames clients send, and
// packing feature vectors into the float blobs the store keeps.
//
// Images are decoded with OpenCV (PNG validation with libspng, see
// ValidateImage). Decoded images are returned as 8-bit RGB
// (CV_8UC3, channel order R, G, B; the world model's input convention),
// whatever the stored channel count.
//
// All functions are thread safe and keep no state.
#ifndef METAADAPT_COMMON_OBSERVATION_H_
#define METAADAPT_COMMON_OBSERVATION_H_

#include <cstdint>
#include <span>
#include <string>
#include "absl/strings/string_view.h"
#include <vector>

#include <opencv2/core.hpp>

#include "absl/status/statusor.h"
#include "metaadapt/v1/demonstration.pb.h"

namespace metaadapt {

// What an image is, as decoded: width x height pixels, 1, 3 or 4 channels.
struct ImageShape {
  int width = 0;
  int height = 0;
  int channels = 0;
  bool operator==(const ImageShape&) const = default;
};

struct ImageLimits {
  // Frames larger than this (in either side) are refused before decoding, so
  // that a hostile header cannot make the server allocate gigabytes.
  int max_side = 4096;
};

// Checks that the image decodes (PNG, JPEG) or has the right size (raw), and
// that any declared width and height match. Errors are INVALID_ARGUMENT with
// the field path: "observation.image.data: does not decode as PNG". The
// header's size, bit depth and colour type are checked before decoding.
// PNGs are decoded by libspng (faster than OpenCV's libpng on the frames
// robots send), JPEGs by OpenCV; both decode the whole image.
absl::StatusOr<ImageShape> ValidateImage(const v1::EncodedImage& image,
                                         const ImageLimits& limits = {});

// Decodes to height x width CV_8UC3 RGB. Gray and RGBA are converted.
absl::StatusOr<cv::Mat> DecodeImageRgb(const v1::EncodedImage& image,
                                       const ImageLimits& limits = {});

// rgb: CV_8UC3 in RGB order. Lossless; compression 1 (fast) by default.
absl::StatusOr<std::string> EncodePngRgb(const cv::Mat& rgb, int compression = 1);

// Raw RGB8 EncodedImage from a CV_8UC3 RGB matrix (copied).
v1::EncodedImage MakeRawRgb8(const cv::Mat& rgb);

// Every value finite and at least one value. Errors name
// "observation.features.values[i]".
absl::Status ValidateFeatures(const v1::FeatureVector& features);

// Float blob: the values as little-endian float32, 4 * dim bytes.
std::string PackFeatures(std::span<const float> values);
absl::StatusOr<std::vector<float>> UnpackFeatures(absl::string_view blob);

absl::string_view ImageEncodingName(v1::ImageEncoding encoding);

}  // namespace metaadapt

#endif  // METAADAPT_COMMON_OBSERVATION_H_
