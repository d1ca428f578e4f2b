// Gather along the point axis on the GPU and its backward (atomic scatter-add: the summation order, and so
// the last bits of a gradient that collects several contributions, may vary between runs).
#include <ATen/cuda/Atomic.cuh>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAStream.h>
#include <c10/cuda/CUDAGuard.h>

#include "launch.h"
#include "ops.h"

namespace {

template <typename T>
__global__ void gather_fwd_kernel(const T* __restrict__ f, const int64_t* __restrict__ idx, int64_t B, int64_t C,
                                  int64_t N, int64_t L, T* __restrict__ out) {
  const int64_t t = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (t >= B * C * L) return;
  const int64_t l = t % L, bc = t / L, b = bc / C;
  out[t] = f[bc * N + idx[b * L + l]];
}

template <typename T>
__global__ void gather_bwd_kernel(const T* __restrict__ g, const int64_t* __restrict__ idx, int64_t B, int64_t C,
                                  int64_t N, int64_t L, T* __restrict__ grad) {
  const int64_t t = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (t >= B * C * L) return;
  const int64_t l = t % L, bc = t / L, b = bc / C;
  gpuAtomicAdd(grad + bc * N + idx[b * L + l], g[t]);
}

}  // namespace

at::Tensor gather_forward_cuda(const at::Tensor& features, const at::Tensor& idx) {
  PDMSSD_CHECK_INPUT(features);
  PDMSSD_CHECK_INPUT(idx);
  const c10::cuda::CUDAGuard guard(features.device());
  const int64_t B = features.size(0), C = features.size(1), N = features.size(2), L = idx.size(1);
  auto out = at::empty({B, C, L}, features.options());
  const int threads = 256;
  const int64_t blocks = (B * C * L + threads - 1) / threads;
  auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, features.scalar_type(), "gather_forward_cuda", [&] {
    PDMSSD_LAUNCH(gather_fwd_kernel<scalar_t>, blocks, threads, stream)(
        features.data_ptr<scalar_t>(), idx.data_ptr<int64_t>(), B, C, N, L, out.data_ptr<scalar_t>());
  });
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return out;
}

at::Tensor gather_backward_cuda(const at::Tensor& grad_out, const at::Tensor& idx, int64_t n) {
  PDMSSD_CHECK_INPUT(grad_out);
  PDMSSD_CHECK_INPUT(idx);
  const c10::cuda::CUDAGuard guard(grad_out.device());
  const int64_t B = grad_out.size(0), C = grad_out.size(1), L = grad_out.size(2);
  auto grad = at::zeros({B, C, n}, grad_out.options());
  const int threads = 256;
  const int64_t blocks = (B * C * L + threads - 1) / threads;
  auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, grad_out.scalar_type(), "gather_backward_cuda", [&] {
    PDMSSD_LAUNCH(gather_bwd_kernel<scalar_t>, blocks, threads, stream)(
        grad_out.data_ptr<scalar_t>(), idx.data_ptr<int64_t>(), B, C, n, L, grad.data_ptr<scalar_t>());
  });
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return grad;
}
