// Top-k indices per row: descending score, equal scores in ascending index order.
#include "ops.h"

#include <ATen/Parallel.h>

#include <algorithm>
#include <numeric>
#include <vector>

at::Tensor topk_indices_cpu(const at::Tensor& scores, int64_t k) {
  PDMSSD_CHECK_INPUT(scores);
  const int64_t B = scores.size(0), N = scores.size(1);
  TORCH_CHECK(k >= 1 && k <= N, "topk_indices_cpu: need 1 <= k <= N");
  auto out = at::empty({B, k}, scores.options().dtype(at::kLong));
  int64_t* o = out.data_ptr<int64_t>();
  AT_DISPATCH_FLOATING_TYPES(scores.scalar_type(), "topk_indices_cpu", [&] {
    const scalar_t* s = scores.data_ptr<scalar_t>();
    at::parallel_for(0, B, 1, [&](int64_t b0, int64_t b1) {
      std::vector<int64_t> order(N);
      for (int64_t b = b0; b < b1; ++b) {
        const scalar_t* sb = s + b * N;
        std::iota(order.begin(), order.end(), 0);
        // A strict total order (score desc, index asc): the result does not depend on the sort algorithm.
        auto before = [sb](int64_t u, int64_t v) { return sb[u] > sb[v] || (sb[u] == sb[v] && u < v); };
        std::partial_sort(order.begin(), order.begin() + k, order.end(), before);
        std::copy(order.begin(), order.begin() + k, o + b * k);
      }
    });
  });
  return out;
}
