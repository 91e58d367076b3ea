#include "common/observation.h"

#include <spng.h>

#include <cmath>
#include <cstring>
#include <memory>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "absl/strings/str_cat.h"
#include "absl/strings/string_view.h"
#include "common/status.h"

namespace metaadapt {
namespace {

constexpr unsigned char kPngMagic[8] = {0x89, 'P', 'N', 'G', '\r', '\n', 0x1a, '\n'};

uint32_t ReadBigEndian32(const unsigned char* p) {
  return (uint32_t{p[0]} << 24) | (uint32_t{p[1]} << 16) | (uint32_t{p[2]} << 8) | uint32_t{p[3]};
}

// What a PNG's IHDR or a JPEG's start-of-frame header declares, read
// before decoding so that a hostile header is refused before OpenCV
// allocates for it, and so that the decoded image can be checked against it.
struct Header {
  int width = 0;
  int height = 0;
};

absl::Status CheckSides(absl::string_view format, uint32_t width, uint32_t height,
                        const ImageLimits& limits) {
  if (width == 0 || height == 0 || width > uint32_t(limits.max_side) ||
      height > uint32_t(limits.max_side)) {
    return absl::InvalidArgumentError(absl::StrCat("observation.image: ", format, " of ", width, "x",
                                                   height, " pixels; each side must be 1 to ",
                                                   limits.max_side, " (--max_frame_side)"));
  }
  return absl::OkStatus();
}

// IHDR: width, height (4 bytes each), bit depth, colour type, compression,
// filter, interlace. Only 8-bit samples (or 1, 2, 4-bit gray and palette,
// which decode to 8 bits) are accepted: a 16-bit image would decode to twice
// the memory and then be refused.
absl::StatusOr<Header> ReadPngHeader(absl::string_view data, const ImageLimits& limits) {
  const auto* p = reinterpret_cast<const unsigned char*>(data.data());
  if (data.size() < 33 || std::memcmp(p, kPngMagic, 8) != 0 || std::memcmp(p + 12, "IHDR", 4) != 0 ||
      ReadBigEndian32(p + 8) != 13) {
    return absl::InvalidArgumentError("observation.image.data: not a PNG file (bad signature)");
  }
  const uint32_t width = ReadBigEndian32(p + 16);
  const uint32_t height = ReadBigEndian32(p + 20);
  RETURN_IF_ERROR(CheckSides("PNG", width, height, limits));
  const int bit_depth = p[24];
  const int colour_type = p[25];
  const bool valid_type = colour_type == 0 || colour_type == 2 || colour_type == 3 ||
                          colour_type == 4 || colour_type == 6;
  if (!valid_type) {
    return absl::InvalidArgumentError(
        absl::StrCat("observation.image.data: PNG colour type ", colour_type, " is not valid"));
  }
  const bool low_depth_ok = (colour_type == 0 || colour_type == 3) &&
                            (bit_depth == 1 || bit_depth == 2 || bit_depth == 4);
  if (bit_depth != 8 && !low_depth_ok) {
    return absl::InvalidArgumentError(absl::StrCat(
        "observation.image.data: PNG of ", bit_depth, "-bit samples; only 8-bit images are accepted"));
  }
  return Header{static_cast<int>(width), static_cast<int>(height)};
}

// Walks the JPEG markers to the start-of-frame: precision, height, width,
// components.
absl::StatusOr<Header> ReadJpegHeader(absl::string_view data, const ImageLimits& limits) {
  const auto* p = reinterpret_cast<const unsigned char*>(data.data());
  const size_t n = data.size();
  if (n < 4 || p[0] != 0xFF || p[1] != 0xD8) {
    return absl::InvalidArgumentError("observation.image.data: not a JPEG file (bad signature)");
  }
  size_t i = 2;  // after SOI
  while (i + 4 <= n) {
    if (p[i] != 0xFF) break;
    const unsigned char marker = p[i + 1];
    if (marker == 0xFF) {  // fill byte
      ++i;
      continue;
    }
    const size_t length = (size_t{p[i + 2]} << 8) | p[i + 3];
    const bool sof = marker >= 0xC0 && marker <= 0xCF && marker != 0xC4 && marker != 0xC8 &&
                     marker != 0xCC;
    if (sof) {
      if (i + 10 > n) break;
      const int precision = p[i + 4];
      const uint32_t height = (uint32_t{p[i + 5]} << 8) | p[i + 6];
      const uint32_t width = (uint32_t{p[i + 7]} << 8) | p[i + 8];
      const int components = p[i + 9];
      RETURN_IF_ERROR(CheckSides("JPEG", width, height, limits));
      if (precision != 8) {
        return absl::InvalidArgumentError(absl::StrCat("observation.image.data: JPEG of ", precision,
                                                       "-bit samples; only 8-bit images are accepted"));
      }
      if (components != 1 && components != 3 && components != 4) {
        return absl::InvalidArgumentError(absl::StrCat(
            "observation.image.data: JPEG with ", components, " components; 1, 3 or 4 are accepted"));
      }
      return Header{static_cast<int>(width), static_cast<int>(height)};
    }
    if (length < 2) break;
    i += 2 + length;
  }
  return absl::InvalidArgumentError("observation.image.data: JPEG without a readable frame header");
}

absl::Status CheckDeclared(const v1::EncodedImage& image, int width, int height) {
  if ((image.width() != 0 && image.width() != width) ||
      (image.height() != 0 && image.height() != height)) {
    return absl::InvalidArgumentError(absl::StrCat(
        "observation.image: declared ", image.width(), "x", image.height(), " but the ",
        ImageEncodingName(image.encoding()), " decodes to ", width, "x", height));
  }
  return absl::OkStatus();
}

// Decodes PNG/JPEG as stored (IMREAD_UNCHANGED keeps the channel count).
absl::StatusOr<cv::Mat> DecodeCompressed(const v1::EncodedImage& image, const ImageLimits& limits) {
  const std::string& data = image.data();
  if (data.empty()) return absl::InvalidArgumentError("observation.image.data: empty");
  ASSIGN_OR_RETURN(const Header header, image.encoding() == v1::IMAGE_ENCODING_PNG
                                            ? ReadPngHeader(data, limits)
                                            : ReadJpegHeader(data, limits));
  const cv::Mat buffer(1, static_cast<int>(data.size()), CV_8U, const_cast<char*>(data.data()));
  // A fresh output every time: when OpenCV cannot parse a header it returns
  // without touching the output, so a buffer reused across calls would hand
  // back the previous frame as if this one had decoded.
  cv::Mat decoded;
  try {
    decoded = cv::imdecode(buffer, cv::IMREAD_UNCHANGED);
  } catch (const cv::Exception& e) {
    decoded.release();
  }
  if (decoded.empty()) {
    return absl::InvalidArgumentError(absl::StrCat("observation.image.data: does not decode as ",
                                                   ImageEncodingName(image.encoding())));
  }
  if (decoded.depth() != CV_8U) {
    return absl::InvalidArgumentError("observation.image.data: only 8-bit images are accepted");
  }
  if (decoded.cols != header.width || decoded.rows != header.height) {
    return absl::InvalidArgumentError(absl::StrCat(
        "observation.image.data: the ", ImageEncodingName(image.encoding()), " header declares ",
        header.width, "x", header.height, " but the data decodes to ", decoded.cols, "x",
        decoded.rows));
  }
  if (absl::Status s = CheckDeclared(image, decoded.cols, decoded.rows); !s.ok()) return s;
  return decoded;
}

// libpng (OpenCV's, which reads stored frames back) refuses a chunk whose
// type is not four ASCII letters, wherever it is; libspng skips such a
// chunk after the image data (image_fuzz found one:
// tests/fuzz/corpus/image_fuzz/png-bad-chunk-type-after-idat). Walks the
// chunks from the signature to IEND, reading only their headers.
absl::Status CheckPngChunkTypes(absl::string_view data) {
  size_t at = 8;
  for (int chunk = 1; at + 12 <= data.size(); ++chunk) {
    const auto* p = reinterpret_cast<const unsigned char*>(data.data() + at);
    const uint32_t length = (uint32_t{p[0]} << 24) | (uint32_t{p[1]} << 16) | (uint32_t{p[2]} << 8) | p[3];
    for (int i = 4; i < 8; ++i) {
      const bool letter = (p[i] >= 'A' && p[i] <= 'Z') || (p[i] >= 'a' && p[i] <= 'z');
      if (!letter) {
        return absl::InvalidArgumentError(absl::StrCat(
            "observation.image.data: does not decode as PNG (chunk ", chunk, ", at byte ", at,
            ", has a type that is not four ASCII letters)"));
      }
    }
    if (std::memcmp(p + 4, "IEND", 4) == 0) return absl::OkStatus();
    if (length > data.size() - at - 12) break;
    at += 12 + length;
  }
  return absl::InvalidArgumentError(
      "observation.image.data: does not decode as PNG (no complete IEND chunk: the file is cut short)");
}

// Validates a PNG the way ValidateImage promises (it decodes, and its
// header is sane and as declared) with libspng instead of OpenCV's libpng:
// about twice as fast on small frames (ingest_bench measures both), and its
// errors are explicit, so one decode buffer per thread can be reused safely.
// The channel count is OpenCV's IMREAD_UNCHANGED rule, so that an episode's
// shape does not depend on which decoder checked its first frame: gray 1;
// RGB and palette 3, or 4 with a tRNS chunk; gray+alpha and RGBA 4.
absl::StatusOr<ImageShape> ValidatePng(const v1::EncodedImage& image, const ImageLimits& limits) {
  const std::string& data = image.data();
  if (data.empty()) return absl::InvalidArgumentError("observation.image.data: empty");
  ASSIGN_OR_RETURN(const Header header, ReadPngHeader(data, limits));
  std::unique_ptr<spng_ctx, void (*)(spng_ctx*)> ctx(spng_ctx_new(0), spng_ctx_free);
  if (ctx == nullptr) return absl::ResourceExhaustedError("observation.image: cannot allocate a PNG decoder");
  // Bounds on what a hostile file can make the decoder allocate: the
  // image's sides (also checked above) and its ancillary chunks.
  spng_set_image_limits(ctx.get(), limits.max_side, limits.max_side);
  spng_set_chunk_limits(ctx.get(), 1 << 20, 4 << 20);
  auto failed = [&](int error) {
    return absl::InvalidArgumentError(absl::StrCat(
        "observation.image.data: does not decode as PNG (", spng_strerror(error), ")"));
  };
  if (int e = spng_set_png_buffer(ctx.get(), data.data(), data.size()); e != 0) return failed(e);
  spng_ihdr ihdr{};
  if (int e = spng_get_ihdr(ctx.get(), &ihdr); e != 0) return failed(e);
  size_t size = 0;
  if (int e = spng_decoded_image_size(ctx.get(), SPNG_FMT_PNG, &size); e != 0) return failed(e);
  // Every frame is decoded in full before its ack. The buffer only grows.
  thread_local std::vector<unsigned char> decoded;
  if (decoded.size() < size) decoded.resize(size);
  if (int e = spng_decode_image(ctx.get(), decoded.data(), size, SPNG_FMT_PNG, 0); e != 0) {
    return failed(e);
  }
  // And the chunks after the image data, through IEND: libspng stops at the
  // end of the pixels, while OpenCV's libpng (which decodes stored frames
  // for training and for clients) reads to the end and refuses a damaged
  // trailing chunk, so a frame accepted here could not be read back
  // (image_fuzz found one; tests/fuzz/corpus/image_fuzz/png-corrupt-after-idat).
  if (int e = spng_decode_chunks(ctx.get()); e != 0) return failed(e);
  RETURN_IF_ERROR(CheckPngChunkTypes(data));
  // libspng takes an IEND whose CRC is cut off; libpng needs all of it. IEND
  // carries no data, so its CRC is always AE 42 60 82.
  if (absl::string_view(data).find(absl::string_view("IEND\xae\x42\x60\x82", 8)) == absl::string_view::npos) {
    return absl::InvalidArgumentError(
        "observation.image.data: does not decode as PNG (no complete IEND chunk: the file is cut short)");
  }
  if (static_cast<int>(ihdr.width) != header.width || static_cast<int>(ihdr.height) != header.height) {
    return absl::InvalidArgumentError(absl::StrCat(
        "observation.image.data: the PNG header declares ", header.width, "x", header.height,
        " but the data decodes to ", ihdr.width, "x", ihdr.height));
  }
  RETURN_IF_ERROR(CheckDeclared(image, header.width, header.height));
  spng_trns trns{};
  const bool has_trns = spng_get_trns(ctx.get(), &trns) == 0;
  int channels = 1;
  switch (ihdr.color_type) {
    case SPNG_COLOR_TYPE_TRUECOLOR:
    case SPNG_COLOR_TYPE_INDEXED: channels = has_trns ? 4 : 3; break;
    case SPNG_COLOR_TYPE_GRAYSCALE_ALPHA:
    case SPNG_COLOR_TYPE_TRUECOLOR_ALPHA: channels = 4; break;
    default: channels = 1; break;
  }
  return ImageShape{header.width, header.height, channels};
}

absl::Status CheckRaw(const v1::EncodedImage& image, const ImageLimits& limits) {
  if (image.width() <= 0 || image.height() <= 0 || image.width() > limits.max_side ||
      image.height() > limits.max_side) {
    return absl::InvalidArgumentError(absl::StrCat(
        "observation.image: RAW_RGB8 needs width and height in 1..", limits.max_side, " (--max_frame_side), got ",
        image.width(), "x", image.height()));
  }
  const size_t expected = size_t(image.width()) * size_t(image.height()) * 3;
  if (image.data().size() != expected) {
    return absl::InvalidArgumentError(absl::StrCat("observation.image.data: RAW_RGB8 ", image.width(),
                                                   "x", image.height(), " needs ", expected,
                                                   " bytes, got ", image.data().size()));
  }
  return absl::OkStatus();
}

}  // namespace

absl::string_view ImageEncodingName(v1::ImageEncoding encoding) {
  switch (encoding) {
    case v1::IMAGE_ENCODING_PNG: return "PNG";
    case v1::IMAGE_ENCODING_JPEG: return "JPEG";
    case v1::IMAGE_ENCODING_RAW_RGB8: return "RAW_RGB8";
    default: return "UNSPECIFIED";
  }
}

absl::StatusOr<ImageShape> ValidateImage(const v1::EncodedImage& image, const ImageLimits& limits) {
  switch (image.encoding()) {
    case v1::IMAGE_ENCODING_RAW_RGB8: {
      if (absl::Status s = CheckRaw(image, limits); !s.ok()) return s;
      return ImageShape{image.width(), image.height(), 3};
    }
    case v1::IMAGE_ENCODING_PNG: return ValidatePng(image, limits);
    case v1::IMAGE_ENCODING_JPEG: {
      absl::StatusOr<cv::Mat> decoded = DecodeCompressed(image, limits);
      if (!decoded.ok()) return decoded.status();
      return ImageShape{decoded->cols, decoded->rows, decoded->channels()};
    }
    default:
      return absl::InvalidArgumentError(
          "observation.image.encoding: must be PNG, JPEG or RAW_RGB8");
  }
}

absl::StatusOr<cv::Mat> DecodeImageRgb(const v1::EncodedImage& image, const ImageLimits& limits) {
  if (image.encoding() == v1::IMAGE_ENCODING_RAW_RGB8) {
    if (absl::Status s = CheckRaw(image, limits); !s.ok()) return s;
    cv::Mat rgb(image.height(), image.width(), CV_8UC3);
    std::memcpy(rgb.data, image.data().data(), image.data().size());
    return rgb;
  }
  if (image.encoding() != v1::IMAGE_ENCODING_PNG && image.encoding() != v1::IMAGE_ENCODING_JPEG) {
    return absl::InvalidArgumentError("observation.image.encoding: must be PNG, JPEG or RAW_RGB8");
  }
  absl::StatusOr<cv::Mat> decoded = DecodeCompressed(image, limits);
  if (!decoded.ok()) return decoded.status();
  // OpenCV decodes to BGR(A); the project's convention is RGB.
  cv::Mat rgb;
  switch (decoded->channels()) {
    case 1: cv::cvtColor(*decoded, rgb, cv::COLOR_GRAY2RGB); break;
    case 3: cv::cvtColor(*decoded, rgb, cv::COLOR_BGR2RGB); break;
    case 4: cv::cvtColor(*decoded, rgb, cv::COLOR_BGRA2RGB); break;
    default:
      return absl::InvalidArgumentError(
          absl::StrCat("observation.image: ", decoded->channels(), " channels are not supported"));
  }
  return rgb;
}

absl::StatusOr<std::string> EncodePngRgb(const cv::Mat& rgb, int compression) {
  if (rgb.empty() || rgb.type() != CV_8UC3) {
    return absl::InvalidArgumentError("EncodePngRgb: needs a non-empty CV_8UC3 image");
  }
  cv::Mat bgr;
  cv::cvtColor(rgb, bgr, cv::COLOR_RGB2BGR);
  std::vector<unsigned char> out;
  if (!cv::imencode(".png", bgr, out, {cv::IMWRITE_PNG_COMPRESSION, compression})) {
    return absl::InternalError("EncodePngRgb: OpenCV failed to encode");
  }
  return std::string(out.begin(), out.end());
}

v1::EncodedImage MakeRawRgb8(const cv::Mat& rgb) {
  v1::EncodedImage image;
  image.set_encoding(v1::IMAGE_ENCODING_RAW_RGB8);
  image.set_width(rgb.cols);
  image.set_height(rgb.rows);
  cv::Mat contiguous = rgb.isContinuous() ? rgb : rgb.clone();
  image.set_data(reinterpret_cast<const char*>(contiguous.data), contiguous.total() * 3);
  return image;
}

absl::Status ValidateFeatures(const v1::FeatureVector& features) {
  if (features.values_size() == 0) {
    return absl::InvalidArgumentError("observation.features.values: empty");
  }
  for (int i = 0; i < features.values_size(); ++i) {
    if (!std::isfinite(features.values(i))) {
      return absl::InvalidArgumentError(absl::StrCat("observation.features.values[", i, "]: ",
                                                     features.values(i), " is not finite"));
    }
  }
  return absl::OkStatus();
}

std::string PackFeatures(std::span<const float> values) {
  static_assert(sizeof(float) == 4);
  std::string blob(values.size() * 4, '\0');
  // An empty span may have a null data(), which memcpy must not be given
  // even for 0 bytes (UBSan: nonnull argument).
  if (!blob.empty()) std::memcpy(blob.data(), values.data(), blob.size());  // little-endian hosts only
  return blob;
}

absl::StatusOr<std::vector<float>> UnpackFeatures(absl::string_view blob) {
  if (blob.size() % 4 != 0) {
    return absl::DataLossError(
        absl::StrCat("feature blob of ", blob.size(), " bytes is not a whole number of floats"));
  }
  std::vector<float> values(blob.size() / 4);
  if (!values.empty()) std::memcpy(values.data(), blob.data(), blob.size());  // as in PackFeatures
  return values;
}

}  // namespace metaadapt
