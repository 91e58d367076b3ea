// Observation codecs: frames as clients send them, validated and decoded to
// RGB; feature vectors packed into the blobs the store keeps.
#include "common/observation.h"

#include <bit>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <limits>
#include <memory>
#include <string>
#include <vector>

#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <opencv2/imgcodecs.hpp>
#include <spng.h>

#include "absl/strings/str_cat.h"
#include "tests/testing/image_bytes.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt {
namespace {

using ::metaadapt::testing::JpegHeaderClaiming;
using ::metaadapt::testing::PngHeaderClaiming;
using ::metaadapt::testing::PngHeaderWith;
using ::metaadapt::testing::StatusIs;
using ::testing::HasSubstr;

// width x height RGB with distinct pixels; pixel (0, 0) is pure red,
// (1, 0) pure green, (2, 0) pure blue.
cv::Mat TestRgb(int width, int height) {
  cv::Mat rgb(height, width, CV_8UC3);
  for (int y = 0; y < height; ++y) {
    for (int x = 0; x < width; ++x) {
      rgb.at<cv::Vec3b>(y, x) = cv::Vec3b(static_cast<uchar>(x * 37 + y * 11),
                                          static_cast<uchar>(x * 5 + y * 53 + 17),
                                          static_cast<uchar>(x * 91 + y * 3 + 101));
    }
  }
  rgb.at<cv::Vec3b>(0, 0) = cv::Vec3b(255, 0, 0);
  rgb.at<cv::Vec3b>(0, 1) = cv::Vec3b(0, 255, 0);
  rgb.at<cv::Vec3b>(0, 2) = cv::Vec3b(0, 0, 255);
  return rgb;
}

v1::EncodedImage Image(v1::ImageEncoding encoding, std::string data, int width = 0,
                       int height = 0) {
  v1::EncodedImage image;
  image.set_encoding(encoding);
  image.set_data(std::move(data));
  image.set_width(width);
  image.set_height(height);
  return image;
}

// Encodes with OpenCV directly (its own channel order: gray, BGR, BGRA).
std::string OpenCvEncode(const cv::Mat& mat, const std::string& ext) {
  std::vector<uchar> out;
  EXPECT_TRUE(cv::imencode(ext, mat, out));
  return std::string(out.begin(), out.end());
}

std::string TestPng(int width, int height) {
  absl::StatusOr<std::string> png = EncodePngRgb(TestRgb(width, height));
  EXPECT_TRUE(png.ok()) << png.status();
  return png.ok() ? *png : std::string();
}

void ExpectSameRgb(const cv::Mat& actual, const cv::Mat& expected) {
  ASSERT_EQ(actual.type(), CV_8UC3);
  ASSERT_EQ(actual.size(), expected.size());
  EXPECT_EQ(cv::norm(actual, expected, cv::NORM_INF), 0.0);
}

TEST(ObservationTest, PngRoundTripIsLosslessAndKeepsRgbOrder) {
  const cv::Mat rgb = TestRgb(17, 9);
  ASSERT_OK_AND_ASSIGN(const std::string png, EncodePngRgb(rgb));
  ASSERT_OK_AND_ASSIGN(const cv::Mat decoded, DecodeImageRgb(Image(v1::IMAGE_ENCODING_PNG, png)));
  ExpectSameRgb(decoded, rgb);
  EXPECT_EQ(decoded.at<cv::Vec3b>(0, 0), cv::Vec3b(255, 0, 0));
  EXPECT_EQ(decoded.at<cv::Vec3b>(0, 2), cv::Vec3b(0, 0, 255));
}

TEST(ObservationTest, EncodedPngStoresRedAsRedForOtherDecoders) {
  // A round trip alone would pass if both directions forgot the BGR swap.
  ASSERT_OK_AND_ASSIGN(const std::string png, EncodePngRgb(TestRgb(4, 2)));
  const cv::Mat bgr = cv::imdecode(cv::Mat(1, int(png.size()), CV_8U, const_cast<char*>(png.data())),
                                   cv::IMREAD_COLOR);
  ASSERT_FALSE(bgr.empty());
  EXPECT_EQ(bgr.at<cv::Vec3b>(0, 0), cv::Vec3b(0, 0, 255));  // B, G, R
}

// The pixels decode, but the chunk after them is damaged: OpenCV's libpng,
// which reads stored frames back for training and for clients, refuses the
// file, so validation must too (found by tests/fuzz/image_fuzz).
TEST(ObservationTest, APngWhoseTrailingChunkIsDamagedIsRefusedAsItCouldNotBeReadBack) {
  ASSERT_OK_AND_ASSIGN(std::string png, EncodePngRgb(TestRgb(5, 4)));
  ASSERT_EQ(png.substr(png.size() - 8, 4), "IEND");
  png.replace(png.size() - 8, 4, "\xb8\xba\xb1\xbb");  // not a chunk type
  const v1::EncodedImage image = Image(v1::IMAGE_ENCODING_PNG, png);
  EXPECT_FALSE(DecodeImageRgb(image).ok());
  EXPECT_THAT(ValidateImage(image), StatusIs(absl::StatusCode::kInvalidArgument,
                                             HasSubstr("observation.image.data: does not decode as PNG")));
}

// A chunk whose type is not four letters, after the pixels: libspng skips
// it, OpenCV's libpng refuses the file (image_fuzz,
// tests/fuzz/corpus/image_fuzz/png-bad-chunk-type-after-idat).
TEST(ObservationTest, APngWithAChunkTypeThatIsNotLettersAfterItsPixelsIsRefused) {
  ASSERT_OK_AND_ASSIGN(std::string png, EncodePngRgb(TestRgb(5, 4)));
  ASSERT_EQ(png.substr(png.size() - 8, 4), "IEND");
  // An empty chunk of type BB 1B 02 03 before IEND.
  png.insert(png.size() - 12, std::string("\0\0\0\0\xbb\x1b\x02\x03\x04\x05\x06\x3f", 12));
  const v1::EncodedImage image = Image(v1::IMAGE_ENCODING_PNG, png);
  EXPECT_FALSE(DecodeImageRgb(image).ok());
  EXPECT_THAT(ValidateImage(image), StatusIs(absl::StatusCode::kInvalidArgument,
                                             HasSubstr("has a type that is not four ASCII letters")));
}

// Cut inside IEND's CRC: libspng takes it, libpng does not (image_fuzz).
TEST(ObservationTest, APngCutShortInItsLastChunkIsRefused) {
  ASSERT_OK_AND_ASSIGN(std::string png, EncodePngRgb(TestRgb(5, 4)));
  png.resize(png.size() - 3);
  const v1::EncodedImage image = Image(v1::IMAGE_ENCODING_PNG, png);
  EXPECT_FALSE(DecodeImageRgb(image).ok());
  EXPECT_THAT(ValidateImage(image), StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("cut short")));
}

TEST(ObservationTest, ValidPngReportsItsShape) {
  ASSERT_OK_AND_ASSIGN(const ImageShape shape,
                       ValidateImage(Image(v1::IMAGE_ENCODING_PNG, TestPng(17, 9), 17, 9)));
  EXPECT_EQ(shape, (ImageShape{17, 9, 3}));
}

TEST(ObservationTest, JpegDecodesWithItsSizeAndRgbOrder) {
  cv::Mat bgr(24, 32, CV_8UC3, cv::Scalar(0, 0, 255));  // pure red, in OpenCV's BGR
  const std::string jpeg = OpenCvEncode(bgr, ".jpg");
  const v1::EncodedImage image = Image(v1::IMAGE_ENCODING_JPEG, jpeg);
  ASSERT_OK_AND_ASSIGN(const ImageShape shape, ValidateImage(image));
  EXPECT_EQ(shape, (ImageShape{32, 24, 3}));
  ASSERT_OK_AND_ASSIGN(const cv::Mat rgb, DecodeImageRgb(image));
  ASSERT_EQ(rgb.type(), CV_8UC3);
  EXPECT_EQ(rgb.cols, 32);
  EXPECT_EQ(rgb.rows, 24);
  const cv::Vec3b pixel = rgb.at<cv::Vec3b>(12, 16);
  EXPECT_GT(pixel[0], 240);  // lossy, but red stays red
  EXPECT_LT(pixel[1], 16);
  EXPECT_LT(pixel[2], 16);
}

TEST(ObservationTest, GrayPngHasOneChannelAndDecodesToRgb) {
  cv::Mat gray(5, 7, CV_8UC1);
  for (int i = 0; i < gray.rows * gray.cols; ++i) gray.data[i] = static_cast<uchar>(i * 7);
  const v1::EncodedImage image = Image(v1::IMAGE_ENCODING_PNG, OpenCvEncode(gray, ".png"));
  ASSERT_OK_AND_ASSIGN(const ImageShape shape, ValidateImage(image));
  EXPECT_EQ(shape, (ImageShape{7, 5, 1}));
  ASSERT_OK_AND_ASSIGN(const cv::Mat rgb, DecodeImageRgb(image));
  ASSERT_EQ(rgb.type(), CV_8UC3);
  ASSERT_EQ(rgb.size(), gray.size());
  for (int y = 0; y < gray.rows; ++y) {
    for (int x = 0; x < gray.cols; ++x) {
      const uchar v = gray.at<uchar>(y, x);
      EXPECT_EQ(rgb.at<cv::Vec3b>(y, x), cv::Vec3b(v, v, v)) << x << "," << y;
    }
  }
}

TEST(ObservationTest, RgbaPngHasFourChannelsAndDecodesToRgbDroppingAlpha) {
  cv::Mat bgra(3, 4, CV_8UC4, cv::Scalar(30, 20, 10, 128));
  bgra.at<cv::Vec4b>(0, 0) = cv::Vec4b(0, 0, 255, 7);  // red, nearly transparent
  const v1::EncodedImage image = Image(v1::IMAGE_ENCODING_PNG, OpenCvEncode(bgra, ".png"));
  ASSERT_OK_AND_ASSIGN(const ImageShape shape, ValidateImage(image));
  EXPECT_EQ(shape, (ImageShape{4, 3, 4}));
  ASSERT_OK_AND_ASSIGN(const cv::Mat rgb, DecodeImageRgb(image));
  ASSERT_EQ(rgb.type(), CV_8UC3);
  EXPECT_EQ(rgb.at<cv::Vec3b>(0, 0), cv::Vec3b(255, 0, 0));
  EXPECT_EQ(rgb.at<cv::Vec3b>(2, 3), cv::Vec3b(10, 20, 30));
}

TEST(ObservationTest, RawRgb8RoundTripsThroughMakeRawRgb8) {
  const cv::Mat rgb = TestRgb(6, 4);
  const v1::EncodedImage image = MakeRawRgb8(rgb);
  EXPECT_EQ(image.encoding(), v1::IMAGE_ENCODING_RAW_RGB8);
  EXPECT_EQ(image.width(), 6);
  EXPECT_EQ(image.height(), 4);
  EXPECT_EQ(image.data().size(), 6u * 4u * 3u);
  EXPECT_EQ(image.data().substr(0, 3), std::string("\xff\x00\x00", 3));
  ASSERT_OK_AND_ASSIGN(const ImageShape shape, ValidateImage(image));
  EXPECT_EQ(shape, (ImageShape{6, 4, 3}));
  ASSERT_OK_AND_ASSIGN(const cv::Mat decoded, DecodeImageRgb(image));
  ExpectSameRgb(decoded, rgb);
}

TEST(ObservationTest, MakeRawRgb8CopiesOnlyTheViewOfANonContiguousMatrix) {
  const cv::Mat big = TestRgb(10, 8);
  const cv::Mat view = big(cv::Rect(2, 1, 5, 4));
  ASSERT_FALSE(view.isContinuous());
  ASSERT_OK_AND_ASSIGN(const cv::Mat decoded, DecodeImageRgb(MakeRawRgb8(view)));
  ExpectSameRgb(decoded, view);
}

TEST(ObservationTest, DeclaredSizeThatMatchesIsAccepted) {
  EXPECT_OK(ValidateImage(Image(v1::IMAGE_ENCODING_PNG, TestPng(8, 6), 8, 6)));
  EXPECT_OK(ValidateImage(Image(v1::IMAGE_ENCODING_PNG, TestPng(8, 6), 8, 0)));
  EXPECT_OK(ValidateImage(Image(v1::IMAGE_ENCODING_PNG, TestPng(8, 6), 0, 6)));
}

TEST(ObservationTest, PngLargerThanTheLimitIsRefused) {
  ImageLimits limits;
  limits.max_side = 16;
  EXPECT_OK(ValidateImage(Image(v1::IMAGE_ENCODING_PNG, TestPng(16, 16)), limits));
  EXPECT_THAT(ValidateImage(Image(v1::IMAGE_ENCODING_PNG, TestPng(17, 4)), limits),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("observation.image")));
  EXPECT_THAT(DecodeImageRgb(Image(v1::IMAGE_ENCODING_PNG, TestPng(4, 17)), limits),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("4x17")));
}

TEST(ObservationTest, JpegLargerThanTheLimitIsRefused) {
  ImageLimits limits;
  limits.max_side = 16;
  const std::string jpeg = OpenCvEncode(cv::Mat(8, 20, CV_8UC3, cv::Scalar(1, 2, 3)), ".jpg");
  EXPECT_THAT(ValidateImage(Image(v1::IMAGE_ENCODING_JPEG, jpeg), limits),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("observation.image")));
}

TEST(ObservationTest, HugePngHeaderIsRefusedFromTheHeaderAlone) {
  // Decoding would need 30 GB; the message names the size read from IHDR,
  // which only the header check reports.
  const v1::EncodedImage image =
      Image(v1::IMAGE_ENCODING_PNG, PngHeaderClaiming(100000, 100000));
  EXPECT_THAT(ValidateImage(image), StatusIs(absl::StatusCode::kInvalidArgument,
                                             HasSubstr("observation.image: PNG of 100000x100000")));
  EXPECT_THAT(DecodeImageRgb(image), StatusIs(absl::StatusCode::kInvalidArgument,
                                              HasSubstr("100000x100000")));
  // One side too large is enough.
  EXPECT_THAT(ValidateImage(Image(v1::IMAGE_ENCODING_PNG, PngHeaderClaiming(4097, 1))),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("4097x1")));
}

TEST(ObservationTest, ACorruptFrameIsRefusedAfterAValidOneDecodedOnTheSameThread) {
  // OpenCV returns without touching its output when it cannot read a
  // header; a decode buffer kept across calls handed back the last good
  // frame, so these were accepted as 16x16 after a valid 16x16 frame (and
  // refused on a fresh thread).
  const v1::EncodedImage good_png = Image(v1::IMAGE_ENCODING_PNG, TestPng(16, 16));
  const v1::EncodedImage good_jpeg =
      Image(v1::IMAGE_ENCODING_JPEG, OpenCvEncode(cv::Mat(16, 16, CV_8UC3, cv::Scalar(9, 9, 9)), ".jpg"));
  const std::vector<v1::EncodedImage> corrupt = {
      Image(v1::IMAGE_ENCODING_PNG, PngHeaderClaiming(64, 48) + std::string(64, '\x5a')),
      Image(v1::IMAGE_ENCODING_PNG, PngHeaderClaiming(16, 16) + std::string(64, '\x5a')),
      Image(v1::IMAGE_ENCODING_JPEG, JpegHeaderClaiming(640, 480)),
      Image(v1::IMAGE_ENCODING_JPEG, JpegHeaderClaiming(16, 16)),
  };
  for (size_t i = 0; i < corrupt.size(); ++i) {
    SCOPED_TRACE(absl::StrCat("corrupt frame ", i));
    for (const v1::EncodedImage& good : {good_png, good_jpeg}) {
      ASSERT_TRUE(ValidateImage(good).ok());
      EXPECT_THAT(ValidateImage(corrupt[i]),
                  StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("does not decode")));
      ASSERT_TRUE(DecodeImageRgb(good).ok());
      EXPECT_THAT(DecodeImageRgb(corrupt[i]),
                  StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("does not decode")));
    }
  }
}

TEST(ObservationTest, SixteenBitPngIsRefusedFromItsHeaderBeforeDecoding) {
  // A header alone (no image data): only a check of the header can name the
  // bit depth; decoding would first allocate 128 MiB for 4096x4096 RGBA16.
  EXPECT_THAT(ValidateImage(Image(v1::IMAGE_ENCODING_PNG, PngHeaderWith(4096, 4096, 16, 6))),
              StatusIs(absl::StatusCode::kInvalidArgument,
                       HasSubstr("PNG of 16-bit samples; only 8-bit images are accepted")));
  // A real 16-bit PNG too.
  const std::string png16 = OpenCvEncode(cv::Mat(8, 8, CV_16UC3, cv::Scalar(1000, 2000, 3000)), ".png");
  EXPECT_THAT(ValidateImage(Image(v1::IMAGE_ENCODING_PNG, png16)),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("16-bit samples")));
  EXPECT_THAT(DecodeImageRgb(Image(v1::IMAGE_ENCODING_PNG, png16)),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("16-bit samples")));
}

TEST(ObservationTest, PngWithAnInvalidColourTypeIsRefusedFromItsHeader) {
  EXPECT_THAT(ValidateImage(Image(v1::IMAGE_ENCODING_PNG, PngHeaderWith(8, 8, 8, 5))),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("PNG colour type 5")));
}

TEST(ObservationTest, BilevelPngIsAcceptedAsEightBitGray) {
  // 1-bit gray decodes to 8 bits: the header check must let it through.
  const std::string bilevel =
      OpenCvEncode(cv::Mat(6, 10, CV_8UC1, cv::Scalar(255)), ".png");  // reference 8-bit
  std::vector<uchar> out;
  ASSERT_TRUE(cv::imencode(".png", cv::Mat(6, 10, CV_8UC1, cv::Scalar(255)), out,
                           {cv::IMWRITE_PNG_BILEVEL, 1}));
  const std::string one_bit(out.begin(), out.end());
  ASSERT_EQ(static_cast<int>(one_bit[24]), 1);  // IHDR bit depth
  absl::StatusOr<ImageShape> shape = ValidateImage(Image(v1::IMAGE_ENCODING_PNG, one_bit));
  ASSERT_TRUE(shape.ok()) << shape.status();
  EXPECT_EQ(*shape, (ImageShape{10, 6, 1}));
  EXPECT_TRUE(ValidateImage(Image(v1::IMAGE_ENCODING_PNG, bilevel)).ok());
}

// A PNG encoded by libspng: colour types OpenCV cannot write (palette, gray
// with alpha) and tRNS chunks. pixels: the rows as the colour type stores
// them at 8 bits.
std::string SpngEncode(uint32_t width, uint32_t height, uint8_t colour_type,
                       const std::vector<uint8_t>& pixels, const spng_plte* plte = nullptr,
                       spng_trns* trns = nullptr) {
  std::unique_ptr<spng_ctx, void (*)(spng_ctx*)> ctx(spng_ctx_new(SPNG_CTX_ENCODER), spng_ctx_free);
  spng_set_option(ctx.get(), SPNG_ENCODE_TO_BUFFER, 1);
  spng_ihdr ihdr{width, height, 8, colour_type, 0, 0, 0};
  EXPECT_EQ(spng_set_ihdr(ctx.get(), &ihdr), 0);
  if (plte != nullptr) {
    EXPECT_EQ(spng_set_plte(ctx.get(), const_cast<spng_plte*>(plte)), 0);
  }
  if (trns != nullptr) {
    EXPECT_EQ(spng_set_trns(ctx.get(), trns), 0);
  }
  EXPECT_EQ(spng_encode_image(ctx.get(), pixels.data(), pixels.size(), SPNG_FMT_PNG,
                              SPNG_ENCODE_FINALIZE),
            0);
  size_t size = 0;
  int error = 0;
  void* buffer = spng_get_png_buffer(ctx.get(), &size, &error);
  EXPECT_EQ(error, 0);
  std::string png(static_cast<const char*>(buffer), size);
  std::free(buffer);
  return png;
}

TEST(ObservationTest, PngValidationReportsOpenCvsChannelsForEveryColourType) {
  // The first frame fixes an episode's shape; libspng (validation) must
  // count channels as OpenCV's IMREAD_UNCHANGED decode (everything else)
  // does, or episodes recorded across the change of decoder would differ.
  const int w = 7, h = 5;
  spng_plte plte{};
  plte.n_entries = 4;
  for (uint32_t i = 0; i < 4; ++i) plte.entries[i] = {uint8_t(60 * i), uint8_t(10 + i), uint8_t(200 - i), 255};
  spng_trns palette_alpha{};
  palette_alpha.n_type3_entries = 2;
  palette_alpha.type3_alpha[0] = 0;
  palette_alpha.type3_alpha[1] = 128;
  spng_trns rgb_key{};
  rgb_key.red = 1;
  rgb_key.green = 2;
  rgb_key.blue = 3;
  spng_trns gray_key{};
  gray_key.gray = 9;
  std::vector<uint8_t> indices(w * h), gray(w * h), gray_alpha(w * h * 2), rgb(w * h * 3);
  for (int i = 0; i < w * h; ++i) {
    indices[i] = static_cast<uint8_t>(i % 4);
    gray[i] = static_cast<uint8_t>(i * 7);
    gray_alpha[2 * i] = gray[i];
    gray_alpha[2 * i + 1] = static_cast<uint8_t>(255 - i);
    for (int c = 0; c < 3; ++c) rgb[3 * i + c] = static_cast<uint8_t>(i * 5 + c);
  }
  std::vector<uchar> bilevel;
  ASSERT_TRUE(cv::imencode(".png", cv::Mat(h, w, CV_8UC1, cv::Scalar(255)), bilevel,
                           {cv::IMWRITE_PNG_BILEVEL, 1}));
  const std::vector<std::pair<std::string, std::string>> pngs = {
      {"gray", OpenCvEncode(cv::Mat(h, w, CV_8UC1, cv::Scalar(3)), ".png")},
      {"bgr", OpenCvEncode(cv::Mat(h, w, CV_8UC3, cv::Scalar(1, 2, 3)), ".png")},
      {"bgra", OpenCvEncode(cv::Mat(h, w, CV_8UC4, cv::Scalar(1, 2, 3, 4)), ".png")},
      {"bilevel", std::string(bilevel.begin(), bilevel.end())},
      {"palette", SpngEncode(w, h, SPNG_COLOR_TYPE_INDEXED, indices, &plte)},
      {"palette+trns", SpngEncode(w, h, SPNG_COLOR_TYPE_INDEXED, indices, &plte, &palette_alpha)},
      {"gray+alpha", SpngEncode(w, h, SPNG_COLOR_TYPE_GRAYSCALE_ALPHA, gray_alpha)},
      {"gray+trns", SpngEncode(w, h, SPNG_COLOR_TYPE_GRAYSCALE, gray, nullptr, &gray_key)},
      {"rgb+trns", SpngEncode(w, h, SPNG_COLOR_TYPE_TRUECOLOR, rgb, nullptr, &rgb_key)},
  };
  for (const auto& [name, png] : pngs) {
    SCOPED_TRACE(name);
    const cv::Mat reference = cv::imdecode(
        cv::Mat(1, static_cast<int>(png.size()), CV_8U, const_cast<char*>(png.data())),
        cv::IMREAD_UNCHANGED);
    ASSERT_FALSE(reference.empty());
    absl::StatusOr<ImageShape> shape = ValidateImage(Image(v1::IMAGE_ENCODING_PNG, png));
    ASSERT_TRUE(shape.ok()) << shape.status();
    EXPECT_EQ(*shape, (ImageShape{reference.cols, reference.rows, reference.channels()}));
    // And the frame decodes to RGB like any other.
    absl::StatusOr<cv::Mat> decoded = DecodeImageRgb(Image(v1::IMAGE_ENCODING_PNG, png));
    ASSERT_TRUE(decoded.ok()) << decoded.status();
    EXPECT_EQ(decoded->type(), CV_8UC3);
  }
}

TEST(ObservationTest, APngWithACorruptChecksumIsRefused) {
  // One byte of the image data changed: the IDAT chunk's CRC no longer
  // matches, which both decoders treat as a corrupt file.
  std::string png = TestPng(16, 16);
  const size_t idat = png.find("IDAT");
  ASSERT_NE(idat, std::string::npos);
  png[idat + 6] = static_cast<char>(png[idat + 6] ^ 0x01);
  EXPECT_THAT(ValidateImage(Image(v1::IMAGE_ENCODING_PNG, png)),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("does not decode as PNG")));
  EXPECT_FALSE(DecodeImageRgb(Image(v1::IMAGE_ENCODING_PNG, png)).ok());
}

TEST(ObservationTest, TwelveBitJpegIsRefusedFromItsHeader) {
  EXPECT_THAT(ValidateImage(Image(v1::IMAGE_ENCODING_JPEG, JpegHeaderClaiming(64, 64, 12))),
              StatusIs(absl::StatusCode::kInvalidArgument,
                       HasSubstr("JPEG of 12-bit samples; only 8-bit images are accepted")));
}

// ---- malformed frames: each is INVALID_ARGUMENT naming the field ----

struct BadImage {
  std::string name;
  v1::EncodedImage image;
  std::string message;  // a substring of the expected message
};

std::vector<BadImage> BadImages() {
  const std::string png = TestPng(8, 6);
  const std::string jpeg = OpenCvEncode(cv::Mat(6, 8, CV_8UC3, cv::Scalar(9, 9, 9)), ".jpg");
  std::string wrong_magic = png;
  wrong_magic[0] = '\x88';
  std::string corrupt_png = png;  // signature and IHDR intact, image data scrambled
  for (size_t i = 40; i < corrupt_png.size(); ++i) corrupt_png[i] = static_cast<char>(i * 31);
  return {
      {"TruncatedPng", Image(v1::IMAGE_ENCODING_PNG, png.substr(0, png.size() / 2)),
       "observation.image.data: does not decode as PNG"},
      {"PngWithCorruptData", Image(v1::IMAGE_ENCODING_PNG, corrupt_png),
       "observation.image.data: does not decode as PNG"},
      {"GarbageAsPng", Image(v1::IMAGE_ENCODING_PNG, "this is not an image, it is a sentence"),
       "observation.image.data: not a PNG"},
      {"GarbageAsJpeg", Image(v1::IMAGE_ENCODING_JPEG, "this is not an image, it is a sentence"),
       "observation.image.data: not a JPEG"},
      {"GarbageBehindAJpegSignature",
       Image(v1::IMAGE_ENCODING_JPEG, std::string("\xff\xd8\xff\xe0", 4) + std::string(200, 'x')),
       "observation.image.data: JPEG without a readable frame header"},
      // A start-of-frame header claiming 60000x60000: refused before decoding.
      {"HugeJpegHeader",
       Image(v1::IMAGE_ENCODING_JPEG,
             std::string("\xff\xd8\xff\xc0\x00\x11\x08\xea\x60\xea\x60\x03", 12) + std::string(200, '\0')),
       "JPEG of 60000x60000 pixels"},
      {"JpegLabelledPng", Image(v1::IMAGE_ENCODING_PNG, jpeg), "observation.image.data: not a PNG"},
      {"PngLabelledJpeg", Image(v1::IMAGE_ENCODING_JPEG, png), "observation.image.data: not a JPEG"},
      {"PngWithWrongMagic", Image(v1::IMAGE_ENCODING_PNG, wrong_magic),
       "observation.image.data: not a PNG"},
      {"EmptyPng", Image(v1::IMAGE_ENCODING_PNG, ""), "observation.image.data: empty"},
      {"EmptyJpeg", Image(v1::IMAGE_ENCODING_JPEG, ""), "observation.image.data: empty"},
      {"PngNarrowerThanDeclared", Image(v1::IMAGE_ENCODING_PNG, png, 9, 6),
       "observation.image: declared 9x6"},
      {"PngShorterThanDeclared", Image(v1::IMAGE_ENCODING_PNG, png, 8, 5),
       "observation.image: declared 8x5"},
      {"JpegOfOtherSizeThanDeclared", Image(v1::IMAGE_ENCODING_JPEG, jpeg, 6, 8),
       "observation.image: declared 6x8"},
      {"PngHeaderWithZeroWidth", Image(v1::IMAGE_ENCODING_PNG, PngHeaderClaiming(0, 5)),
       "observation.image: PNG of 0x5"},
      {"RawWithTooFewBytes", Image(v1::IMAGE_ENCODING_RAW_RGB8, std::string(8 * 6 * 3 - 1, 'a'), 8, 6),
       "observation.image.data: RAW_RGB8 8x6 needs 144 bytes, got 143"},
      {"RawWithTooManyBytes", Image(v1::IMAGE_ENCODING_RAW_RGB8, std::string(8 * 6 * 4, 'a'), 8, 6),
       "observation.image.data"},
      {"RawWithoutWidth", Image(v1::IMAGE_ENCODING_RAW_RGB8, std::string(18, 'a'), 0, 6),
       "observation.image: RAW_RGB8 needs width and height"},
      {"RawWithoutHeight", Image(v1::IMAGE_ENCODING_RAW_RGB8, std::string(18, 'a'), 6, 0),
       "observation.image: RAW_RGB8 needs width and height"},
      {"RawWithNegativeSize", Image(v1::IMAGE_ENCODING_RAW_RGB8, std::string(18, 'a'), -2, -3),
       "observation.image"},
      {"RawLargerThanTheLimit", Image(v1::IMAGE_ENCODING_RAW_RGB8, "", 5000, 1),
       "observation.image: RAW_RGB8 needs width and height in 1..4096"},
      {"UnspecifiedEncoding", Image(v1::IMAGE_ENCODING_UNSPECIFIED, png),
       "observation.image.encoding"},
      {"UnknownEncodingNumber", Image(static_cast<v1::ImageEncoding>(42), png),
       "observation.image.encoding"},
  };
}

class BadImageTest : public ::testing::TestWithParam<BadImage> {};

TEST_P(BadImageTest, ValidateImageRefusesItNamingTheField) {
  EXPECT_THAT(ValidateImage(GetParam().image),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr(GetParam().message)));
}

TEST_P(BadImageTest, DecodeImageRgbRefusesItNamingTheField) {
  EXPECT_THAT(DecodeImageRgb(GetParam().image),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr(GetParam().message)));
}

INSTANTIATE_TEST_SUITE_P(Frames, BadImageTest, ::testing::ValuesIn(BadImages()),
                         [](const ::testing::TestParamInfo<BadImage>& info) { return info.param.name; });

TEST(ObservationTest, EncodePngRgbRefusesAnythingButEightBitRgb) {
  EXPECT_THAT(EncodePngRgb(cv::Mat()), StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("CV_8UC3")));
  EXPECT_THAT(EncodePngRgb(cv::Mat(2, 2, CV_8UC1, cv::Scalar(0))),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("CV_8UC3")));
  EXPECT_THAT(EncodePngRgb(cv::Mat(2, 2, CV_16UC3, cv::Scalar(0, 0, 0))),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("CV_8UC3")));
}

TEST(ObservationTest, ImageEncodingNamesAreReadable) {
  EXPECT_EQ(ImageEncodingName(v1::IMAGE_ENCODING_PNG), "PNG");
  EXPECT_EQ(ImageEncodingName(v1::IMAGE_ENCODING_JPEG), "JPEG");
  EXPECT_EQ(ImageEncodingName(v1::IMAGE_ENCODING_RAW_RGB8), "RAW_RGB8");
  EXPECT_EQ(ImageEncodingName(v1::IMAGE_ENCODING_UNSPECIFIED), "UNSPECIFIED");
}

// ---- feature vectors ----

v1::FeatureVector Features(std::vector<float> values) {
  v1::FeatureVector features;
  features.mutable_values()->Add(values.begin(), values.end());
  return features;
}

TEST(FeaturesTest, FiniteValuesAreAccepted) {
  EXPECT_OK(ValidateFeatures(Features({0.0f, -0.0f, 1.5f, std::numeric_limits<float>::max(),
                                       std::numeric_limits<float>::lowest(),
                                       std::numeric_limits<float>::denorm_min()})));
}

TEST(FeaturesTest, NanIsRefusedNamingItsIndex) {
  EXPECT_THAT(ValidateFeatures(Features({1, 2, 3, std::nanf(""), 5})),
              StatusIs(absl::StatusCode::kInvalidArgument,
                       HasSubstr("observation.features.values[3]")));
}

TEST(FeaturesTest, InfinitiesAreRefusedNamingTheirIndex) {
  EXPECT_THAT(ValidateFeatures(Features({std::numeric_limits<float>::infinity()})),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("values[0]")));
  EXPECT_THAT(ValidateFeatures(Features({1, -std::numeric_limits<float>::infinity()})),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("values[1]")));
}

TEST(FeaturesTest, EmptyVectorIsRefused) {
  EXPECT_THAT(ValidateFeatures(v1::FeatureVector()),
              StatusIs(absl::StatusCode::kInvalidArgument,
                       HasSubstr("observation.features.values: empty")));
}

TEST(FeaturesTest, PackIsLittleEndianFloat32) {
  const std::vector<float> values = {1.0f, -2.0f};
  EXPECT_EQ(PackFeatures(values), std::string("\x00\x00\x80\x3f\x00\x00\x00\xc0", 8));
  EXPECT_EQ(PackFeatures({}), "");
}

TEST(FeaturesTest, PackThenUnpackIsBitExact) {
  const std::vector<uint32_t> bits = {
      0x00000000u,  // +0
      0x80000000u,  // -0
      0x00000001u,  // smallest denormal
      0x807fffffu,  // largest negative denormal
      0x7f7fffffu,  // max
      0xff7fffffu,  // lowest
      0x3eaaaaabu,  // 1/3
      0x7fc00001u,  // a NaN with a payload: packing is a copy, not arithmetic
      0x7f800000u,  // +inf
  };
  std::vector<float> values;
  for (uint32_t b : bits) values.push_back(std::bit_cast<float>(b));
  const std::string blob = PackFeatures(values);
  ASSERT_EQ(blob.size(), 4 * values.size());
  ASSERT_OK_AND_ASSIGN(const std::vector<float> unpacked, UnpackFeatures(blob));
  ASSERT_EQ(unpacked.size(), bits.size());
  for (size_t i = 0; i < bits.size(); ++i) {
    EXPECT_EQ(std::bit_cast<uint32_t>(unpacked[i]), bits[i]) << "value " << i;
  }
}

TEST(FeaturesTest, UnpackOfAnEmptyBlobIsAnEmptyVector) {
  ASSERT_OK_AND_ASSIGN(const std::vector<float> values, UnpackFeatures(""));
  EXPECT_TRUE(values.empty());
}

TEST(FeaturesTest, UnpackOfABlobThatIsNotWholeFloatsIsDataLoss) {
  for (size_t size : {1u, 2u, 3u, 5u, 13u}) {
    EXPECT_THAT(UnpackFeatures(std::string(size, '\0')),
                StatusIs(absl::StatusCode::kDataLoss, HasSubstr("not a whole number of floats")))
        << "size " << size;
  }
}

}  // namespace
}  // namespace metaadapt
