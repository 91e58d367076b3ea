// Tensor conventions of the world-model layer library (PAPER.md section 1).
//
// A batch of N images of C channels, H rows and W columns is one row-major
// float matrix  X: N x (C * H * W), row n is sample n in CHW order:
//   X(n, (c * H + y) * W + x)  = channel c, row y, column x of sample n.
// That is NCHW, row-major, each sample one contiguous row, as the learning
// core's matrices whose rows are samples (common/learning/eigen.h). A batch
// of vectors (Dense, LSTM, losses) is X: N x d. Sequences (LSTM) stack the
// steps: X: (T * N) x d, rows [t * N, (t + 1) * N) are step t.
//
// Layers own their outputs and scratch: Forward returns a reference to a
// buffer the layer keeps until its next Forward, and buffers are resized
// only when the batch size changes, so that the steady state allocates no
// large block (first-touch page faults cost ~12 us per 4 KiB here).
// Parameters live in one flat VectorF per layer (parameters(), gradients())
// so that learning::Adam steps them directly; accessors map them as
// matrices. Backward overwrites gradients() (it does not accumulate).
//
// Threading: a layer built with a ThreadPool* splits its work over the
// batch (per-sample GEMMs, im2col and col2im) and its parameter-gradient
// GEMMs over blocks of kGemmGrain output rows or columns. No reduction
// depends on the number of threads: results are bitwise equal with any
// pool size, including none (tests/world_model/determinism_test.cc).
#ifndef METAADAPT_COMMON_WORLD_MODEL_TENSOR_H_
#define METAADAPT_COMMON_WORLD_MODEL_TENSOR_H_

#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <string>

#include "common/learning/eigen.h"

// Preconditions of the layers (shapes of the matrices passed in) are
// programmer errors: checked in every build mode, abort with the message.
// Options are validated by Status-returning Create() functions instead.
#define METAADAPT_WM_CHECK(cond, msg)                                          \
  do {                                                                         \
    if (!(cond)) {                                                             \
      std::fprintf(stderr, "%s:%d: check failed: %s: %s\n", __FILE__, __LINE__, \
                   #cond, msg);                                                \
      std::abort();                                                            \
    }                                                                          \
  } while (0)

namespace metaadapt::world_model {

using learning::ConstMatrixRef;
using learning::ConstMatrixRMMap;
using learning::ConstVectorFMap;
using learning::ConstVectorRef;
using learning::MatrixRM;
using learning::MatrixRMd;
using learning::MatrixRMMap;
using learning::VectorF;
using learning::VectorFMap;

// A writable view of a row-major matrix or of a block of rows/columns of
// one (inner stride 1, any outer stride).
using MatrixRef = Eigen::Ref<MatrixRM>;

// The shape of one sample of an image batch: C x H x W.
struct Shape3 {
  int channels = 0;
  int height = 0;
  int width = 0;

  int64_t size() const { return int64_t{channels} * height * width; }
  int64_t plane() const { return int64_t{height} * width; }
  bool operator==(const Shape3&) const = default;
  std::string ToString() const;  // "3x64x64" (C x H x W)
};

// Output side of a valid (unpadded) convolution: floor((in - k) / s) + 1;
// 0 if in < k. Input rows and columns past the last window are unused.
inline int ConvOutputSize(int in, int kernel, int stride) {
  return in < kernel ? 0 : (in - kernel) / stride + 1;
}
// Output side of a transposed convolution: (in - 1) * s + k.
inline int ConvTransposeOutputSize(int in, int kernel, int stride) {
  return (in - 1) * stride + kernel;
}

// im2col for one sample: x: C x H x W (contiguous) to
//   col: (C * k * k) x (OH * OW), row (c * k + i) * k + j, column oy * OW + ox
//   holds x(c, oy * s + i, ox * s + j).
// col has row stride ldcol (>= OH * OW) so that it may be a column block of
// a batch-wide matrix.
void Im2Col(const float* x, const Shape3& in, int kernel, int stride, float* col, int64_t ldcol);

// col2im, the adjoint of Im2Col: x = 0, then x(c, oy * s + i, ox * s + j) +=
// col(row, column) for every entry. Sums in a fixed order.
void Col2Im(const float* col, int64_t ldcol, const Shape3& in, int kernel, int stride, float* x);

}  // namespace metaadapt::world_model

#endif  // METAADAPT_COMMON_WORLD_MODEL_TENSOR_H_
