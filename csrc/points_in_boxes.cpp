// Point-in-box (IA-SSD rule). Box parameters come precomputed by the Python wrapper as (B, M, 8):
// [cx, cy, cz, dz/2, dx/2 + 1e-5, dy/2 + 1e-5, cos h, sin h], so trig and margins are bitwise the same
// as in the torch path; here only the shift, the rotation by -h and the comparisons remain.
#include "ops.h"

#include <ATen/Parallel.h>

#include <cmath>

at::Tensor points_in_boxes_cpu(const at::Tensor& points, const at::Tensor& params) {
  PDMSSD_CHECK_INPUT(points);
  PDMSSD_CHECK_INPUT(params);
  const int64_t B = points.size(0), N = points.size(1), M = params.size(1);
  auto out = at::empty({B, N}, points.options().dtype(at::kLong));
  int64_t* o = out.data_ptr<int64_t>();
  AT_DISPATCH_FLOATING_TYPES(points.scalar_type(), "points_in_boxes_cpu", [&] {
    const scalar_t* p = points.data_ptr<scalar_t>();
    const scalar_t* prm = params.data_ptr<scalar_t>();
    at::parallel_for(0, B * N, 1024, [&](int64_t i0, int64_t i1) {
      for (int64_t i = i0; i < i1; ++i) {
        const int64_t b = i / N;
        const scalar_t px = p[3 * i], py = p[3 * i + 1], pz = p[3 * i + 2];
        int64_t hit = -1;
        for (int64_t m = 0; m < M; ++m) {  // ascending: the lowest box index wins
          const scalar_t* q = prm + (b * M + m) * 8;
          if (!(std::abs(pz - q[2]) <= q[3])) continue;
          const scalar_t sx = px - q[0], sy = py - q[1];
          const scalar_t lx = sx * q[6] + sy * q[7];
          const scalar_t ly = sy * q[6] - sx * q[7];
          if (std::abs(lx) < q[4] && std::abs(ly) < q[5]) {
            hit = m;
            break;
          }
        }
        o[i] = hit;
      }
    });
  });
  return out;
}
