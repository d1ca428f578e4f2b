// CUDA emulation (tests only, see ../../cuda_emu.h): stands in for c10's header of the same name.
#pragma once
#include "cuda_emu.h"

#define C10_CUDA_KERNEL_LAUNCH_CHECK() ::pdmssd_emu::check_last_launch()
