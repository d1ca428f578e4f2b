// Host emulation of the CUDA constructs the kernels of csrc/cuda use, so that the very .cu files nvcc compiles
// also build as host C++ (tests only: tests/cuda_emu.py, tests/test_cuda_emu.py; docs/ops.md says what it
// cannot show).
//
// * A launch runs the blocks one after the other on the calling thread. The CUDA threads of a block are fibers
//   (ucontext): each runs until it reaches __syncthreads() or returns; when every thread of the block has done so,
//   the barrier opens and the next round starts. A thread that returns while others wait at a barrier is an error
//   (a __syncthreads() in divergent code), as is a launch configuration CUDA refuses (empty grid, more than 1024
//   threads per block, grid too large).
// * The order in which blocks run, and in which the threads of a block run between two barriers, is index order
//   or a seeded shuffle (set_schedule): a result that depends on it (a race between barriers, the summation order
//   of atomics) shows up as a difference between schedules.
// * blockIdx / threadIdx / blockDim / gridDim are per-OS-thread variables the scheduler sets before resuming a
//   fiber. __shared__ arrays are static: one per kernel instantiation, which is per block because blocks do not
//   overlap (they are not cleared between blocks).
// * Atomics are plain read-modify-writes: fibers never interleave inside one.
#pragma once

#include <cmath>
#include <cstdint>
#include <functional>
#include <map>
#include <string>
#include <type_traits>
#include <utility>

#define __global__
#define __device__
#define __host__
#define __forceinline__ inline
#define __shared__ static

struct uint3 {
  unsigned int x, y, z;
};

struct dim3 {
  unsigned int x, y, z;
  constexpr dim3(unsigned int x_ = 1, unsigned int y_ = 1, unsigned int z_ = 1) : x(x_), y(y_), z(z_) {}
};

extern thread_local uint3 threadIdx;
extern thread_local uint3 blockIdx;
extern thread_local dim3 blockDim;
extern thread_local dim3 gridDim;

void __syncthreads();

template <typename T>
inline T atomicAdd(T* address, T val) {
  const T old = *address;
  *address = static_cast<T>(old + val);
  return old;
}

namespace pdmssd_emu {

// A grid or block size as the launch was given it: an integer (checked against CUDA's limits, where nvcc's
// conversion to dim3 would silently truncate) or a dim3.
struct LaunchSize {
  long long x, y, z;
  template <typename I, typename = std::enable_if_t<std::is_integral_v<I>>>
  LaunchSize(I n) : x(static_cast<long long>(n)), y(1), z(1) {}  // NOLINT(google-explicit-constructor)
  LaunchSize(dim3 d) : x(d.x), y(d.y), z(d.z) {}                   // NOLINT(google-explicit-constructor)
};

// Runs thread_body once per CUDA thread of the launch of kernel `name` (see the top of this file).
void run(const char* name, const LaunchSize& grid, const LaunchSize& block, const std::function<void()>& thread_body);

// Throws (as C10_CUDA_KERNEL_LAUNCH_CHECK does) if the last launch failed; clears the error.
void check_last_launch();

// 0: blocks and threads in index order; any other seed: a shuffle drawn from it, new at every launch.
void set_schedule(uint64_t seed);

struct LaunchRecord {
  long long launches, grid_x, block_x;  // launches so far; the last launch's grid.x and block.x
};
LaunchRecord launch_record();
// Kernel name (as written in the launch, e.g. "fps_kernel<scalar_t>") -> launches so far.
std::map<std::string, long long> launches_by_kernel();

template <typename... P>
class Launch {
 public:
  template <typename Stream>
  Launch(void (*kernel)(P...), LaunchSize grid, LaunchSize block, const Stream& /*unused: one host stream*/,
         const char* name)
      : kernel_(kernel), grid_(grid), block_(block), name_(name) {}

  template <typename... A>
  void operator()(A&&... args) const {
    auto kernel = kernel_;
    run(name_, grid_, block_, [&] { kernel(args...); });  // every thread gets its own copies of the parameters
  }

 private:
  void (*kernel_)(P...);
  LaunchSize grid_, block_;
  const char* name_;
};

template <typename... P, typename Stream>
Launch(void (*)(P...), LaunchSize, LaunchSize, const Stream&, const char*) -> Launch<P...>;

}  // namespace pdmssd_emu
