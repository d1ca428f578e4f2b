// The scheduler of the CUDA emulation (see cuda_emu.h): blocks in turn, the threads of a block as fibers that
// meet at __syncthreads().
#include "cuda_emu.h"

#include <c10/util/Exception.h>
#include <ucontext.h>

#include <algorithm>
#include <memory>
#include <numeric>
#include <random>
#include <vector>

thread_local uint3 threadIdx{0, 0, 0};
thread_local uint3 blockIdx{0, 0, 0};
thread_local dim3 blockDim;
thread_local dim3 gridDim;

namespace pdmssd_emu {
namespace {

constexpr size_t kStackBytes = 64 * 1024;  // the kernels are leaf functions with a few locals
constexpr long long kMaxThreadsPerBlock = 1024;
constexpr long long kMaxGridX = (1LL << 31) - 1, kMaxGridYZ = 65535;

struct Fiber {
  ucontext_t context;
  std::unique_ptr<char[]> stack;
  uint3 index;
  bool done;
};

// Per OS thread: a launch runs entirely on the thread that made it.
thread_local std::vector<Fiber> fibers;
thread_local ucontext_t scheduler;
thread_local Fiber* current = nullptr;
thread_local const std::function<void()>* body = nullptr;
thread_local std::string last_error;
thread_local uint64_t schedule_seed = 0;
thread_local std::mt19937_64 rng;
thread_local LaunchRecord record{0, 0, 0};
std::map<std::string, long long> per_kernel;  // launches from any thread (the tests launch from one)

void fiber_main() {
  (*body)();
  current->done = true;  // returning resumes the scheduler (uc_link)
}

std::string configuration_error(const LaunchSize& g, const LaunchSize& b) {
  const long long threads = b.x * b.y * b.z;
  if (g.x < 1 || g.y < 1 || g.z < 1 || b.x < 1 || b.y < 1 || b.z < 1)
    return "invalid configuration argument: an empty grid or block";
  if (threads > kMaxThreadsPerBlock || b.z > 64) return "invalid configuration argument: too many threads per block";
  if (g.x > kMaxGridX || g.y > kMaxGridYZ || g.z > kMaxGridYZ) return "invalid configuration argument: grid too large";
  return {};
}

// Runs one round: every live fiber of the block, in `order`, until its next barrier or its end.
// Returns the number of fibers now waiting at the barrier.
size_t run_round(const std::vector<size_t>& order) {
  size_t waiting = 0;
  for (size_t t : order) {
    Fiber& f = fibers[t];
    if (f.done) continue;
    threadIdx = f.index;
    current = &f;
    swapcontext(&scheduler, &f.context);
    if (!f.done) ++waiting;
  }
  current = nullptr;
  return waiting;
}

std::vector<size_t> order_of(size_t n) {
  std::vector<size_t> order(n);
  std::iota(order.begin(), order.end(), size_t{0});
  if (schedule_seed) std::shuffle(order.begin(), order.end(), rng);
  return order;
}

}  // namespace

void run(const char* name, const LaunchSize& grid, const LaunchSize& block,
         const std::function<void()>& thread_body) {
  record = {record.launches + 1, grid.x, block.x};
  ++per_kernel[name];
  std::string err = configuration_error(grid, block);
  if (!err.empty()) {
    last_error = err;
    return;
  }
  TORCH_CHECK(body == nullptr, "pdmssd_emu: a kernel launch inside a kernel");
  const size_t n = static_cast<size_t>(block.x * block.y * block.z);
  if (fibers.size() < n) fibers.resize(n);
  for (Fiber& f : fibers)
    if (!f.stack) f.stack.reset(new char[kStackBytes]);  // not value-initialised: untouched pages stay unmapped
  body = &thread_body;
  gridDim = dim3(grid.x, grid.y, grid.z);
  blockDim = dim3(block.x, block.y, block.z);
  const size_t blocks = static_cast<size_t>(grid.x * grid.y * grid.z);
  for (size_t bi : order_of(blocks)) {
    blockIdx = uint3{static_cast<unsigned>(bi % grid.x), static_cast<unsigned>(bi / grid.x % grid.y),
                     static_cast<unsigned>(bi / (grid.x * grid.y))};
    for (size_t t = 0; t < n; ++t) {
      Fiber& f = fibers[t];
      f.index = uint3{static_cast<unsigned>(t % block.x), static_cast<unsigned>(t / block.x % block.y),
                      static_cast<unsigned>(t / (block.x * block.y))};
      f.done = false;
      getcontext(&f.context);
      f.context.uc_stack.ss_sp = f.stack.get();
      f.context.uc_stack.ss_size = kStackBytes;
      f.context.uc_link = &scheduler;
      makecontext(&f.context, fiber_main, 0);
    }
    for (size_t round = 0;; ++round) {
      const size_t waiting = run_round(order_of(n));
      if (waiting == 0) break;  // every thread returned
      const size_t returned = static_cast<size_t>(
          std::count_if(fibers.begin(), fibers.begin() + n, [](const Fiber& f) { return f.done; }));
      if (returned) {  // the waiting fibers are abandoned: their frames hold only trivially destructible locals
        err = "__syncthreads() in divergent code: in block " + std::to_string(bi) + ", " + std::to_string(returned) +
              " threads returned while " + std::to_string(waiting) + " wait at barrier " + std::to_string(round + 1);
        break;
      }
    }
    if (!err.empty()) break;
  }
  body = nullptr;
  last_error = err;
}

void check_last_launch() {
  std::string err;
  std::swap(err, last_error);
  TORCH_CHECK(err.empty(), "CUDA kernel launch (emulated) failed: ", err);
}

void set_schedule(uint64_t seed) {
  schedule_seed = seed;
  rng.seed(seed);
}

LaunchRecord launch_record() { return record; }

std::map<std::string, long long> launches_by_kernel() { return per_kernel; }

}  // namespace pdmssd_emu

void __syncthreads() {
  using namespace pdmssd_emu;
  TORCH_CHECK(current != nullptr, "pdmssd_emu: __syncthreads() outside a kernel");
  swapcontext(&current->context, &scheduler);
}
