// One grouped scale of a set-abstraction layer in one pass (inference): the grouped first layer, the further
// Linear + ReLU layers and the max-pool over each ball's distinct neighbours (group_mlp_max).
//
// The rows of a block of centres (about kBlockRows) stay in cache from the first layer to the pool: no layer
// writes its activations to memory and reads them back, and the last layer's output is reduced to the ball's
// maximum as it is computed. Only a ball's first min(count, K) slots are computed (the ball query repeats the
// first neighbour in the others, which cannot change the maximum). Products run on a 6 x 16 register tile
// (AVX2 + FMA where the CPU has them, portable loops elsewhere) against weights packed once per call into
// panels of 16 output columns; widths that are no multiple of 16 are padded with zero columns. The last layer's
// bias and ReLU follow the pool: both are non-decreasing and IEEE rounding is monotonic, so
// max_k ReLU(y_k + b) = ReLU(max_k y_k + b).
#include "ops.h"

#include <ATen/Parallel.h>

#include "simd_dispatch.h"

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstring>
#include <vector>

#if defined(__GNUC__) && !defined(__clang__) && (defined(__x86_64__) || defined(__i386__)) && !defined(__CUDACC__)
#include <immintrin.h>
#define PDMSSD_MLP_AVX2 1
#endif

namespace {

constexpr int kTileRows = 6;         // rows of the register tile
constexpr int kPanel = 16;           // output columns of a weight panel (two 8-float vectors)
constexpr int64_t kBlockRows = 256;  // rows per block of centres (128-512 measured alike)

// The packed network: layer l maps cin[l] inputs to cpad[l] outputs (c[l] real ones, the rest zero).
struct Packed {
  std::vector<std::vector<float>> panels;  // panels[l]: cpad[l] / 16 panels of (cin[l], 16), row-major
  std::vector<std::vector<float>> bias;    // bias[l]: (cpad[l],), zero-padded
  std::vector<int64_t> cin, c, cpad;
};

Packed pack(const std::vector<at::Tensor>& weights, const std::vector<at::Tensor>& biases, int64_t c1) {
  Packed p;
  int64_t in = c1;  // the first layer's rows are not padded
  for (size_t l = 0; l < weights.size(); ++l) {
    const at::Tensor w = weights[l].contiguous(), bt = biases[l].contiguous();
    const int64_t out = w.size(0), real_in = w.size(1), pad = (out + kPanel - 1) / kPanel * kPanel;
    const float* wp = w.data_ptr<float>();
    std::vector<float> panel(in * pad, 0.f), b(pad, 0.f);
    for (int64_t c0 = 0; c0 < pad; c0 += kPanel) {
      for (int64_t k = 0; k < real_in; ++k) {
        for (int64_t j = 0; j < kPanel && c0 + j < out; ++j) {
          panel[c0 * in + k * kPanel + j] = wp[(c0 + j) * real_in + k];
        }
      }
    }
    std::copy(bt.data_ptr<float>(), bt.data_ptr<float>() + out, b.begin());
    p.panels.push_back(std::move(panel));
    p.bias.push_back(std::move(b));
    p.cin.push_back(in);
    p.c.push_back(out);
    p.cpad.push_back(pad);
    in = pad;
  }
  return p;
}

struct Args {
  const float *pp, *xyz, *ctr, *wt, *fill;
  const int64_t *idx, *count;
  int64_t N, M, K, C1;
  const Packed* net;
  float* out;
};

// Tile::run<R>: acc[i][0:16] = sum_k A[i, k] * P[k, 0:16] for the first R rows; store_relu / max_into: what the
// layers do with a row of it.
namespace portable {
#if defined(__GNUC__)
// 4-float vectors of the compiler's vector extension: SSE on x86, NEON on ARM, whatever the target has
typedef float v4 __attribute__((vector_size(16)));
#endif
struct Tile {
#if defined(__GNUC__)
  struct Acc {
    v4 v[kTileRows][kPanel / 4];
  };
  template <int R>
  static PDMSSD_ALWAYS_INLINE void run(const float* A, int64_t lda, const float* P, int64_t cin, Acc& acc) {
    v4 c[R][kPanel / 4] = {};
    for (int64_t k = 0; k < cin; ++k) {
      v4 w[kPanel / 4];
      std::memcpy(w, P + k * kPanel, sizeof(w));
      for (int i = 0; i < R; ++i) {
        const v4 x = v4{} + A[i * lda + k];  // broadcast
        for (int q = 0; q < kPanel / 4; ++q) c[i][q] += x * w[q];
      }
    }
    for (int i = 0; i < R; ++i) {
      for (int q = 0; q < kPanel / 4; ++q) acc.v[i][q] = c[i][q];
    }
  }
  static PDMSSD_ALWAYS_INLINE const float* row(const Acc& acc, int i) {
    return reinterpret_cast<const float*>(acc.v[i]);
  }
#else
  struct Acc {
    float v[kTileRows][kPanel];
  };
  template <int R>
  static PDMSSD_ALWAYS_INLINE void run(const float* A, int64_t lda, const float* P, int64_t cin, Acc& acc) {
    float c[R][kPanel] = {};
    for (int64_t k = 0; k < cin; ++k) {
      for (int i = 0; i < R; ++i) {
        for (int j = 0; j < kPanel; ++j) c[i][j] += A[i * lda + k] * P[k * kPanel + j];
      }
    }
    for (int i = 0; i < R; ++i) std::copy(c[i], c[i] + kPanel, acc.v[i]);
  }
  static PDMSSD_ALWAYS_INLINE const float* row(const Acc& acc, int i) { return acc.v[i]; }
#endif
  static PDMSSD_ALWAYS_INLINE void store_relu(const Acc& acc, int i, const float* b, float* d) {
    const float* a = row(acc, i);
    for (int j = 0; j < kPanel; ++j) {
      const float v = a[j] + b[j];
      d[j] = v > 0.f ? v : 0.f;
    }
  }
  static PDMSSD_ALWAYS_INLINE void max_into(const Acc& acc, int i, float* d) {
    const float* a = row(acc, i);
    for (int j = 0; j < kPanel; ++j) d[j] = std::max(d[j], a[j]);
  }
};
#include "group_mlp_block.inc"
}  // namespace portable

#ifdef PDMSSD_MLP_AVX2
#pragma GCC push_options
#pragma GCC target("avx2,fma")
namespace avx2 {
struct Tile {
  struct Acc {
    __m256 v[kTileRows][2];
  };
  template <int R>
  static inline __attribute__((always_inline)) void run(const float* A, int64_t lda, const float* P, int64_t cin,
                                                        Acc& acc) {
    __m256 c[R][2];  // in registers: 12 accumulators, 2 weight vectors, 1 broadcast
    for (int i = 0; i < R; ++i) c[i][0] = c[i][1] = _mm256_setzero_ps();
    for (int64_t k = 0; k < cin; ++k) {
      const __m256 w0 = _mm256_loadu_ps(P + k * kPanel), w1 = _mm256_loadu_ps(P + k * kPanel + 8);
#pragma GCC unroll 6
      for (int i = 0; i < R; ++i) {
        const __m256 x = _mm256_broadcast_ss(A + i * lda + k);
        c[i][0] = _mm256_fmadd_ps(x, w0, c[i][0]);
        c[i][1] = _mm256_fmadd_ps(x, w1, c[i][1]);
      }
    }
    for (int i = 0; i < R; ++i) {
      acc.v[i][0] = c[i][0];
      acc.v[i][1] = c[i][1];
    }
  }
  static inline __attribute__((always_inline)) void store_relu(const Acc& acc, int i, const float* b, float* d) {
    const __m256 z = _mm256_setzero_ps();
    _mm256_storeu_ps(d, _mm256_max_ps(_mm256_add_ps(acc.v[i][0], _mm256_loadu_ps(b)), z));
    _mm256_storeu_ps(d + 8, _mm256_max_ps(_mm256_add_ps(acc.v[i][1], _mm256_loadu_ps(b + 8)), z));
  }
  static inline __attribute__((always_inline)) void max_into(const Acc& acc, int i, float* d) {
    _mm256_storeu_ps(d, _mm256_max_ps(_mm256_loadu_ps(d), acc.v[i][0]));
    _mm256_storeu_ps(d + 8, _mm256_max_ps(_mm256_loadu_ps(d + 8), acc.v[i][1]));
  }
};
#include "group_mlp_block.inc"
}  // namespace avx2
#pragma GCC pop_options
#endif

}  // namespace

bool group_mlp_max_simd() {
#ifdef PDMSSD_MLP_AVX2
  static const bool ok = __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
  return ok;
#else
  return false;
#endif
}

at::Tensor group_mlp_max_cpu(const at::Tensor& pp, const at::Tensor& xyz, const at::Tensor& ctr,
                             const at::Tensor& idx, const at::Tensor& count, const at::Tensor& w_xyz,
                             const at::Tensor& fill, const std::vector<at::Tensor>& weights,
                             const std::vector<at::Tensor>& biases, bool allow_simd) {
  for (const at::Tensor* t : {&pp, &xyz, &ctr, &idx, &count, &w_xyz, &fill}) PDMSSD_CHECK_INPUT(*t);
  TORCH_CHECK(pp.scalar_type() == at::kFloat, "group_mlp_max: the CPU kernel takes float32");
  TORCH_CHECK(!weights.empty() && weights.size() == biases.size(), "group_mlp_max: one bias per weight");
  const int64_t N = pp.size(0), C1 = pp.size(1), M = ctr.size(0), K = std::max<int64_t>(idx.size(1), 1);
  const Packed net = pack(weights, biases, C1);
  auto out = at::empty({M, net.c.back()}, pp.options());
  if (M == 0) return out;
  std::vector<float> wt(3 * C1);  // w_xyz (C1, 3) transposed: each xyz column contiguous for the row loop
  const float* wc = w_xyz.data_ptr<float>();
  for (int64_t c = 0; c < C1; ++c) {
    for (int d = 0; d < 3; ++d) wt[d * C1 + c] = wc[3 * c + d];
  }
  const Args args{pp.data_ptr<float>(), xyz.data_ptr<float>(), ctr.data_ptr<float>(), wt.data(),
                  fill.data_ptr<float>(), idx.data_ptr<int64_t>(), count.data_ptr<int64_t>(), N, M, idx.size(1),
                  C1, &net, out.data_ptr<float>()};
  int64_t width = C1;
  for (int64_t c : net.cpad) width = std::max(width, c);
  const int64_t per = std::max<int64_t>(1, kBlockRows / K);  // centres per block
  const int64_t blocks = (M + per - 1) / per;
  const bool simd = allow_simd && group_mlp_max_simd();
  std::atomic<bool> bad{false};
  at::parallel_for(0, blocks, 1, [&](int64_t b0, int64_t b1) {
    std::vector<float> A(per * K * width), B(A.size()), mx(per * net.cpad.back());
    std::vector<int32_t> owner(per * K);
    for (int64_t t = b0; t < b1 && !bad; ++t) {
      const int64_t m0 = t * per, m1 = std::min(M, m0 + per);
#ifdef PDMSSD_MLP_AVX2
      const bool ok = simd ? avx2::block(args, m0, m1, A.data(), B.data(), mx.data(), owner.data())
                           : portable::block(args, m0, m1, A.data(), B.data(), mx.data(), owner.data());
#else
      (void)simd;
      const bool ok = portable::block(args, m0, m1, A.data(), B.data(), mx.data(), owner.data());
#endif
      if (!ok) bad = true;
    }
  });
  TORCH_CHECK_INDEX(!bad, "group_mlp_max: an index in 'idx' (among a ball's first 'count' slots) is outside [0, ",
                    N, ")");
  return out;
}
