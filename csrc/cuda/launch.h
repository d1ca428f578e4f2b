// Kernel launch of the CUDA sources: PDMSSD_LAUNCH(kernel, grid, block, stream)(args...) is
// kernel<<<grid, block, 0, stream>>>(args...) under nvcc. With PDMSSD_CUDA_EMU (tests only: the same .cu files
// compiled as host C++ against csrc/cuda/emu) it runs the kernel's threads on the CPU instead.
#pragma once

#ifdef PDMSSD_CUDA_EMU
#include "cuda_emu.h"
#define PDMSSD_LAUNCH(kernel, grid, block, stream) ::pdmssd_emu::Launch(kernel, grid, block, stream, #kernel)
#else
#define PDMSSD_LAUNCH(kernel, grid, block, stream) kernel<<<grid, block, 0, stream>>>
#endif
