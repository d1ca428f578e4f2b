// Gather along the point axis (grouping_operation and gather_operation share it) and its backward, and the
// grouped first layer of the rows layout (group_first_layer).
// Indices come flattened as (B, L): grouping passes L = M*K.
#include "ops.h"

#include <ATen/Parallel.h>

#include <atomic>
#include <vector>

#include "simd_dispatch.h"

at::Tensor gather_forward_cpu(const at::Tensor& features, const at::Tensor& idx) {
  PDMSSD_CHECK_INPUT(features);
  PDMSSD_CHECK_INPUT(idx);
  const int64_t B = features.size(0), C = features.size(1), N = features.size(2), L = idx.size(1);
  auto out = at::empty({B, C, L}, features.options());
  const int64_t* ip = idx.data_ptr<int64_t>();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, features.scalar_type(), "gather_forward_cpu", [&] {
    const scalar_t* f = features.data_ptr<scalar_t>();
    scalar_t* o = out.data_ptr<scalar_t>();
    at::parallel_for(0, B * C, 16, [&](int64_t r0, int64_t r1) {
      for (int64_t r = r0; r < r1; ++r) {
        const scalar_t* fr = f + r * N;
        const int64_t* ir = ip + (r / C) * L;
        scalar_t* orow = o + r * L;
        for (int64_t l = 0; l < L; ++l) orow[l] = fr[ir[l]];
      }
    });
  });
  return out;
}

at::Tensor gather_backward_cpu(const at::Tensor& grad_out, const at::Tensor& idx, int64_t n) {
  PDMSSD_CHECK_INPUT(grad_out);
  PDMSSD_CHECK_INPUT(idx);
  const int64_t B = grad_out.size(0), C = grad_out.size(1), L = grad_out.size(2);
  auto grad = at::zeros({B, C, n}, grad_out.options());
  const int64_t* ip = idx.data_ptr<int64_t>();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, grad_out.scalar_type(), "gather_backward_cpu", [&] {
    const scalar_t* g = grad_out.data_ptr<scalar_t>();
    scalar_t* o = grad.data_ptr<scalar_t>();
    // One (b, c) row per task: rows never share output memory, so the scatter-add needs no atomics and
    // accumulates in ascending l, the same order as torch's scatter_add on the CPU.
    at::parallel_for(0, B * C, 16, [&](int64_t r0, int64_t r1) {
      for (int64_t r = r0; r < r1; ++r) {
        const scalar_t* gr = g + r * L;
        const int64_t* ir = ip + (r / C) * L;
        scalar_t* orow = o + r * n;
        for (int64_t l = 0; l < L; ++l) orow[ir[l]] += gr[l];
      }
    });
  });
  return grad;
}

// First shared-MLP layer of one grouped scale on the rows layout, in one pass (inference):
//   out[r, c] = pp[j, c] + ((dx * w[0, c] + dy * w[1, c]) + dz * w[2, c]),  (dx, dy, dz) = xyz[j] - ctr[m],
// j = idx[r], m = r / k (k > 0: k consecutive rows per centre) or centre[r]; then ReLU when relu (NaN stays
// NaN, as torch.relu). It replaces the gathers of pp and xyz, the subtraction, the 3-wide product and the ReLU
// pass: one read of the gathered rows and one write instead of four passes over them.
namespace {

template <typename T>
PDMSSD_ALWAYS_INLINE void first_layer_row(const T* __restrict__ frow, const T* __restrict__ w0,
                                          const T* __restrict__ w1, const T* __restrict__ w2, T dx, T dy, T dz,
                                          T* __restrict__ orow, int64_t C, bool relu) {
  if (relu) {
    for (int64_t c = 0; c < C; ++c) {
      const T v = frow[c] + ((dx * w0[c] + dy * w1[c]) + dz * w2[c]);
      orow[c] = v < T(0) ? T(0) : v;
    }
  } else {
    for (int64_t c = 0; c < C; ++c) orow[c] = frow[c] + ((dx * w0[c] + dy * w1[c]) + dz * w2[c]);
  }
}

PDMSSD_SIMD_VARIANTS(first_layer_row, float, void,
                     (const float* frow, const float* w0, const float* w1, const float* w2, float dx, float dy,
                      float dz, float* orow, int64_t C, bool relu),
                     (frow, w0, w1, w2, dx, dy, dz, orow, C, relu))
PDMSSD_SIMD_VARIANTS(first_layer_row, double, void,
                     (const double* frow, const double* w0, const double* w1, const double* w2, double dx,
                      double dy, double dz, double* orow, int64_t C, bool relu),
                     (frow, w0, w1, w2, dx, dy, dz, orow, C, relu))

}  // namespace

at::Tensor group_first_layer_cpu(const at::Tensor& pp, const at::Tensor& xyz, const at::Tensor& ctr,
                                 const at::Tensor& idx, const at::Tensor& centre, int64_t k, const at::Tensor& w,
                                 bool relu) {
  PDMSSD_CHECK_INPUT(pp);
  PDMSSD_CHECK_INPUT(xyz);
  PDMSSD_CHECK_INPUT(ctr);
  PDMSSD_CHECK_INPUT(idx);
  PDMSSD_CHECK_INPUT(centre);
  PDMSSD_CHECK_INPUT(w);
  const int64_t N = pp.size(0), C = pp.size(1), M = ctr.size(0), R = idx.size(0);
  auto out = at::empty({R, C}, pp.options());
  const int64_t* ip = idx.data_ptr<int64_t>();
  const int64_t* cp = k > 0 ? nullptr : centre.data_ptr<int64_t>();
  std::atomic<bool> bad{false};
  AT_DISPATCH_FLOATING_TYPES(pp.scalar_type(), "group_first_layer_cpu", [&] {
    const scalar_t* f = pp.data_ptr<scalar_t>();
    const scalar_t* p = xyz.data_ptr<scalar_t>();
    const scalar_t* q = ctr.data_ptr<scalar_t>();
    std::vector<scalar_t> wt(3 * C);  // w (C, 3) transposed: each xyz column contiguous for the row loop
    const scalar_t* wc = w.data_ptr<scalar_t>();
    for (int64_t c = 0; c < C; ++c) {
      for (int a = 0; a < 3; ++a) wt[a * C + c] = wc[3 * c + a];
    }
    const scalar_t* wp = wt.data();
    scalar_t* o = out.data_ptr<scalar_t>();
    at::parallel_for(0, R, 2048, [&](int64_t r0, int64_t r1) {
      for (int64_t r = r0; r < r1; ++r) {
        const int64_t j = ip[r], m = cp ? cp[r] : r / k;
        scalar_t* orow = o + r * C;
        if (j < 0 || j >= N || m < 0 || m >= M) {  // reported after the loop; the row is left as zeros
          bad = true;
          for (int64_t c = 0; c < C; ++c) orow[c] = scalar_t(0);
          continue;
        }
        const scalar_t* pj = p + 3 * j;
        const scalar_t* qm = q + 3 * m;
        simd_first_layer_row(f + j * C, wp, wp + C, wp + 2 * C, pj[0] - qm[0], pj[1] - qm[1], pj[2] - qm[2], orow,
                             C, relu);
      }
    });
  });
  TORCH_CHECK_INDEX(!bad, "group_first_layer: an index in 'idx' is outside [0, ", N, ") or a centre outside [0, ",
                    M, ")");
  return out;
}
