// The block algorithm of group_mlp_max (csrc/group_mlp.cpp), compiled once per instruction set: that file
// includes it inside a namespace that defines `Tile`, the 6 x 16 register tile, and the constants. Not a header.

// acc = A[0:R] (R rows of stride lda, cin columns) times the (cin, 16) panel P, for R = 1..6 (a block's last rows).
PDMSSD_ALWAYS_INLINE void tile_rows(int R, const float* A, int64_t lda, const float* P, int64_t cin, Tile::Acc& acc) {
  switch (R) {
    case 6: Tile::run<6>(A, lda, P, cin, acc); break;
    case 5: Tile::run<5>(A, lda, P, cin, acc); break;
    case 4: Tile::run<4>(A, lda, P, cin, acc); break;
    case 3: Tile::run<3>(A, lda, P, cin, acc); break;
    case 2: Tile::run<2>(A, lda, P, cin, acc); break;
    default: Tile::run<1>(A, lda, P, cin, acc); break;
  }
}

// out (n, cpad) = ReLU(A (n, cin) W^T + b), W packed as panels.
inline void linear_relu(const float* A, int64_t n, int64_t cin, const float* panels, const float* b, int64_t cpad,
                        float* out) {
  Tile::Acc acc;
  for (int64_t c0 = 0; c0 < cpad; c0 += kPanel) {
    const float* P = panels + c0 * cin;
    for (int64_t r = 0; r < n; r += kTileRows) {
      const int R = int(std::min<int64_t>(kTileRows, n - r));
      tile_rows(R, A + r * cin, cin, P, cin, acc);
      for (int i = 0; i < R; ++i) Tile::store_relu(acc, i, b + c0, out + (r + i) * cpad + c0);
    }
  }
}

// mx[owner[r]] = max over the rows r of (A W^T)[r], no bias; mx (centres, cpad) initialised by the caller.
inline void linear_max(const float* A, int64_t n, int64_t cin, const float* panels, int64_t cpad,
                       const int32_t* owner, float* mx) {
  Tile::Acc acc;
  for (int64_t c0 = 0; c0 < cpad; c0 += kPanel) {
    const float* P = panels + c0 * cin;
    for (int64_t r = 0; r < n; r += kTileRows) {
      const int R = int(std::min<int64_t>(kTileRows, n - r));
      tile_rows(R, A + r * cin, cin, P, cin, acc);
      for (int i = 0; i < R; ++i) Tile::max_into(acc, i, mx + owner[r + i] * cpad + c0);
    }
  }
}

// The first layer of one ball's n rows, in group_first_layer's order of operations:
//   A[r] = ReLU(pp[j] + ((dx * w0 + dy * w1) + dz * w2)),  (dx, dy, dz) = xyz[j] - ctr,  j = idx[r].
inline void first_rows(const float* pp, const float* xyz, const float* q, const int64_t* idx, const float* wt,
                       int64_t n, int64_t C, float* A) {
  const float *w0 = wt, *w1 = wt + C, *w2 = wt + 2 * C;
  for (int64_t r = 0; r < n; ++r) {
    const int64_t j = idx[r];
    const float dx = xyz[3 * j] - q[0], dy = xyz[3 * j + 1] - q[1], dz = xyz[3 * j + 2] - q[2];
    const float* f = pp + j * C;
    float* a = A + r * C;
    for (int64_t c = 0; c < C; ++c) {
      const float v = f[c] + ((dx * w0[c] + dy * w1[c]) + dz * w2[c]);
      a[c] = v < 0.f ? 0.f : v;  // NaN stays NaN, as torch.relu
    }
  }
}

// Centres [m0, m1), one block: false when an index is out of range. A / B hold the rows, mx the block's maxima,
// owner each row's centre.
bool block(const Args& a, int64_t m0, int64_t m1, float* A, float* B, float* mx, int32_t* owner) {
  const Packed& net = *a.net;
  int64_t n = 0;
  for (int64_t m = m0; m < m1; ++m) {
    const int64_t cnt = std::min(a.count[m], a.K);
    const int64_t* ib = a.idx + m * a.K;
    for (int64_t r = 0; r < cnt; ++r) {
      if (ib[r] < 0 || ib[r] >= a.N) return false;
    }
    if (cnt <= 0) {  // an empty ball: the first layer sees zero input
      std::copy(a.fill, a.fill + a.C1, A + n * a.C1);
      owner[n++] = int32_t(m - m0);
      continue;
    }
    first_rows(a.pp, a.xyz, a.ctr + 3 * m, ib, a.wt, cnt, a.C1, A + n * a.C1);
    std::fill(owner + n, owner + n + cnt, int32_t(m - m0));
    n += cnt;
  }
  const size_t L = net.panels.size();
  for (size_t l = 0; l + 1 < L; ++l) {
    linear_relu(A, n, net.cin[l], net.panels[l].data(), net.bias[l].data(), net.cpad[l], B);
    std::swap(A, B);
  }
  const int64_t cp = net.cpad[L - 1], C = net.c[L - 1];
  std::fill(mx, mx + (m1 - m0) * cp, -INFINITY);
  linear_max(A, n, net.cin[L - 1], net.panels[L - 1].data(), cp, owner, mx);
  const float* b = net.bias[L - 1].data();
  for (int64_t m = m0; m < m1; ++m) {
    const float* x = mx + (m - m0) * cp;
    float* o = a.out + m * C;
    for (int64_t c = 0; c < C; ++c) {
      const float v = x[c] + b[c];
      o[c] = v < 0.f ? 0.f : v;
    }
  }
  return true;
}
