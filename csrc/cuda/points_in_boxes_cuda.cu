// Point-in-box (IA-SSD rule) on the GPU: one thread per point, boxes in ascending order (lowest wins).
// Box parameters are precomputed by the Python wrapper, as for the CPU kernel.
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAStream.h>
#include <c10/cuda/CUDAGuard.h>

#include "launch.h"
#include "ops.h"

namespace {

template <typename T>
__global__ void points_in_boxes_kernel(const T* __restrict__ p, const T* __restrict__ prm, int64_t B, int64_t N,
                                       int64_t M, int64_t* __restrict__ out) {
  const int64_t i = int64_t(blockIdx.x) * blockDim.x + threadIdx.x;
  if (i >= B * N) return;
  const int64_t b = i / N;
  const T px = p[3 * i], py = p[3 * i + 1], pz = p[3 * i + 2];
  int64_t hit = -1;
  for (int64_t m = 0; m < M; ++m) {
    const T* q = prm + (b * M + m) * 8;
    if (!(fabs(pz - q[2]) <= q[3])) continue;
    const T sx = px - q[0], sy = py - q[1];
    const T lx = sx * q[6] + sy * q[7];
    const T ly = sy * q[6] - sx * q[7];
    if (fabs(lx) < q[4] && fabs(ly) < q[5]) {
      hit = m;
      break;
    }
  }
  out[i] = hit;
}

}  // namespace

at::Tensor points_in_boxes_cuda(const at::Tensor& points, const at::Tensor& params) {
  PDMSSD_CHECK_INPUT(points);
  PDMSSD_CHECK_INPUT(params);
  const c10::cuda::CUDAGuard guard(points.device());
  const int64_t B = points.size(0), N = points.size(1), M = params.size(1);
  auto out = at::empty({B, N}, points.options().dtype(at::kLong));
  const int threads = 256;
  const int64_t blocks = (B * N + threads - 1) / threads;
  auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES(points.scalar_type(), "points_in_boxes_cuda", [&] {
    PDMSSD_LAUNCH(points_in_boxes_kernel<scalar_t>, blocks, threads, stream)(
        points.data_ptr<scalar_t>(), params.data_ptr<scalar_t>(), B, N, M, out.data_ptr<int64_t>());
  });
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return out;
}
