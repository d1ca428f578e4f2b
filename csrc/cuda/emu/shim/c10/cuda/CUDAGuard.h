// CUDA emulation (tests only, see ../../cuda_emu.h): stands in for c10's header of the same name.
#pragma once
#include <c10/core/Device.h>

#include "cuda_emu.h"

namespace c10::cuda {
struct CUDAGuard {  // tensors are host tensors here: no device to switch to
  explicit CUDAGuard(c10::Device /*unused*/) {}
};
}  // namespace c10::cuda
