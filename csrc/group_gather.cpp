// Gather along the point axis (grouping_operation and gather_operation share it) and its backward.
// Indices come flattened as (B, L): grouping passes L = M*K.
#include "ops.h"

#include <ATen/Parallel.h>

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
