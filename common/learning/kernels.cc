#include "common/learning/kernels.h"

#include <algorithm>
#include <atomic>
#include <vector>

namespace metaadapt::learning::internal {
namespace {

#define METAADAPT_ALWAYS_INLINE __attribute__((always_inline)) inline

// GCC/Clang vector extensions: one source, compiled for 4 lanes (SSE2) and
// 8 lanes (AVX2). Rows of S start at any float offset, so every load and
// store goes through memcpy (compiled to one unaligned move): attributes
// lowering a vector type's alignment do not survive as template arguments.
typedef float Vec4 __attribute__((vector_size(16)));
typedef float Vec8 __attribute__((vector_size(32)));
typedef float Vec16 __attribute__((vector_size(64)));
#define METAADAPT_LOADU(V, name, src) \
  V name;                             \
  __builtin_memcpy(&name, (src), sizeof(V))
#define METAADAPT_STOREU(dst, value) __builtin_memcpy((dst), &(value), sizeof(value))

// kMaxM: m up to this is unrolled at compile time (A <= 8 actions).
constexpr int kMaxM = 8;

// Rows are taken four at a time so that each accumulator load/store serves
// four multiply-adds; the m accumulator rows (m x d floats) stay in L1.
template <typename V, int M>
METAADAPT_ALWAYS_INLINE void AccumulateImpl(const float* __restrict S, int64_t lds, int64_t n,
                                            int d, const float* __restrict C, int64_t ldc,
                                            float* __restrict acc) {
  constexpr int L = sizeof(V) / sizeof(float);
  const int dv = d / L * L;
  int64_t i = 0;
  for (; i + 4 <= n; i += 4) {
    const float* s0 = S + i * lds;
    const float* s1 = s0 + lds;
    const float* s2 = s1 + lds;
    const float* s3 = s2 + lds;
    float w[4][M];
    for (int r = 0; r < 4; ++r) {
      for (int a = 0; a < M; ++a) w[r][a] = C[(i + r) * ldc + a];
    }
    int j = 0;
    for (; j < dv; j += L) {
      METAADAPT_LOADU(V, x0, s0 + j);
      METAADAPT_LOADU(V, x1, s1 + j);
      METAADAPT_LOADU(V, x2, s2 + j);
      METAADAPT_LOADU(V, x3, s3 + j);
      for (int a = 0; a < M; ++a) {
        METAADAPT_LOADU(V, c, acc + a * d + j);
        c = c + w[0][a] * x0 + w[1][a] * x1 + w[2][a] * x2 + w[3][a] * x3;
        METAADAPT_STOREU(acc + a * d + j, c);
      }
    }
    for (; j < d; ++j) {
      for (int a = 0; a < M; ++a) {
        acc[a * d + j] += w[0][a] * s0[j] + w[1][a] * s1[j] + w[2][a] * s2[j] + w[3][a] * s3[j];
      }
    }
  }
  for (; i < n; ++i) {
    const float* s = S + i * lds;
    for (int a = 0; a < M; ++a) {
      const float w = C[i * ldc + a];
      float* c = acc + a * d;
      for (int j = 0; j < d; ++j) c[j] += w * s[j];
    }
  }
}

// The sum of a vector's lanes, folding halves (16 -> 8 -> 4 lanes) with
// vector adds, then 4 scalar adds: a scalar loop over 16 lanes would cost
// as much as the dot product it finishes.
template <typename V>
METAADAPT_ALWAYS_INLINE float HorizontalSum(V v) {
  constexpr int L = sizeof(V) / sizeof(float);
  if constexpr (L == 16) {
    Vec8 lo, hi;
    __builtin_memcpy(&lo, &v, sizeof(Vec8));
    __builtin_memcpy(&hi, reinterpret_cast<const char*>(&v) + sizeof(Vec8), sizeof(Vec8));
    return HorizontalSum<Vec8>(lo + hi);
  } else if constexpr (L == 8) {
    Vec4 lo, hi;
    __builtin_memcpy(&lo, &v, sizeof(Vec4));
    __builtin_memcpy(&hi, reinterpret_cast<const char*>(&v) + sizeof(Vec4), sizeof(Vec4));
    return HorizontalSum<Vec4>(lo + hi);
  } else {
    return (v[0] + v[2]) + (v[1] + v[3]);
  }
}

// RB rows at a time, RB x m vector accumulators: each load of U (m x d,
// in L1) serves RB multiply-adds, so the loop is not bound by loads.
// RB = 4 where there are 32 vector registers (AVX-512), 2 otherwise.
template <typename V, int M>
METAADAPT_ALWAYS_INLINE void RowDotsImpl(const float* __restrict S, int64_t lds, int64_t n, int d,
                                         const float* __restrict U, float* __restrict T,
                                         int64_t ldt) {
  constexpr int L = sizeof(V) / sizeof(float);
  constexpr int RB = L == 16 ? 4 : 2;
  const int dv = d / L * L;
  int64_t i = 0;
  for (; i + RB <= n; i += RB) {
    const float* s[RB];
    for (int r = 0; r < RB; ++r) s[r] = S + (i + r) * lds;
    V t[RB][M];
    for (int r = 0; r < RB; ++r) {
      for (int a = 0; a < M; ++a) t[r][a] = V{};
    }
    for (int j = 0; j < dv; j += L) {
      V x[RB];
      for (int r = 0; r < RB; ++r) __builtin_memcpy(&x[r], s[r] + j, sizeof(V));
      for (int a = 0; a < M; ++a) {
        METAADAPT_LOADU(V, u, U + a * d + j);
        for (int r = 0; r < RB; ++r) t[r][a] += u * x[r];
      }
    }
    for (int r = 0; r < RB; ++r) {
      for (int a = 0; a < M; ++a) {
        float sum = HorizontalSum(t[r][a]);
        for (int j = dv; j < d; ++j) sum += U[a * d + j] * s[r][j];
        T[(i + r) * ldt + a] = sum;
      }
    }
  }
  for (; i < n; ++i) {
    const float* s = S + i * lds;
    V t[M];
    for (int a = 0; a < M; ++a) t[a] = V{};
    for (int j = 0; j < dv; j += L) {
      METAADAPT_LOADU(V, x, s + j);
      for (int a = 0; a < M; ++a) {
        METAADAPT_LOADU(V, u, U + a * d + j);
        t[a] += u * x;
      }
    }
    for (int a = 0; a < M; ++a) {
      float sum = HorizontalSum(t[a]);
      for (int j = dv; j < d; ++j) sum += U[a * d + j] * s[j];
      T[i * ldt + a] = sum;
    }
  }
}

// m > kMaxM: plain loops (not a case the project has; kept correct).
void AccumulateGenericM(const float* S, int64_t lds, int64_t n, int d, const float* C, int64_t ldc,
                        int m, float* acc) {
  for (int64_t i = 0; i < n; ++i) {
    for (int a = 0; a < m; ++a) {
      const float w = C[i * ldc + a];
      for (int j = 0; j < d; ++j) acc[a * d + j] += w * S[i * lds + j];
    }
  }
}

void RowDotsGenericM(const float* S, int64_t lds, int64_t n, int d, const float* U, int m, float* T,
                     int64_t ldt) {
  for (int64_t i = 0; i < n; ++i) {
    for (int a = 0; a < m; ++a) {
      float sum = 0.0f;
      for (int j = 0; j < d; ++j) sum += U[a * d + j] * S[i * lds + j];
      T[i * ldt + a] = sum;
    }
  }
}

// Dispatch on m, instantiating each Impl for M = 1..kMaxM.
template <typename V>
METAADAPT_ALWAYS_INLINE void AccumulateDispatch(const float* S, int64_t lds, int64_t n, int d,
                                                const float* C, int64_t ldc, int m, float* acc) {
  switch (m) {
    case 1: return AccumulateImpl<V, 1>(S, lds, n, d, C, ldc, acc);
    case 2: return AccumulateImpl<V, 2>(S, lds, n, d, C, ldc, acc);
    case 3: return AccumulateImpl<V, 3>(S, lds, n, d, C, ldc, acc);
    case 4: return AccumulateImpl<V, 4>(S, lds, n, d, C, ldc, acc);
    case 5: return AccumulateImpl<V, 5>(S, lds, n, d, C, ldc, acc);
    case 6: return AccumulateImpl<V, 6>(S, lds, n, d, C, ldc, acc);
    case 7: return AccumulateImpl<V, 7>(S, lds, n, d, C, ldc, acc);
    case 8: return AccumulateImpl<V, 8>(S, lds, n, d, C, ldc, acc);
    default: return AccumulateGenericM(S, lds, n, d, C, ldc, m, acc);
  }
}

template <typename V>
METAADAPT_ALWAYS_INLINE void RowDotsDispatch(const float* S, int64_t lds, int64_t n, int d,
                                             const float* U, int m, float* T, int64_t ldt) {
  switch (m) {
    case 1: return RowDotsImpl<V, 1>(S, lds, n, d, U, T, ldt);
    case 2: return RowDotsImpl<V, 2>(S, lds, n, d, U, T, ldt);
    case 3: return RowDotsImpl<V, 3>(S, lds, n, d, U, T, ldt);
    case 4: return RowDotsImpl<V, 4>(S, lds, n, d, U, T, ldt);
    case 5: return RowDotsImpl<V, 5>(S, lds, n, d, U, T, ldt);
    case 6: return RowDotsImpl<V, 6>(S, lds, n, d, U, T, ldt);
    case 7: return RowDotsImpl<V, 7>(S, lds, n, d, U, T, ldt);
    case 8: return RowDotsImpl<V, 8>(S, lds, n, d, U, T, ldt);
    default: return RowDotsGenericM(S, lds, n, d, U, m, T, ldt);
  }
}

void AccumulateGeneric(const float* S, int64_t lds, int64_t n, int d, const float* C, int64_t ldc,
                       int m, float* acc) {
  AccumulateDispatch<Vec4>(S, lds, n, d, C, ldc, m, acc);
}
void RowDotsGeneric(const float* S, int64_t lds, int64_t n, int d, const float* U, int m, float* T,
                    int64_t ldt) {
  RowDotsDispatch<Vec4>(S, lds, n, d, U, m, T, ldt);
}

#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
#define METAADAPT_HAVE_AVX2_KERNELS 1
__attribute__((target("avx2,fma"))) void AccumulateAvx2(const float* S, int64_t lds, int64_t n,
                                                        int d, const float* C, int64_t ldc, int m,
                                                        float* acc) {
  AccumulateDispatch<Vec8>(S, lds, n, d, C, ldc, m, acc);
}
__attribute__((target("avx2,fma"))) void RowDotsAvx2(const float* S, int64_t lds, int64_t n, int d,
                                                     const float* U, int m, float* T, int64_t ldt) {
  RowDotsDispatch<Vec8>(S, lds, n, d, U, m, T, ldt);
}
// AVX-512F with 16-lane vectors: S rows of d = 288 are 18 vectors each.
__attribute__((target("avx512f,avx2,fma"))) void AccumulateAvx512(const float* S, int64_t lds,
                                                                  int64_t n, int d, const float* C,
                                                                  int64_t ldc, int m, float* acc) {
  AccumulateDispatch<Vec16>(S, lds, n, d, C, ldc, m, acc);
}
__attribute__((target("avx512f,avx2,fma"))) void RowDotsAvx512(const float* S, int64_t lds,
                                                               int64_t n, int d, const float* U,
                                                               int m, float* T, int64_t ldt) {
  RowDotsDispatch<Vec16>(S, lds, n, d, U, m, T, ldt);
}
bool CpuHasAvx2Fma() {
  __builtin_cpu_init();  // in case this runs before the runtime's own initialisation
  return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
}
bool CpuHasAvx512() {
  __builtin_cpu_init();
  return CpuHasAvx2Fma() && __builtin_cpu_supports("avx512f");
}
#else
bool CpuHasAvx2Fma() { return false; }
bool CpuHasAvx512() { return false; }
#endif

bool CpuHas(Isa isa) {
  switch (isa) {
    case Isa::kGeneric: return true;
    case Isa::kAvx2Fma: return CpuHasAvx2Fma();
    case Isa::kAvx512: return CpuHasAvx512();
  }
  return false;
}

Isa BestIsa() {
  return CpuHasAvx512() ? Isa::kAvx512 : CpuHasAvx2Fma() ? Isa::kAvx2Fma : Isa::kGeneric;
}

std::atomic<Isa>& ActiveIsa() {
  static std::atomic<Isa> isa{BestIsa()};
  return isa;
}

}  // namespace

void ForEachBlock(ThreadPool* pool, int64_t n,
                  const std::function<void(int64_t, int64_t, int64_t)>& fn) {
  const int64_t blocks = NumBlocks(n);
  auto run = [&](int64_t first, int64_t last) {
    for (int64_t b = first; b < last; ++b) {
      fn(b, b * kBlockRows, std::min(n, (b + 1) * kBlockRows));
    }
  };
  if (pool == nullptr || blocks <= 1) {
    run(0, blocks);
    return;
  }
  pool->ParallelFor(blocks, 1, run);
}

const char* IsaName(Isa isa) {
  switch (isa) {
    case Isa::kGeneric: return "generic (4 lanes)";
    case Isa::kAvx2Fma: return "avx2+fma (8 lanes)";
    case Isa::kAvx512: return "avx512f (16 lanes)";
  }
  return "unknown";
}

Isa CurrentIsa() { return ActiveIsa().load(std::memory_order_relaxed); }

std::vector<Isa> SupportedIsas() {
  std::vector<Isa> isas;
  for (Isa isa : {Isa::kGeneric, Isa::kAvx2Fma, Isa::kAvx512}) {
    if (CpuHas(isa)) isas.push_back(isa);
  }
  return isas;
}

bool SetIsa(Isa isa) {
  if (!CpuHas(isa)) return false;
  ActiveIsa().store(isa, std::memory_order_relaxed);
  return true;
}

void AccumulateWeightedRows(const float* S, int64_t lds, int64_t n, int d, const float* C,
                            int64_t ldc, int m, float* acc) {
#ifdef METAADAPT_HAVE_AVX2_KERNELS
  switch (CurrentIsa()) {
    case Isa::kAvx512: return AccumulateAvx512(S, lds, n, d, C, ldc, m, acc);
    case Isa::kAvx2Fma: return AccumulateAvx2(S, lds, n, d, C, ldc, m, acc);
    case Isa::kGeneric: break;
  }
#endif
  AccumulateGeneric(S, lds, n, d, C, ldc, m, acc);
}

void RowDots(const float* S, int64_t lds, int64_t n, int d, const float* U, int m, float* T,
             int64_t ldt) {
#ifdef METAADAPT_HAVE_AVX2_KERNELS
  switch (CurrentIsa()) {
    case Isa::kAvx512: return RowDotsAvx512(S, lds, n, d, U, m, T, ldt);
    case Isa::kAvx2Fma: return RowDotsAvx2(S, lds, n, d, U, m, T, ldt);
    case Isa::kGeneric: break;
  }
#endif
  RowDotsGeneric(S, lds, n, d, U, m, T, ldt);
}

}  // namespace metaadapt::learning::internal
