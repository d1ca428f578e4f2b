// CUDA emulation (tests only, see ../../cuda_emu.h): stands in for ATen's header of the same name.
#pragma once
#include "cuda_emu.h"

template <typename T>
inline void gpuAtomicAdd(T* address, T val) {
  atomicAdd(address, val);
}
