// Hand-built image bytes for tests of frame validation: headers that make a
// claim (size, bit depth, colour type) with no image data behind them, as a
// hostile or broken client would send.
#ifndef METAADAPT_TESTS_TESTING_IMAGE_BYTES_H_
#define METAADAPT_TESTS_TESTING_IMAGE_BYTES_H_

#include <cstdint>
#include <string>

namespace metaadapt::testing {

// The PNG chunk CRC (ISO 3309, as in zlib's crc32).
inline uint32_t Crc32(const std::string& bytes) {
  uint32_t crc = 0xFFFFFFFFu;
  for (unsigned char b : bytes) {
    crc ^= b;
    for (int k = 0; k < 8; ++k) crc = (crc >> 1) ^ (0xEDB88320u & (0u - (crc & 1u)));
  }
  return ~crc;
}

inline std::string BigEndian32(uint32_t v) {
  return {static_cast<char>(v >> 24), static_cast<char>(v >> 16), static_cast<char>(v >> 8),
          static_cast<char>(v)};
}

inline std::string PngChunk(const std::string& type, const std::string& body) {
  return BigEndian32(static_cast<uint32_t>(body.size())) + type + body + BigEndian32(Crc32(type + body));
}

// A well-formed PNG header (signature, IHDR with a valid CRC, IEND) that
// claims width x height pixels of the given bit depth and colour type
// (2: RGB, 6: RGBA) and carries none.
inline std::string PngHeaderWith(uint32_t width, uint32_t height, int bit_depth, int colour_type) {
  const std::string ihdr = BigEndian32(width) + BigEndian32(height) +
                           std::string{static_cast<char>(bit_depth), static_cast<char>(colour_type)} +
                           std::string("\x00\x00\x00", 3);
  return std::string("\x89PNG\r\n\x1a\n", 8) + PngChunk("IHDR", ihdr) + PngChunk("IEND", "");
}

inline std::string PngHeaderClaiming(uint32_t width, uint32_t height) {
  return PngHeaderWith(width, height, 8, 2);
}

// A JPEG start-of-frame header (baseline SOF0, 3 components) claiming
// width x height samples of `precision` bits, then junk instead of scan data.
inline std::string JpegHeaderClaiming(int width, int height, int precision = 8) {
  std::string sof("\xff\xd8\xff\xc0\x00\x11", 6);
  sof += static_cast<char>(precision);
  sof += static_cast<char>(height >> 8);
  sof += static_cast<char>(height & 0xff);
  sof += static_cast<char>(width >> 8);
  sof += static_cast<char>(width & 0xff);
  sof += '\x03';
  return sof + std::string(200, '\x5a');
}

}  // namespace metaadapt::testing

#endif  // METAADAPT_TESTS_TESTING_IMAGE_BYTES_H_
