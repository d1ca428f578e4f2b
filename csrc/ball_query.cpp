// Ball query on the CPU with a uniform grid (exact; same answer as scanning all points in index order).
//
// Cells are at least the radius wide (times 1 + 1e-4, so rounding in the cell coordinate can never move
// a neighbour two cells away), so every neighbour of a centre lies in the 3x3x3 cells around it.
// A counting sort fills the cells in ascending point index; the nsample smallest hit indices over the
// 27 cells, in ascending order, are exactly "the first nsample points in index order with d^2 < r^2".
#include "ops.h"

#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <vector>

namespace {

template <typename T>
struct Grid {
  double lo[3];
  double inv;       // 1 / cell size
  int64_t dim[3];
  std::vector<int64_t> start;  // cell c holds sorted positions [start[c], start[c+1])
  std::vector<T> x, y, z;      // coordinates in cell order
  std::vector<int64_t> id;     // original index, ascending inside each cell

  Grid(const T* p, int64_t N, double radius) {
    double hi[3];
    for (int a = 0; a < 3; ++a) {
      lo[a] = p[a];
      hi[a] = p[a];
    }
    for (int64_t i = 1; i < N; ++i) {
      for (int a = 0; a < 3; ++a) {
        lo[a] = std::min(lo[a], double(p[3 * i + a]));
        hi[a] = std::max(hi[a], double(p[3 * i + a]));
      }
    }
    double cell = std::max(radius * (1.0 + 1e-4), 1e-12);
    // Cap the cell count at ~2 per point (+ slack) so huge, sparse extents cannot exhaust memory.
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
      for (int a = 0; a < 3; ++a) {
        c[a] = std::min(dim[a] - 1, std::max<int64_t>(0, int64_t((double(p[3 * i + a]) - lo[a]) * inv)));
      }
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

  // Range of cell coordinates [c0, c1] along axis a that can hold neighbours of q; empty if c0 > c1.
  inline void span(int a, double q, int64_t& c0, int64_t& c1) const {
    const double f = std::floor((q - lo[a]) * inv);
    const double lim = double(dim[a]);
    c0 = int64_t(std::max(-1.0, std::min(lim, f))) - 1;  // clamped before the cast: far centres stay in range
    c1 = c0 + 2;
    c0 = std::max<int64_t>(c0, 0);
    c1 = std::min<int64_t>(c1, dim[a] - 1);
  }
};

template <typename T>
void query_one(const Grid<T>& g, T r2, int64_t nsample, T qx, T qy, T qz, std::vector<int64_t>& heap,
               int64_t* out, int64_t* count) {
  // heap: max-heap of the nsample smallest hit indices so far. Each cell lists its points in ascending
  // index, so once the heap is full a cell is abandoned at its first index above the heap's maximum:
  // dense balls cost about nsample candidates per cell, not the whole cell.
  heap.clear();
  const size_t cap = size_t(nsample);
  int64_t x0, x1, y0, y1, z0, z1;
  g.span(0, qx, x0, x1);
  g.span(1, qy, y0, y1);
  g.span(2, qz, z0, z1);
  for (int64_t cz = z0; cz <= z1; ++cz) {
    for (int64_t cy = y0; cy <= y1; ++cy) {
      const int64_t row = (cz * g.dim[1] + cy) * g.dim[0];
      for (int64_t cx = x0; cx <= x1; ++cx) {
        const int64_t e = g.start[row + cx + 1];
        for (int64_t k = g.start[row + cx]; k < e; ++k) {
          const int64_t id = g.id[k];
          if (heap.size() == cap && id > heap.front()) break;
          const T dx = g.x[k] - qx, dy = g.y[k] - qy, dz = g.z[k] - qz;
          if (!(dx * dx + dy * dy + dz * dz < r2)) continue;
          if (heap.size() == cap) {
            std::pop_heap(heap.begin(), heap.end());
            heap.back() = id;
          } else {
            heap.push_back(id);
          }
          std::push_heap(heap.begin(), heap.end());
        }
      }
    }
  }
  std::sort_heap(heap.begin(), heap.end());
  const int64_t keep = int64_t(heap.size());
  for (int64_t j = 0; j < keep; ++j) out[j] = heap[j];
  const int64_t pad = keep ? heap[0] : 0;  // empty slots repeat the first hit; an empty ball is all 0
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
    const double radius = std::sqrt(r2) * (1.0 + 1e-7);
    for (int64_t b = 0; b < B; ++b) {
      const Grid<scalar_t> g(p + b * N * 3, N, radius);
      const scalar_t* qb = q + b * M * 3;
      at::parallel_for(0, M, 256, [&](int64_t m0, int64_t m1) {
        std::vector<int64_t> hits;
        hits.reserve(256);
        for (int64_t m = m0; m < m1; ++m) {
          query_one<scalar_t>(g, r2t, nsample, qb[3 * m], qb[3 * m + 1], qb[3 * m + 2], hits,
                              po + (b * M + m) * nsample, pc + b * M + m);
        }
      });
    }
  });
  return {idx, cnt};
}
