// D-FPS on the GPU: one block per frame; each thread owns a strided slice of the points and its running
// min distances; a block reduction picks (max distance, lowest index) per step, the same tie rule and the
// same arithmetic (built with --fmad=false) as the CPU kernel.
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAStream.h>
#include <c10/cuda/CUDAGuard.h>

#include "launch.h"
#include "ops.h"

namespace {

constexpr int kThreads = 512;

template <typename T>
__device__ inline void better(T& v, int64_t& i, T v2, int64_t i2) {
  if (v2 > v || (v2 == v && i2 < i)) {
    v = v2;
    i = i2;
  }
}

template <typename T>
__global__ void fps_kernel(const T* __restrict__ xyz, T* __restrict__ mind, int64_t N, int64_t npoint,
                           int64_t* __restrict__ out) {
  __shared__ T sv[kThreads];
  __shared__ int64_t si[kThreads];
  const int64_t b = blockIdx.x;
  const T* p = xyz + b * N * 3;
  T* d = mind + b * N;
  int64_t* o = out + b * npoint;
  for (int64_t n = threadIdx.x; n < N; n += blockDim.x) d[n] = T(1e10);
  int64_t cur = 0;
  if (threadIdx.x == 0) o[0] = 0;
  __syncthreads();
  for (int64_t j = 1; j < npoint; ++j) {
    const T px = p[3 * cur], py = p[3 * cur + 1], pz = p[3 * cur + 2];
    T bv = T(-1);
    int64_t bi = 0;
    for (int64_t n = threadIdx.x; n < N; n += blockDim.x) {
      const T dx = p[3 * n] - px, dy = p[3 * n + 1] - py, dz = p[3 * n + 2] - pz;
      const T dd = dx * dx + dy * dy + dz * dz;
      const T v = dd < d[n] ? dd : d[n];
      d[n] = v;
      better(bv, bi, v, n);
    }
    sv[threadIdx.x] = bv;
    si[threadIdx.x] = bi;
    __syncthreads();
    for (int s = blockDim.x / 2; s > 0; s >>= 1) {
      if (threadIdx.x < s) {
        T v = sv[threadIdx.x];
        int64_t i = si[threadIdx.x];
        better(v, i, sv[threadIdx.x + s], si[threadIdx.x + s]);
        sv[threadIdx.x] = v;
        si[threadIdx.x] = i;
      }
      __syncthreads();
    }
    cur = si[0];
    if (threadIdx.x == 0) o[j] = cur;
    __syncthreads();  // everyone has read si[0] before it is overwritten in the next step
  }
}

}  // namespace

at::Tensor fps_cuda(const at::Tensor& xyz, int64_t npoint) {
  PDMSSD_CHECK_INPUT(xyz);
  const c10::cuda::CUDAGuard guard(xyz.device());
  const int64_t B = xyz.size(0), N = xyz.size(1);
  TORCH_CHECK(npoint >= 1 && npoint <= N, "fps_cuda: need 1 <= npoint <= N");
  auto out = at::empty({B, npoint}, xyz.options().dtype(at::kLong));
  auto mind = at::empty({B, N}, xyz.options());
  auto stream = c10::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES(xyz.scalar_type(), "fps_cuda", [&] {
    PDMSSD_LAUNCH(fps_kernel<scalar_t>, B, kThreads, stream)(xyz.data_ptr<scalar_t>(), mind.data_ptr<scalar_t>(),
                                                             N, npoint, out.data_ptr<int64_t>());
  });
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return out;
}
