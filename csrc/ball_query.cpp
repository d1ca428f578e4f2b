// Ball query on the CPU with a uniform grid (exact; same answer as scanning all points in index order).
//
// A counting sort puts the points into cells (x fastest), each cell in ascending point index. A centre q
// scans, per axis, the cells overlapping [q - r', q + r'] with r' = r (1 + 1e-6): the cell coordinate
// floor((v - lo) / cell) is monotonic in v under IEEE rounding, so no neighbour is missed. Cells are at
// least r wide (3 per axis at most) and grown for sparse clouds, so a small radius scans 1-2 cells per
// axis. The x-adjacent cells of a row are contiguous, so a centre reads at most 9 runs.
// The nsample smallest hit indices, in ascending order, are exactly "the first nsample points in index
// order with d^2 < r^2". Balls much fuller than nsample switch to a per-cell scan that stops a cell at
// its first index above the current nsample-th smallest hit.
#include "ops.h"

#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <vector>

namespace {

constexpr int64_t kMinCentresPerTask = 512;

template <typename T>
struct Grid {
  double lo[3];
  double inv;  // 1 / cell size
  int64_t dim[3];
  std::vector<int64_t> start;  // cell c holds sorted positions [start[c], start[c+1])
  std::vector<T> x, y, z;      // coordinates in cell order
  std::vector<int64_t> id;     // original index, ascending inside each cell

  Grid(const T* p, int64_t N, double radius) {
    double hi[3];
    for (int a = 0; a < 3; ++a) lo[a] = hi[a] = p[a];
    for (int64_t i = 1; i < N; ++i) {
      for (int a = 0; a < 3; ++a) {
        lo[a] = std::min(lo[a], double(p[3 * i + a]));
        hi[a] = std::max(hi[a], double(p[3 * i + a]));
      }
    }
    double cell = std::max(radius, 1e-9);
    // At most ~2 cells per point (+ slack): sparse clouds get coarser cells, bounded memory and set-up.
    const double max_cells = 2.0 * double(N) + 4096.0;
    for (;;) {
      double total = 1.0;
      for (int a = 0; a < 3; ++a) total *= std::floor((hi[a] - lo[a]) / cell) + 1.0;
      if (total <= max_cells) break;
      cell *= std::max(1.05, std::cbrt(total / max_cells));
    }
    inv = 1.0 / cell;
    for (int a = 0; a < 3; ++a) dim[a] = int64_t(std::floor((hi[a] - lo[a]) * inv)) + 1;
    const int64_t cells = dim[0] * dim[1] * dim[2];
    std::vector<int64_t> cid(N);
    start.assign(cells + 1, 0);
    for (int64_t i = 0; i < N; ++i) {
      int64_t c[3];
      for (int a = 0; a < 3; ++a) c[a] = coord(a, double(p[3 * i + a]));
      cid[i] = (c[2] * dim[1] + c[1]) * dim[0] + c[0];
      ++start[cid[i] + 1];
    }
    for (int64_t c = 0; c < cells; ++c) start[c + 1] += start[c];
    std::vector<int64_t> fill(start.begin(), start.end() - 1);
    x.resize(N);
    y.resize(N);
    z.resize(N);
    id.resize(N);
    for (int64_t i = 0; i < N; ++i) {  // ascending i: each cell's list is index-sorted
      const int64_t s = fill[cid[i]]++;
      x[s] = p[3 * i];
      y[s] = p[3 * i + 1];
      z[s] = p[3 * i + 2];
      id[s] = i;
    }
  }

  // Cell coordinate of v along axis a, clamped to the grid. Truncation of a non-negative value is floor;
  // no std::floor call (a libm call on baseline x86-64, which made up much of the query time).
  inline int64_t coord(int a, double v) const {
    const double t = (v - lo[a]) * inv;
    if (!(t > 0.0)) return 0;
    const double top = double(dim[a] - 1);
    return t >= top ? dim[a] - 1 : int64_t(t);
  }

  // Cells [c0, c1] along axis a overlapping [q - r, q + r]; c0 > c1 if none.
  inline void span(int a, double q, double r, int64_t& c0, int64_t& c1) const {
    if ((q + r - lo[a]) * inv < 0.0 || (q - r - lo[a]) * inv >= double(dim[a])) {
      c0 = 1;
      c1 = 0;
      return;
    }
    c0 = coord(a, q - r);
    c1 = coord(a, q + r);
  }
};

template <typename T>
inline bool inside(const Grid<T>& g, int64_t k, T qx, T qy, T qz, T r2) {
  const T dx = g.x[k] - qx, dy = g.y[k] - qy, dz = g.z[k] - qz;
  return dx * dx + dy * dy + dz * dz < r2;
}

template <typename T>
void query_one(const Grid<T>& g, T r2, double reach, int64_t nsample, T qx, T qy, T qz,
               std::vector<int64_t>& hits, int64_t* out, int64_t* count) {
  hits.clear();
  int64_t x0, x1, y0, y1, z0, z1;
  g.span(0, qx, reach, x0, x1);
  g.span(1, qy, reach, y0, y1);
  g.span(2, qz, reach, z0, z1);
  if (x0 <= x1 && y0 <= y1 && z0 <= z1) {
    int64_t candidates = 0;
    for (int64_t cz = z0; cz <= z1; ++cz) {
      for (int64_t cy = y0; cy <= y1; ++cy) {
        const int64_t row = (cz * g.dim[1] + cy) * g.dim[0];
        candidates += g.start[row + x1 + 1] - g.start[row + x0];
      }
    }
    if (candidates <= 8 * nsample) {
      // Typical ball: test every candidate of the <= 9 contiguous x-runs, then keep the smallest indices.
      // Branch-free collection (write, then advance on a hit): hits are unpredictable by nature.
      hits.resize(size_t(candidates));
      int64_t n = 0;
      for (int64_t cz = z0; cz <= z1; ++cz) {
        for (int64_t cy = y0; cy <= y1; ++cy) {
          const int64_t row = (cz * g.dim[1] + cy) * g.dim[0];
          const int64_t e = g.start[row + x1 + 1];
          for (int64_t k = g.start[row + x0]; k < e; ++k) {
            hits[n] = g.id[k];
            n += inside(g, k, qx, qy, qz, r2) ? 1 : 0;
          }
        }
      }
      hits.resize(size_t(n));
      if (n > nsample) std::nth_element(hits.begin(), hits.begin() + nsample, hits.end());
      hits.resize(std::min(n, nsample));
      std::sort(hits.begin(), hits.end());
    } else {
      // Full ball: max-heap of the nsample smallest hits; a cell (index-sorted) is left at its first
      // index above the heap's maximum once the heap is full.
      const size_t cap = size_t(nsample);
      for (int64_t cz = z0; cz <= z1; ++cz) {
        for (int64_t cy = y0; cy <= y1; ++cy) {
          const int64_t row = (cz * g.dim[1] + cy) * g.dim[0];
          for (int64_t cx = x0; cx <= x1; ++cx) {
            const int64_t e = g.start[row + cx + 1];
            for (int64_t k = g.start[row + cx]; k < e; ++k) {
              const int64_t id = g.id[k];
              if (hits.size() == cap && id > hits.front()) break;
              if (!inside(g, k, qx, qy, qz, r2)) continue;
              if (hits.size() == cap) {
                std::pop_heap(hits.begin(), hits.end());
                hits.back() = id;
              } else {
                hits.push_back(id);
              }
              std::push_heap(hits.begin(), hits.end());
            }
          }
        }
      }
      std::sort_heap(hits.begin(), hits.end());
    }
  }
  const int64_t keep = int64_t(hits.size());
  for (int64_t j = 0; j < keep; ++j) out[j] = hits[j];
  const int64_t pad = keep ? hits[0] : 0;  // empty slots repeat the first hit; an empty ball is all 0
  for (int64_t j = keep; j < nsample; ++j) out[j] = pad;
  *count = keep;
}

}  // namespace

std::tuple<at::Tensor, at::Tensor> ball_query_cpu(double r2, int64_t nsample, const at::Tensor& xyz,
                                                  const at::Tensor& new_xyz) {
  PDMSSD_CHECK_INPUT(xyz);
  PDMSSD_CHECK_INPUT(new_xyz);
  const int64_t B = xyz.size(0), N = xyz.size(1), M = new_xyz.size(1);
  auto idx = at::empty({B, M, nsample}, xyz.options().dtype(at::kLong));
  auto cnt = at::empty({B, M}, xyz.options().dtype(at::kLong));
  int64_t* po = idx.data_ptr<int64_t>();
  int64_t* pc = cnt.data_ptr<int64_t>();
  AT_DISPATCH_FLOATING_TYPES(xyz.scalar_type(), "ball_query_cpu", [&] {
    const scalar_t* p = xyz.data_ptr<scalar_t>();
    const scalar_t* q = new_xyz.data_ptr<scalar_t>();
    check_finite(p, B * N * 3, "ball_query", "xyz");
    check_finite(q, B * M * 3, "ball_query", "new_xyz");
    const scalar_t r2t = scalar_t(r2);  // exact: r2 was squared in scalar_t by the caller
    // A hit's true coordinate difference exceeds sqrt(r2) by at most a few roundings (~2.5e-7 relative
    // in float32): a 1e-6 margin covers it.
    const double reach = std::sqrt(r2) * (1.0 + 1e-6) + 1e-30;
    for (int64_t b = 0; b < B; ++b) {
      const Grid<scalar_t> g(p + b * N * 3, N, reach);
      const scalar_t* qb = q + b * M * 3;
      // 0.15 us per centre on sparse synthetic scans, 0.6-1.2 us on a real scan (IA-SSD's first layer, 4096
      // centres: 5 ms per radius; its second, 1024: 1.3 ms). Tasks of >= 512 centres: small ones (256) were
      // measured to stall on a late OpenMP worker for a scheduler tick on a busy machine (0.7 ms -> 8 ms).
      at::parallel_for(0, M, kMinCentresPerTask, [&](int64_t m0, int64_t m1) {
        std::vector<int64_t> hits;
        hits.reserve(8 * nsample + 16);
        for (int64_t m = m0; m < m1; ++m) {
          query_one<scalar_t>(g, r2t, reach, nsample, qb[3 * m], qb[3 * m + 1], qb[3 * m + 2], hits,
                              po + (b * M + m) * nsample, pc + b * M + m);
        }
      });
    }
  });
  return {idx, cnt};
}
