#include "common/learning/kernels.h"

#include <algorithm>
#include <atomic>
#include <vector>

namespace metaadapt::learning::internal {
namespace {

#define METAADAPT_ALWAYS_INLINE __attribute__((always_inline)) inline

// GCC/Clang vector extensions: one source, compiled for 4 lanes (with the
// build's -march, x86-64-v3 by default, so its 16-byte vectors use VEX
// encodings), 8 lanes (AVX2 + FMA) and 16 lanes (AVX-512F). Rows of S start at any float offset, so every load and
// store goes through memcpy (compiled to one unaligned move): attributes
// lowering a vector type's alignment do not survive as template arguments.
typedef float Vec4 __attribute__((vector_size(16)));
typedef float Vec8 __attribute__((vector_size(32)));
typedef float Vec16 __attribute__((vector_size(64)));
#define METAADAPT_LOADU(V, name, src) \
  V name;                             \
  __builtin_memcpy(&name, (src), sizeof(V))
#define METAADAPT_STOREU(dst, value) __builtin_memcpy((dst), &(value), sizeof(value))

// Loads L consecutive elements of a row as a float vector: floats as they
// are, bfloat16 (the high half of a float32) widened by a 16-bit shift.
// (Out-parameters, not return values: a 64-byte vector returned by value
// from code not compiled for AVX-512 changes the ABI, and GCC warns.)
typedef uint16_t Bf16x4 __attribute__((vector_size(8)));
typedef uint16_t Bf16x8 __attribute__((vector_size(16)));
typedef uint16_t Bf16x16 __attribute__((vector_size(32)));
typedef uint32_t U32x4 __attribute__((vector_size(16)));
typedef uint32_t U32x8 __attribute__((vector_size(32)));
typedef uint32_t U32x16 __attribute__((vector_size(64)));
template <int L> struct Bf16Lanes;
template <> struct Bf16Lanes<4> { typedef Bf16x4 Half; typedef U32x4 Wide; };
template <> struct Bf16Lanes<8> { typedef Bf16x8 Half; typedef U32x8 Wide; };
template <> struct Bf16Lanes<16> { typedef Bf16x16 Half; typedef U32x16 Wide; };

template <typename V>
METAADAPT_ALWAYS_INLINE void LoadRow(V* out, const float* src) {
  __builtin_memcpy(out, src, sizeof(V));
}
template <typename V>
METAADAPT_ALWAYS_INLINE void LoadRow(V* out, const uint16_t* src) {
  using Lanes = Bf16Lanes<sizeof(V) / sizeof(float)>;
  typename Lanes::Half h;
  __builtin_memcpy(&h, src, sizeof(h));
  const typename Lanes::Wide w = __builtin_convertvector(h, typename Lanes::Wide) << 16;
  __builtin_memcpy(out, &w, sizeof(V));
}
METAADAPT_ALWAYS_INLINE float ToFloat(float x) { return x; }
METAADAPT_ALWAYS_INLINE float ToFloat(uint16_t x) { return Bf16ToFloat(x); }

// kMaxM: m up to this is unrolled at compile time (A <= 8 actions).
constexpr int kMaxM = 8;

// Rows are taken four at a time so that each accumulator load/store serves
// four multiply-adds; the m accumulator rows (m x d floats) stay in L1.
template <typename V, int M, typename E>
METAADAPT_ALWAYS_INLINE void AccumulateImpl(const E* __restrict S, int64_t lds, int64_t n,
                                            int d, const float* __restrict C, int64_t ldc,
                                            float* __restrict acc) {
  constexpr int L = sizeof(V) / sizeof(float);
  const int dv = d / L * L;
  int64_t i = 0;
  for (; i + 4 <= n; i += 4) {
    const E* s0 = S + i * lds;
    const E* s1 = s0 + lds;
    const E* s2 = s1 + lds;
    const E* s3 = s2 + lds;
    float w[4][M];
    for (int r = 0; r < 4; ++r) {
      for (int a = 0; a < M; ++a) w[r][a] = C[(i + r) * ldc + a];
    }
    int j = 0;
    for (; j < dv; j += L) {
      V x0, x1, x2, x3;
      LoadRow(&x0, s0 + j);
      LoadRow(&x1, s1 + j);
      LoadRow(&x2, s2 + j);
      LoadRow(&x3, s3 + j);
      for (int a = 0; a < M; ++a) {
        METAADAPT_LOADU(V, c, acc + a * d + j);
        c = c + w[0][a] * x0 + w[1][a] * x1 + w[2][a] * x2 + w[3][a] * x3;
        METAADAPT_STOREU(acc + a * d + j, c);
      }
    }
    for (; j < d; ++j) {
      for (int a = 0; a < M; ++a) {
        acc[a * d + j] += w[0][a] * ToFloat(s0[j]) + w[1][a] * ToFloat(s1[j]) +
                          w[2][a] * ToFloat(s2[j]) + w[3][a] * ToFloat(s3[j]);
      }
    }
  }
  for (; i < n; ++i) {
    const E* s = S + i * lds;
    for (int a = 0; a < M; ++a) {
      const float w = C[i * ldc + a];
      float* c = acc + a * d;
      for (int j = 0; j < d; ++j) c[j] += w * ToFloat(s[j]);
    }
  }
}

// The sum of a vector's lanes, folding halves (16 -> 8 -> 4 lanes) with
// vector adds, then 4 scalar adds: a scalar loop over 16 lanes would cost
// as much as the dot product it finishes.
template <typename V>
METAADAPT_ALWAYS_INLINE float HorizontalSum(const V& v) {
  constexpr int L = sizeof(V) / sizeof(float);
  if constexpr (L == 16) {
    Vec8 lo, hi;
    __builtin_memcpy(&lo, &v, sizeof(Vec8));
    __builtin_memcpy(&hi, reinterpret_cast<const char*>(&v) + sizeof(Vec8), sizeof(Vec8));
    const Vec8 sum = lo + hi;
    return HorizontalSum(sum);
  } else if constexpr (L == 8) {
    Vec4 lo, hi;
    __builtin_memcpy(&lo, &v, sizeof(Vec4));
    __builtin_memcpy(&hi, reinterpret_cast<const char*>(&v) + sizeof(Vec4), sizeof(Vec4));
    const Vec4 sum = lo + hi;
    return HorizontalSum(sum);
  } else {
    return (v[0] + v[2]) + (v[1] + v[3]);
  }
}

// RB rows at a time, RB x m vector accumulators: each load of U (m x d,
// in L1) serves RB multiply-adds, so the loop is not bound by loads.
// RB = 4 where there are 32 vector registers (AVX-512), 2 otherwise.
template <typename V, int M, typename E>
METAADAPT_ALWAYS_INLINE void RowDotsImpl(const E* __restrict S, int64_t lds, int64_t n, int d,
                                         const float* __restrict U, float* __restrict T,
                                         int64_t ldt) {
  constexpr int L = sizeof(V) / sizeof(float);
  constexpr int RB = L == 16 ? 4 : 2;
  const int dv = d / L * L;
  int64_t i = 0;
  for (; i + RB <= n; i += RB) {
    const E* s[RB];
    for (int r = 0; r < RB; ++r) s[r] = S + (i + r) * lds;
    V t[RB][M];
    for (int r = 0; r < RB; ++r) {
      for (int a = 0; a < M; ++a) t[r][a] = V{};
    }
    for (int j = 0; j < dv; j += L) {
      V x[RB];
      for (int r = 0; r < RB; ++r) LoadRow(&x[r], s[r] + j);
      for (int a = 0; a < M; ++a) {
        METAADAPT_LOADU(V, u, U + a * d + j);
        for (int r = 0; r < RB; ++r) t[r][a] += u * x[r];
      }
    }
    for (int r = 0; r < RB; ++r) {
      for (int a = 0; a < M; ++a) {
        float sum = HorizontalSum(t[r][a]);
        for (int j = dv; j < d; ++j) sum += U[a * d + j] * ToFloat(s[r][j]);
        T[(i + r) * ldt + a] = sum;
      }
    }
  }
  for (; i < n; ++i) {
    const E* s = S + i * lds;
    V t[M];
    for (int a = 0; a < M; ++a) t[a] = V{};
    for (int j = 0; j < dv; j += L) {
      V x;
      LoadRow(&x, s + j);
      for (int a = 0; a < M; ++a) {
        METAADAPT_LOADU(V, u, U + a * d + j);
        t[a] += u * x;
      }
    }
    for (int a = 0; a < M; ++a) {
      float sum = HorizontalSum(t[a]);
      for (int j = dv; j < d; ++j) sum += U[a * d + j] * ToFloat(s[j]);
      T[i * ldt + a] = sum;
    }
  }
}

// m > kMaxM: plain loops (not a case the project has; kept correct).
template <typename E>
void AccumulateGenericM(const E* S, int64_t lds, int64_t n, int d, const float* C, int64_t ldc,
                        int m, float* acc) {
  for (int64_t i = 0; i < n; ++i) {
    for (int a = 0; a < m; ++a) {
      const float w = C[i * ldc + a];
      for (int j = 0; j < d; ++j) acc[a * d + j] += w * ToFloat(S[i * lds + j]);
    }
  }
}

template <typename E>
void RowDotsGenericM(const E* S, int64_t lds, int64_t n, int d, const float* U, int m, float* T,
                     int64_t ldt) {
  for (int64_t i = 0; i < n; ++i) {
    for (int a = 0; a < m; ++a) {
      float sum = 0.0f;
      for (int j = 0; j < d; ++j) sum += U[a * d + j] * ToFloat(S[i * lds + j]);
      T[i * ldt + a] = sum;
    }
  }
}

// Dispatch on m, instantiating each Impl for M = 1..kMaxM.
template <typename V, typename E>
METAADAPT_ALWAYS_INLINE void AccumulateDispatch(const E* S, int64_t lds, int64_t n, int d,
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

template <typename V, typename E>
METAADAPT_ALWAYS_INLINE void RowDotsDispatch(const E* S, int64_t lds, int64_t n, int d,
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

// One entry point per instruction set and element type (float32 S, or
// bfloat16 S), compiled with that instruction set enabled.
#define METAADAPT_KERNELS(SUFFIX, V, TARGET)                                                     \
  TARGET void Accumulate##SUFFIX(const float* S, int64_t lds, int64_t n, int d, const float* C, \
                                 int64_t ldc, int m, float* acc) {                              \
    AccumulateDispatch<V>(S, lds, n, d, C, ldc, m, acc);                                       \
  }                                                                                             \
  TARGET void Accumulate##SUFFIX(const uint16_t* S, int64_t lds, int64_t n, int d,              \
                                 const float* C, int64_t ldc, int m, float* acc) {              \
    AccumulateDispatch<V>(S, lds, n, d, C, ldc, m, acc);                                       \
  }                                                                                             \
  TARGET void RowDots##SUFFIX(const float* S, int64_t lds, int64_t n, int d, const float* U,    \
                              int m, float* T, int64_t ldt) {                                   \
    RowDotsDispatch<V>(S, lds, n, d, U, m, T, ldt);                                            \
  }                                                                                             \
  TARGET void RowDots##SUFFIX(const uint16_t* S, int64_t lds, int64_t n, int d, const float* U, \
                              int m, float* T, int64_t ldt) {                                   \
    RowDotsDispatch<V>(S, lds, n, d, U, m, T, ldt);                                            \
  }

METAADAPT_KERNELS(Generic, Vec4, )

#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
#define METAADAPT_HAVE_AVX2_KERNELS 1
METAADAPT_KERNELS(Avx2, Vec8, __attribute__((target("avx2,fma"))))
// AVX-512F with 16-lane vectors: S rows of d = 288 are 18 vectors each.
METAADAPT_KERNELS(Avx512, Vec16, __attribute__((target("avx512f,avx2,fma"))))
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

namespace {

template <typename E>
void AccumulateAny(const E* S, int64_t lds, int64_t n, int d, const float* C, int64_t ldc, int m,
                   float* acc) {
#ifdef METAADAPT_HAVE_AVX2_KERNELS
  switch (CurrentIsa()) {
    case Isa::kAvx512: return AccumulateAvx512(S, lds, n, d, C, ldc, m, acc);
    case Isa::kAvx2Fma: return AccumulateAvx2(S, lds, n, d, C, ldc, m, acc);
    case Isa::kGeneric: break;
  }
#endif
  AccumulateGeneric(S, lds, n, d, C, ldc, m, acc);
}

template <typename E>
void RowDotsAny(const E* S, int64_t lds, int64_t n, int d, const float* U, int m, float* T,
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

}  // namespace

void AccumulateWeightedRows(const float* S, int64_t lds, int64_t n, int d, const float* C,
                            int64_t ldc, int m, float* acc) {
  AccumulateAny(S, lds, n, d, C, ldc, m, acc);
}
void AccumulateWeightedRows(const uint16_t* S, int64_t lds, int64_t n, int d, const float* C,
                            int64_t ldc, int m, float* acc) {
  AccumulateAny(S, lds, n, d, C, ldc, m, acc);
}
void RowDots(const float* S, int64_t lds, int64_t n, int d, const float* U, int m, float* T,
             int64_t ldt) {
  RowDotsAny(S, lds, n, d, U, m, T, ldt);
}
void RowDots(const uint16_t* S, int64_t lds, int64_t n, int d, const float* U, int m, float* T,
             int64_t ldt) {
  RowDotsAny(S, lds, n, d, U, m, T, ldt);
}

}  // namespace metaadapt::learning::internal
