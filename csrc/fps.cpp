// Distance furthest point sampling on the CPU, exact IA-SSD semantics:
// start at index 0, running min squared distance initialised to 1e10, argmax with ties to the lowest
// index, d = (dx*dx + dy*dy) + dz*dz in the input dtype (built with -ffp-contract=off: no FMA).
//
// Two exact algorithms that return the same sequence:
//  * brute force over structure-of-arrays coordinates (small clouds);
//  * a pruned kd-tree ("QuickFPS"-style) for large clouds: every node keeps the bounding box of its
//    points and the max of their running min distance; a node is skipped when the squared distance
//    from the new sample to its box is >= that max, because then no point in it can get closer.
//    The box bound is computed with the same operations in the same order as the point distance, and
//    IEEE rounding is monotonic, so bound <= every point's distance holds in floating point too: the
//    pruning never changes a single value. Leaves store points in ascending original index, and
//    nodes combine (max distance, lowest index) lexicographically, so the tie rule is kept exactly.
#include "ops.h"

#include <ATen/Parallel.h>

#include <algorithm>
#include <numeric>
#include <type_traits>
#include <vector>

#include "simd_dispatch.h"

namespace {

constexpr double kInit = 1e10;
#ifndef PDMSSD_FPS_TREE_MIN
#define PDMSSD_FPS_TREE_MIN 1024  // below this, brute force is as fast (measured, see docs/ops.md)
#endif
#ifndef PDMSSD_FPS_LEAF
#define PDMSSD_FPS_LEAF 64
#endif
constexpr int64_t kTreeMinPoints = PDMSSD_FPS_TREE_MIN;
constexpr int64_t kLeafSize = PDMSSD_FPS_LEAF;

// d[i] = min(d[i], |p_i - c|^2) over [0, n); returns the first (lowest) i of max_i d[i]. Written with
// GCC/Clang vector types so it is vectorised whatever the optimiser decides; element-wise ops only, no
// sum is reassociated. Each lane keeps its own running max and the first position reaching it.
template <typename T>
PDMSSD_ALWAYS_INLINE int64_t update_argmax(const T* __restrict__ x, const T* __restrict__ y,
                                           const T* __restrict__ z, T* __restrict__ d, int64_t n, T px, T py,
                                           T pz) {
  typedef T V __attribute__((vector_size(32)));
  typedef typename std::conditional<sizeof(T) == 4, int32_t, int64_t>::type I;
  typedef I IV __attribute__((vector_size(32)));
  constexpr int L = 32 / sizeof(T);
  V m = V{} - T(1);
  IV mi = IV{}, pos;
  for (int l = 0; l < L; ++l) pos[l] = I(l);
  int64_t i = 0;
  for (; i + L <= n; i += L, pos += I(L)) {
    V xv, yv, zv, dv;
    __builtin_memcpy(&xv, x + i, sizeof(V));
    __builtin_memcpy(&yv, y + i, sizeof(V));
    __builtin_memcpy(&zv, z + i, sizeof(V));
    __builtin_memcpy(&dv, d + i, sizeof(V));
    const V dx = xv - px, dy = yv - py, dz = zv - pz;
    const V dd = dx * dx + dy * dy + dz * dz;
    const V v = dd < dv ? dd : dv;
    __builtin_memcpy(d + i, &v, sizeof(V));
    const IV gt = v > m;  // strict: a lane keeps its earliest position of its max
    m = gt ? v : m;
    mi = gt ? pos : mi;
  }
  T best = T(-1);
  int64_t arg = 0;
  for (int l = 0; l < L; ++l) {
    if (m[l] > best || (m[l] == best && int64_t(mi[l]) < arg)) {
      best = m[l];
      arg = mi[l];
    }
  }
  for (; i < n; ++i) {
    const T dx = x[i] - px, dy = y[i] - py, dz = z[i] - pz;
    const T dd = dx * dx + dy * dy + dz * dz;
    const T v = dd < d[i] ? dd : d[i];
    d[i] = v;
    if (v > best) {  // tail positions are above every lane position: strict keeps the lowest
      best = v;
      arg = i;
    }
  }
  return arg;
}

PDMSSD_SIMD_VARIANTS(update_argmax, float, int64_t,
                     (const float* x, const float* y, const float* z, float* d, int64_t n, float px, float py,
                      float pz),
                     (x, y, z, d, n, px, py, pz))
PDMSSD_SIMD_VARIANTS(update_argmax, double, int64_t,
                     (const double* x, const double* y, const double* z, double* d, int64_t n, double px,
                      double py, double pz),
                     (x, y, z, d, n, px, py, pz))

template <typename T>
void fps_brute(const T* p, int64_t N, int64_t npoint, int64_t* out) {
  std::vector<T> x(N), y(N), z(N), d(N, T(kInit));
  for (int64_t i = 0; i < N; ++i) {
    x[i] = p[3 * i];
    y[i] = p[3 * i + 1];
    z[i] = p[3 * i + 2];
  }
  int64_t cur = 0;
  out[0] = 0;
  for (int64_t j = 1; j < npoint; ++j) {
    cur = simd_update_argmax(x.data(), y.data(), z.data(), d.data(), N, x[cur], y[cur], z[cur]);
    out[j] = cur;
  }
}

template <typename T>
class FpsTree {
 public:
  FpsTree(const T* p, int64_t N) : N_(N) {
    depth_ = 0;
    while ((N_ >> depth_) > kLeafSize) ++depth_;
    const int64_t nodes = (int64_t(2) << depth_) - 1;
    first_leaf_ = (int64_t(1) << depth_) - 1;
    lo_.resize(nodes);
    hi_.resize(nodes);
    box_.resize(6 * nodes);
    mx_.assign(nodes, T(kInit));
    best_.resize(nodes);
    std::vector<int64_t> perm(N);
    std::iota(perm.begin(), perm.end(), 0);
    build(p, perm, 0, 0, N, 0);
    x_.resize(N);
    y_.resize(N);
    z_.resize(N);
    id_.resize(N);
    d_.assign(N, T(kInit));
    for (int64_t i = 0; i < N; ++i) {
      id_[i] = perm[i];
      x_[i] = p[3 * perm[i]];
      y_[i] = p[3 * perm[i] + 1];
      z_[i] = p[3 * perm[i] + 2];
    }
    for (int64_t nd = nodes - 1; nd >= 0; --nd) {
      // Initially every distance is 1e10: the best point of a subtree is its lowest index, which is the
      // first point of its first non-empty leaf (leaves are index-sorted, but not across leaves).
      if (nd >= first_leaf_) {
        best_[nd] = lo_[nd] < N_ ? lo_[nd] : 0;
        if (lo_[nd] == hi_[nd]) mx_[nd] = T(-1);  // empty leaf: never visited, never chosen
      } else {
        combine(nd);
      }
    }
  }

  // Samples into out[0 .. npoint), npoint <= N.
  void run(int64_t npoint, int64_t* out) {
    int64_t pos = 0;
    for (int64_t i = 0; i < N_; ++i) {
      if (id_[i] == 0) pos = i;
    }
    out[0] = 0;
    for (int64_t j = 1; j < npoint; ++j) {
      update(0, x_[pos], y_[pos], z_[pos]);
      pos = best_[0];
      out[j] = id_[pos];
    }
  }

 private:
  void build(const T* p, std::vector<int64_t>& perm, int64_t node, int64_t lo, int64_t hi, int level) {
    lo_[node] = lo;
    hi_[node] = hi;
    T* b = &box_[6 * node];
    for (int a = 0; a < 3; ++a) {
      b[a] = T(kInit);
      b[3 + a] = T(-kInit);
    }
    for (int64_t i = lo; i < hi; ++i) {
      for (int a = 0; a < 3; ++a) {
        const T v = p[3 * perm[i] + a];
        b[a] = std::min(b[a], v);
        b[3 + a] = std::max(b[3 + a], v);
      }
    }
    if (level == depth_) {
      std::sort(perm.begin() + lo, perm.begin() + hi);  // ascending index inside a leaf: first max = lowest
      return;
    }
    int axis = 0;
    for (int a = 1; a < 3; ++a) {
      if (b[3 + a] - b[a] > b[3 + axis] - b[axis]) axis = a;
    }
    const int64_t mid = lo + (hi - lo) / 2;
    std::nth_element(perm.begin() + lo, perm.begin() + mid, perm.begin() + hi, [&](int64_t u, int64_t v) {
      const T pu = p[3 * u + axis], pv = p[3 * v + axis];
      return pu < pv || (pu == pv && u < v);
    });
    build(p, perm, 2 * node + 1, lo, mid, level + 1);
    build(p, perm, 2 * node + 2, mid, hi, level + 1);
  }

  inline void combine(int64_t nd) {
    const int64_t l = 2 * nd + 1, r = 2 * nd + 2;
    const bool take_left = mx_[l] > mx_[r] || (mx_[l] == mx_[r] && id_[best_[l]] < id_[best_[r]]);
    mx_[nd] = take_left ? mx_[l] : mx_[r];
    best_[nd] = take_left ? best_[l] : best_[r];
  }

  void update(int64_t nd, T px, T py, T pz) {
    const T* b = &box_[6 * nd];
    const T gx = px < b[0] ? b[0] - px : (px > b[3] ? px - b[3] : T(0));
    const T gy = py < b[1] ? b[1] - py : (py > b[4] ? py - b[4] : T(0));
    const T gz = pz < b[2] ? b[2] - pz : (pz > b[5] ? pz - b[5] : T(0));
    const T bound = gx * gx + gy * gy + gz * gz;
    if (!(bound < mx_[nd])) return;  // no point of this node can get closer than its current max
    if (nd >= first_leaf_) {
      const int64_t lo = lo_[nd], n = hi_[nd] - lo;
      const int64_t arg = lo + simd_update_argmax(&x_[lo], &y_[lo], &z_[lo], &d_[lo], n, px, py, pz);
      mx_[nd] = d_[arg];
      best_[nd] = arg;
      return;
    }
    update(2 * nd + 1, px, py, pz);
    update(2 * nd + 2, px, py, pz);
    combine(nd);
  }

  int64_t N_;
  int depth_;
  int64_t first_leaf_;
  std::vector<T> x_, y_, z_, d_, box_, mx_;
  std::vector<int64_t> id_, lo_, hi_, best_;
};

}  // namespace

at::Tensor fps_cpu(const at::Tensor& xyz, int64_t npoint) {
  PDMSSD_CHECK_INPUT(xyz);
  const int64_t B = xyz.size(0), N = xyz.size(1);
  TORCH_CHECK(npoint >= 1 && npoint <= N, "fps_cpu: need 1 <= npoint <= N");
  auto out = at::empty({B, npoint}, xyz.options().dtype(at::kLong));
  int64_t* o = out.data_ptr<int64_t>();
  AT_DISPATCH_FLOATING_TYPES(xyz.scalar_type(), "fps_cpu", [&] {
    const scalar_t* p = xyz.data_ptr<scalar_t>();
    check_finite(p, B * N * 3, "furthest_point_sample", "xyz");
    // One frame per task: the steps of one frame are sequential (a barrier per step costs more than it saves).
    at::parallel_for(0, B, 1, [&](int64_t b0, int64_t b1) {
      for (int64_t b = b0; b < b1; ++b) {
        const scalar_t* pb = p + b * N * 3;
        if (N >= kTreeMinPoints) {
          FpsTree<scalar_t>(pb, N).run(npoint, o + b * npoint);
        } else {
          fps_brute<scalar_t>(pb, N, npoint, o + b * npoint);
        }
      }
    });
  });
  return out;
}
