// How the layers split work over a ThreadPool without making any result
// depend on the number of threads.
//
// ForEachSampleRange: per-sample work (each sample computed the same way
// whoever runs it) in one contiguous range of samples per part.
//
// ParallelProduct: C = A * B split over blocks of C. Eigen's GEMM computes
// an entry of C by a sequence of multiply-adds over the depth that depends
// on the depth's blocking (a function of the depth alone) and on which
// register micro-kernel the entry's row and column fall in; that is a
// function of the entry's offset within the product modulo the kernel's
// panel sizes (at most 48 floats wide for AVX-512, 12 for SSE2) and of the
// distance to the product's end. Splitting C at multiples of kGemmGrain,
// with the last block ending at C's end, therefore reproduces the
// unsplit product bit for bit (checked by determinism_test.cc).
#ifndef METAADAPT_COMMON_WORLD_MODEL_PARALLEL_H_
#define METAADAPT_COMMON_WORLD_MODEL_PARALLEL_H_

#include <algorithm>
#include <cstdint>

#include "common/thread_pool.h"
#include "common/world_model/tensor.h"

namespace metaadapt::world_model {

inline constexpr int64_t kGemmGrain = 48;

// Number of parts to split n items into: one per thread (workers + caller),
// at most n / min_items (and at least 1).
inline int NumParts(const ThreadPool* pool, int64_t n, int64_t min_items = 1) {
  if (pool == nullptr || n <= 0) return 1;
  const int64_t by_items = std::max<int64_t>(1, n / std::max<int64_t>(1, min_items));
  return static_cast<int>(std::min<int64_t>(pool->size() + 1, by_items));
}

// Calls fn(part, begin, end) for part < parts over [0, n), part p covering
// [p * n / parts, (p + 1) * n / parts); in parallel when pool is set.
template <typename Fn>
void ForEachPart(ThreadPool* pool, int parts, int64_t n, const Fn& fn) {
  if (parts <= 1 || pool == nullptr) {
    fn(0, int64_t{0}, n);
    return;
  }
  pool->ParallelFor(
      parts, 1,
      [&](int64_t begin, int64_t end) {
        for (int64_t p = begin; p < end; ++p) fn(static_cast<int>(p), p * n / parts, (p + 1) * n / parts);
      },
      parts);
}

// c = a * b (accumulate: c += a * b). a, b: Eigen expressions (matrices,
// maps, blocks, transposes); c: a row-major matrix or block of one. Splits
// c along its longer side in multiples of kGemmGrain.
template <typename A, typename B>
void ParallelProduct(ThreadPool* pool, const A& a, const B& b, MatrixRef c, bool accumulate = false) {
  const int64_t rows = c.rows();
  const int64_t cols = c.cols();
  const bool split_rows = rows >= cols;
  const int64_t units = ((split_rows ? rows : cols) + kGemmGrain - 1) / kGemmGrain;
  // A part gets at least two grains: a single grain is not worth a task.
  const int parts = NumParts(pool, units, 2);
  if (parts <= 1) {
    if (accumulate) {
      c.noalias() += a * b;
    } else {
      c.noalias() = a * b;
    }
    return;
  }
  ForEachPart(pool, parts, units, [&](int, int64_t u0, int64_t u1) {
    const int64_t size = split_rows ? rows : cols;
    const int64_t i0 = u0 * kGemmGrain;
    const int64_t i1 = std::min(size, u1 * kGemmGrain);
    if (split_rows) {
      auto block = c.middleRows(i0, i1 - i0);
      if (accumulate) {
        block.noalias() += a.middleRows(i0, i1 - i0) * b;
      } else {
        block.noalias() = a.middleRows(i0, i1 - i0) * b;
      }
    } else {
      auto block = c.middleCols(i0, i1 - i0);
      if (accumulate) {
        block.noalias() += a * b.middleCols(i0, i1 - i0);
      } else {
        block.noalias() = a * b.middleCols(i0, i1 - i0);
      }
    }
  });
}

}  // namespace metaadapt::world_model

#endif  // METAADAPT_COMMON_WORLD_MODEL_PARALLEL_H_
