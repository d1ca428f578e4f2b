// Python bindings of the emulated CUDA kernels (tests only, tests/cuda_emu.py): the CUDA entry points of
// csrc/cuda under the names pdmssd.ops._ext gives them, on host tensors, plus the emulation's controls.
#include <torch/csrc/utils/pybind.h>  // pybind11 with the at::Tensor casters (not all of torch/extension.h)
#include <pybind11/stl.h>

#include "cuda_emu.h"
#include "ops.h"

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.doc() = "CUDA kernels of pdmssd.ops run by the host emulation of csrc/cuda/emu (tests only)";
  m.def("furthest_point_sample", &fps_cuda);
  m.def("ball_query", &ball_query_cuda);
  m.def("gather_forward", &gather_forward_cuda);
  m.def("gather_backward", &gather_backward_cuda);
  m.def("points_in_boxes", &points_in_boxes_cuda);
  m.def("set_schedule", &pdmssd_emu::set_schedule, "0: blocks and threads in index order; else a seeded shuffle");
  m.def("launch_record", [] {
    const auto r = pdmssd_emu::launch_record();
    return std::make_tuple(r.launches, r.grid_x, r.block_x);
  }, "(launches so far, grid.x and block.x of the last one)");
  m.def("launches_by_kernel", &pdmssd_emu::launches_by_kernel, "kernel name as launched -> launches so far");
}
