// Rotated box IoU (BEV / 3-D) and greedy BEV NMS on the CPU.
// Input corners (N, 4, 2) are computed by the Python wrapper (counter-clockwise). The intersection is A
// clipped by the 4 edges of B (Sutherland-Hodgman, "on the edge" counts as inside), its area a triangle
// fan from the first vertex: the same operations, in the same order, as pdmssd/ops/iou3d_nms.py.
#include "ops.h"

#include <ATen/Parallel.h>

#include <algorithm>
#include <vector>

namespace {

constexpr int kMaxVerts = 8;  // a quadrilateral clipped by 4 half-planes has at most 8 vertices

template <typename T>
inline T fan_area(const T* px, const T* py, int n) {
  T acc = T(0);
  for (int i = 1; i + 1 < n; ++i) {
    acc += (px[i] - px[0]) * (py[i + 1] - py[0]) - (px[i + 1] - px[0]) * (py[i] - py[0]);
  }
  return (acc > T(0) ? acc : T(0)) * T(0.5);
}

template <typename T>
inline T rect_area(const T* c) {
  const T px[4] = {c[0], c[2], c[4], c[6]}, py[4] = {c[1], c[3], c[5], c[7]};
  return fan_area(px, py, 4);
}

template <typename T>
inline bool aabb_disjoint(const T* a, const T* b) {
  T amin[2] = {a[0], a[1]}, amax[2] = {a[0], a[1]}, bmin[2] = {b[0], b[1]}, bmax[2] = {b[0], b[1]};
  for (int k = 1; k < 4; ++k) {
    for (int c = 0; c < 2; ++c) {
      amin[c] = std::min(amin[c], a[2 * k + c]);
      amax[c] = std::max(amax[c], a[2 * k + c]);
      bmin[c] = std::min(bmin[c], b[2 * k + c]);
      bmax[c] = std::max(bmax[c], b[2 * k + c]);
    }
  }
  return amax[0] < bmin[0] || bmax[0] < amin[0] || amax[1] < bmin[1] || bmax[1] < amin[1];
}

template <typename T>
T inter_area(const T* a, const T* b) {
  if (aabb_disjoint(a, b)) return T(0);
  T px[kMaxVerts], py[kMaxVerts], qx[kMaxVerts], qy[kMaxVerts], s[kMaxVerts];
  int n = 4;
  for (int k = 0; k < 4; ++k) {
    px[k] = a[2 * k];
    py[k] = a[2 * k + 1];
  }
  for (int e = 0; e < 4 && n > 0; ++e) {
    const int f = (e + 1) % 4;
    const T bx0 = b[2 * e], by0 = b[2 * e + 1];
    const T ex = b[2 * f] - bx0, ey = b[2 * f + 1] - by0;
    for (int i = 0; i < n; ++i) s[i] = ex * (py[i] - by0) - ey * (px[i] - bx0);
    int m = 0;
    for (int i = 0; i < n; ++i) {
      const int j = i + 1 < n ? i + 1 : 0;
      const bool in_i = s[i] >= T(0), in_j = s[j] >= T(0);
      if (in_i && m < kMaxVerts) {
        qx[m] = px[i];
        qy[m] = py[i];
        ++m;
      }
      if (in_i != in_j && m < kMaxVerts) {
        const T t = s[i] / (s[i] - s[j]);
        qx[m] = px[i] + t * (px[j] - px[i]);
        qy[m] = py[i] + t * (py[j] - py[i]);
        ++m;
      }
    }
    n = m;
    std::copy(qx, qx + n, px);
    std::copy(qy, qy + n, py);
  }
  return n >= 3 ? fan_area(px, py, n) : T(0);
}

template <typename T>
inline T ratio(T inter, T uni) {
  if (!(uni > T(0))) return T(0);
  const T r = inter / uni;
  return r < T(1) ? r : T(1);
}

}  // namespace

at::Tensor boxes_iou_cpu(const at::Tensor& ca, const at::Tensor& cb, const at::Tensor& za, const at::Tensor& zb,
                         bool three_d) {
  PDMSSD_CHECK_INPUT(ca);
  PDMSSD_CHECK_INPUT(cb);
  const int64_t N = ca.size(0), M = cb.size(0);
  auto out = at::empty({N, M}, ca.options());
  AT_DISPATCH_FLOATING_TYPES(ca.scalar_type(), "boxes_iou_cpu", [&] {
    const scalar_t* a = ca.data_ptr<scalar_t>();
    const scalar_t* b = cb.data_ptr<scalar_t>();
    const scalar_t* pza = three_d ? za.data_ptr<scalar_t>() : nullptr;
    const scalar_t* pzb = three_d ? zb.data_ptr<scalar_t>() : nullptr;
    scalar_t* o = out.data_ptr<scalar_t>();
    std::vector<scalar_t> area_b(M);
    for (int64_t j = 0; j < M; ++j) area_b[j] = rect_area(b + 8 * j);
    at::parallel_for(0, N, 8, [&](int64_t i0, int64_t i1) {
      for (int64_t i = i0; i < i1; ++i) {
        const scalar_t area_a = rect_area(a + 8 * i);
        for (int64_t j = 0; j < M; ++j) {
          scalar_t inter = inter_area(a + 8 * i, b + 8 * j);
          scalar_t uni;
          if (three_d) {
            const scalar_t top = std::min(pza[2 * i + 1], pzb[2 * j + 1]);
            const scalar_t bot = std::max(pza[2 * i], pzb[2 * j]);
            const scalar_t h = top - bot;
            inter = inter * (h > scalar_t(0) ? h : scalar_t(0));
            const scalar_t va = area_a * (pza[2 * i + 1] - pza[2 * i]);
            const scalar_t vb = area_b[j] * (pzb[2 * j + 1] - pzb[2 * j]);
            uni = (va + vb) - inter;
          } else {
            uni = (area_a + area_b[j]) - inter;
          }
          o[i * M + j] = ratio(inter, uni);
        }
      }
    });
  });
  return out;
}

at::Tensor nms_bev_cpu(const at::Tensor& corners, double thresh) {
  PDMSSD_CHECK_INPUT(corners);
  const int64_t N = corners.size(0);
  std::vector<int64_t> keep;
  AT_DISPATCH_FLOATING_TYPES(corners.scalar_type(), "nms_bev_cpu", [&] {
    const scalar_t* c = corners.data_ptr<scalar_t>();
    const scalar_t th = scalar_t(thresh);
    std::vector<scalar_t> area(N);
    for (int64_t i = 0; i < N; ++i) area[i] = rect_area(c + 8 * i);
    std::vector<char> removed(N, 0);
    // Boxes arrive sorted by score: greedy in order, IoU(kept i, candidate j) as in the torch path.
    for (int64_t i = 0; i < N; ++i) {
      if (removed[i]) continue;
      keep.push_back(i);
      for (int64_t j = i + 1; j < N; ++j) {
        if (removed[j]) continue;
        const scalar_t inter = inter_area(c + 8 * i, c + 8 * j);
        if (ratio(inter, (area[i] + area[j]) - inter) > th) removed[j] = 1;
      }
    }
  });
  auto out = at::empty({int64_t(keep.size())}, corners.options().dtype(at::kLong));
  std::copy(keep.begin(), keep.end(), out.data_ptr<int64_t>());
  return out;
}
