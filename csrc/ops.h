// pdmssd.ops._ext: declarations shared by the CPU (.cpp) and CUDA (.cu) kernels.
// Python-side wrappers (pdmssd/ops/*.py) validate shapes, dtypes and devices and handle empty inputs,
// so the kernels below receive contiguous, non-empty tensors.
#pragma once
// Light ATen headers only (not torch/extension.h): the kernels compile several times faster.
#include <ATen/Dispatch.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/zeros.h>
#include <c10/util/Exception.h>
#include <tuple>

#define PDMSSD_CHECK_INPUT(x) TORCH_CHECK((x).is_contiguous(), #x " must be contiguous")

// NaN/Inf check done here, sequentially, rather than with a torch op in the Python wrapper: a parallel torch
// op leaves OpenMP workers spinning, which slows the single-threaded kernels that follow by up to 10x on a
// busy 2-core machine. Raises Python ValueError.
template <typename T>
inline void check_finite(const T* p, int64_t n, const char* op, const char* arg) {
  bool ok = true;
  for (int64_t i = 0; i < n; ++i) ok &= (p[i] - p[i]) == (p[i] - p[i]);  // false for NaN and +-Inf
  TORCH_CHECK_VALUE(ok, op, ": argument '", arg, "' contains NaN or Inf");
}

// ---- CPU ----
at::Tensor fps_cpu(const at::Tensor& xyz, int64_t npoint);
std::tuple<at::Tensor, at::Tensor> ball_query_cpu(double r2, int64_t nsample, const at::Tensor& xyz,
                                                  const at::Tensor& new_xyz);
at::Tensor gather_forward_cpu(const at::Tensor& features, const at::Tensor& idx);
at::Tensor gather_backward_cpu(const at::Tensor& grad_out, const at::Tensor& idx, int64_t n);
at::Tensor group_first_layer_cpu(const at::Tensor& pp, const at::Tensor& xyz, const at::Tensor& ctr,
                                 const at::Tensor& idx, const at::Tensor& centre, int64_t k, const at::Tensor& w,
                                 bool relu);
at::Tensor group_mlp_max_cpu(const at::Tensor& pp, const at::Tensor& xyz, const at::Tensor& ctr,
                             const at::Tensor& idx, const at::Tensor& count, const at::Tensor& w_xyz,
                             const at::Tensor& fill, const std::vector<at::Tensor>& weights,
                             const std::vector<at::Tensor>& biases, bool allow_simd);
bool group_mlp_max_simd();
at::Tensor topk_indices_cpu(const at::Tensor& scores, int64_t k);
at::Tensor points_in_boxes_cpu(const at::Tensor& points, const at::Tensor& params);
at::Tensor boxes_iou_cpu(const at::Tensor& ca, const at::Tensor& cb, const at::Tensor& za, const at::Tensor& zb,
                         bool three_d);
at::Tensor nms_bev_cpu(const at::Tensor& corners, double thresh);

#ifdef PDMSSD_WITH_CUDA
// ---- CUDA ----
at::Tensor fps_cuda(const at::Tensor& xyz, int64_t npoint);
std::tuple<at::Tensor, at::Tensor> ball_query_cuda(double r2, int64_t nsample, const at::Tensor& xyz,
                                                   const at::Tensor& new_xyz);
at::Tensor gather_forward_cuda(const at::Tensor& features, const at::Tensor& idx);
at::Tensor gather_backward_cuda(const at::Tensor& grad_out, const at::Tensor& idx, int64_t n);
at::Tensor points_in_boxes_cuda(const at::Tensor& points, const at::Tensor& params);
#endif
