// Ball query on the GPU: one thread per centre scans the points in index order (the reference semantics:
// first nsample with d^2 < r^2, pad with the first hit, empty ball -> 0) and also reports the hit count.
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAStream.h>
#include <c10/cuda/CUDAGuard.h>

#include "launch.h"
#include "ops.h"

namespace {

template <typename T>
__global__ void ball_query_kernel(const T* __restrict__ xyz, const T* __restrict__ centres, int64_t B, int64_t N,
                                  int64_t M, T r2, int64_t nsample, int64_t* __restrict__ idx,
                                  int64_t* __restrict__ count) {
  const int64_t t = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (t >= B * M) return;
  const int64_t b = t / M;
  const T* p = xyz + b * N * 3;
  const T qx = centres[3 * t], qy = centres[3 * t + 1], qz = centres[3 * t + 2];
  int64_t* o = idx + t * nsample;
  int64_t k = 0;
  for (int64_t n = 0; n < N && k < nsample; ++n) {
    const T dx = p[3 * n] - qx, dy = p[3 * n + 1] - qy, dz = p[3 * n + 2] - qz;
    if (dx * dx + dy * dy + dz * dz < r2) o[k++] = n;
  }
  const int64_t pad = k ? o[0] : 0;
  for (int64_t j = k; j < nsample; ++j) o[j] = pad;
  count[t] = k;
}

}  // namespace

std::tuple<at::Tensor, at::Tensor> ball_query_cuda(double r2, int64_t nsample, const at::Tensor& xyz,
                                                   const at::Tensor& new_xyz) {
  PDMSSD_CHECK_INPUT(xyz);
  PDMSSD_CHECK_INPUT(new_xyz);
  const c10::cuda::CUDAGuard guard(xyz.device());
  const int64_t B = xyz.size(0), N = xyz.size(1), M = new_xyz.size(1);
  auto idx = at::empty({B, M, nsample}, xyz.options().dtype(at::kLong));
  auto cnt = at::empty({B, M}, xyz.options().dtype(at::kLong));
  const int threads = 256;
  const int64_t blocks = (B * M + threads - 1) / threads;
  auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES(xyz.scalar_type(), "ball_query_cuda", [&] {
    PDMSSD_LAUNCH(ball_query_kernel<scalar_t>, blocks, threads, stream)(
        xyz.data_ptr<scalar_t>(), new_xyz.data_ptr<scalar_t>(), B, N, M, scalar_t(r2), nsample,
        idx.data_ptr<int64_t>(), cnt.data_ptr<int64_t>());
  });
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return {idx, cnt};
}
