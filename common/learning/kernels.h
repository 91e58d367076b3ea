// The two hot loops of the learning core, hand-vectorised, and the fixed
// row blocking that makes their multithreaded reductions deterministic.
//
// Every pass over S in policy.cc and importance_weights.cc is one of:
//   AccumulateWeightedRows:  acc += C^T S    (C: n x m, acc: m x d)
//   RowDots:                 T = S U^T       (U: m x d,  T: n x m)
// with m = A or A - 1 (a handful of actions), d in the hundreds, n in the
// tens of thousands. Both read S once and do m multiply-adds per element.
//
// Instruction sets: one source, written with GCC vector extensions, is
// compiled three times: 4 lanes (the build's baseline, x86-64-v3 by default:
// METAADAPT_MARCH), 8 lanes for AVX2 + FMA and 16 lanes for AVX-512F. The
// widest the CPU supports is chosen at run time (CurrentIsa()), so one
// binary uses what each machine has. The variants add in different orders
// (lane count, FMA), so results are bitwise reproducible on one machine and
// instruction set, not across them.
//
// Internal to common/learning: callers use policy.h and importance_weights.h.
#ifndef METAADAPT_COMMON_LEARNING_KERNELS_H_
#define METAADAPT_COMMON_LEARNING_KERNELS_H_

#include <cstdint>
#include <cstring>
#include <functional>
#include <vector>

#include "common/thread_pool.h"

namespace metaadapt::learning::internal {

// Reductions over rows are summed per block of kBlockRows rows, and the
// block partials in block order: the result does not depend on how many
// threads ran the blocks.
inline constexpr int64_t kBlockRows = 1024;

inline int64_t NumBlocks(int64_t n) { return (n + kBlockRows - 1) / kBlockRows; }

// Calls fn(block, begin, end) for every block of [0, n), in parallel on
// `pool` (its workers and the calling thread) or inline if pool is null.
void ForEachBlock(ThreadPool* pool, int64_t n,
                  const std::function<void(int64_t block, int64_t begin, int64_t end)>& fn);

enum class Isa { kGeneric, kAvx2Fma, kAvx512 };
const char* IsaName(Isa isa);
// The instruction set the kernels run with: the best the CPU supports,
// unless overridden. SetIsa fails (returns false) if the CPU lacks it; it
// is process-wide (tests and benchmarks use it to compare variants).
Isa CurrentIsa();
bool SetIsa(Isa isa);
// Every instruction set this CPU can run, narrowest first.
std::vector<Isa> SupportedIsas();

// acc[a, j] += sum_i C[i, a] * S[i, j]   for a < m, j < d, i < n.
// S: n x d with row stride lds; C: n x m with row stride ldc; acc: m x d
// (contiguous, row-major).
void AccumulateWeightedRows(const float* S, int64_t lds, int64_t n, int d, const float* C,
                            int64_t ldc, int m, float* acc);

// T[i, a] = sum_j U[a, j] * S[i, j]   for i < n, a < m.
// S: n x d with row stride lds; U: m x d (contiguous); T: n x m with row
// stride ldt.
void RowDots(const float* S, int64_t lds, int64_t n, int d, const float* U, int m, float* T,
             int64_t ldt);

// The same two kernels over S stored as bfloat16 (the high 16 bits of each
// float32; ToBf16 below): half the bytes per pass, products and sums in
// float32. Only S is reduced; C, U, acc and T stay float32.
void AccumulateWeightedRows(const uint16_t* S, int64_t lds, int64_t n, int d, const float* C,
                            int64_t ldc, int m, float* acc);
void RowDots(const uint16_t* S, int64_t lds, int64_t n, int d, const float* U, int m, float* T,
             int64_t ldt);

// Asks for row `row` of S (d entries of E) to be brought into L2, for a
// caller that will read it after other work (the fused p-step prefetches
// its next sub-block while it works on the current one).
template <typename E>
inline void PrefetchRowToL2(const E* row, int d) {
  const char* p = reinterpret_cast<const char*>(row);
  const int64_t bytes = int64_t{d} * static_cast<int64_t>(sizeof(E));
  for (int64_t b = 0; b < bytes; b += 64) __builtin_prefetch(p + b, 0, 1);
}

// float32 -> bfloat16, rounding to nearest even (NaN stays NaN); and back
// (exact).
inline uint16_t ToBf16(float x) {
  uint32_t bits;
  std::memcpy(&bits, &x, sizeof(bits));
  if ((bits & 0x7fffffffu) > 0x7f800000u) return static_cast<uint16_t>((bits >> 16) | 0x40);
  bits += 0x7fffu + ((bits >> 16) & 1u);
  return static_cast<uint16_t>(bits >> 16);
}
inline float Bf16ToFloat(uint16_t h) {
  const uint32_t bits = uint32_t{h} << 16;
  float x;
  std::memcpy(&x, &bits, sizeof(x));
  return x;
}

}  // namespace metaadapt::learning::internal

#endif  // METAADAPT_COMMON_LEARNING_KERNELS_H_
