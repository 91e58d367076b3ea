#include "common/world_model/tensor.h"

#include <cstring>

#include "absl/strings/str_cat.h"

namespace metaadapt::world_model {

std::string Shape3::ToString() const { return absl::StrCat(channels, "x", height, "x", width); }

void Im2Col(const float* x, const Shape3& in, int kernel, int stride, float* col, int64_t ldcol) {
  const int oh = ConvOutputSize(in.height, kernel, stride);
  const int ow = ConvOutputSize(in.width, kernel, stride);
  for (int c = 0; c < in.channels; ++c) {
    const float* plane = x + c * in.plane();
    for (int i = 0; i < kernel; ++i) {
      for (int j = 0; j < kernel; ++j) {
        float* row = col + ((int64_t{c} * kernel + i) * kernel + j) * ldcol;
        for (int oy = 0; oy < oh; ++oy) {
          const float* src = plane + int64_t{oy * stride + i} * in.width + j;
          float* dst = row + int64_t{oy} * ow;
          if (stride == 1) {
            std::memcpy(dst, src, sizeof(float) * ow);
          } else {
            for (int ox = 0; ox < ow; ++ox) dst[ox] = src[int64_t{ox} * stride];
          }
        }
      }
    }
  }
}

void Col2Im(const float* col, int64_t ldcol, const Shape3& in, int kernel, int stride, float* x) {
  const int oh = ConvOutputSize(in.height, kernel, stride);
  const int ow = ConvOutputSize(in.width, kernel, stride);
  std::memset(x, 0, sizeof(float) * in.size());
  for (int c = 0; c < in.channels; ++c) {
    float* plane = x + c * in.plane();
    for (int i = 0; i < kernel; ++i) {
      for (int j = 0; j < kernel; ++j) {
        const float* row = col + ((int64_t{c} * kernel + i) * kernel + j) * ldcol;
        for (int oy = 0; oy < oh; ++oy) {
          float* dst = plane + int64_t{oy * stride + i} * in.width + j;
          const float* src = row + int64_t{oy} * ow;
          for (int ox = 0; ox < ow; ++ox) dst[int64_t{ox} * stride] += src[ox];
        }
      }
    }
  }
}

}  // namespace metaadapt::world_model
