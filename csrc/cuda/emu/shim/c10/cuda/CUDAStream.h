// CUDA emulation (tests only, see ../../cuda_emu.h): stands in for c10's header of the same name.
#pragma once
#include <c10/core/Device.h>

#include "cuda_emu.h"

namespace c10::cuda {
struct CUDAStream {};  // the emulation has one stream: the calling host thread
inline CUDAStream getCurrentCUDAStream(c10::DeviceIndex /*unused*/ = -1) { return {}; }
}  // namespace c10::cuda
