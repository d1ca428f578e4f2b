// Runtime selection of an AVX2 build of a hot loop, so the default binary stays portable (no -march=native)
// yet uses 256-bit vectors where the CPU has them. AVX2 alone does not enable FMA, and the extension is
// compiled with -ffp-contract=off, so both variants produce bitwise identical results.
#pragma once

#if defined(__GNUC__)
#define PDMSSD_ALWAYS_INLINE inline __attribute__((always_inline))
#else
#define PDMSSD_ALWAYS_INLINE inline
#endif

#if defined(__GNUC__) && (defined(__x86_64__) || defined(__i386__)) && !defined(__CUDACC__)
#define PDMSSD_SIMD_VARIANTS(name, T, R, params, args)                                 \
  __attribute__((target("avx2"))) static R name##_avx2 params { return name<T> args; } \
  static R name##_base params { return name<T> args; }                                 \
  static inline R simd_##name params {                                                  \
    static const bool avx2 = __builtin_cpu_supports("avx2");                            \
    return avx2 ? name##_avx2 args : name##_base args;                                  \
  }
#else
#define PDMSSD_SIMD_VARIANTS(name, T, R, params, args) \
  static inline R simd_##name params { return name<T> args; }
#endif
