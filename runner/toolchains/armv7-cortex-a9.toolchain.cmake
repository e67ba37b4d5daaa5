# Cross build for the Zynq-7000's Cortex-A9: ARMv7-A, hard-float ABI, VFPv3 + NEON.
# -mfpu=neon is VFPv3-D32 + NEON (no VFPv4, no fused multiply-add, which the A9 lacks and qemu -cpu cortex-a9 traps).
# Needs Debian's g++-arm-linux-gnueabihf. Used by `murso-edge build-runner --arch armv7`.
set(CMAKE_SYSTEM_NAME Linux)
set(CMAKE_SYSTEM_PROCESSOR armv7-a)
set(CMAKE_C_COMPILER arm-linux-gnueabihf-gcc)
set(CMAKE_CXX_COMPILER arm-linux-gnueabihf-g++)
set(CMAKE_FIND_ROOT_PATH /usr/arm-linux-gnueabihf /usr/lib/arm-linux-gnueabihf)
set(CMAKE_FIND_ROOT_PATH_MODE_PROGRAM NEVER)
set(CMAKE_FIND_ROOT_PATH_MODE_LIBRARY ONLY)
set(CMAKE_FIND_ROOT_PATH_MODE_INCLUDE ONLY)
set(CMAKE_FIND_ROOT_PATH_MODE_PACKAGE ONLY)
set(CMAKE_C_FLAGS_INIT "-march=armv7-a -mtune=cortex-a9 -mfloat-abi=hard -mfpu=neon")
set(CMAKE_CXX_FLAGS_INIT "-march=armv7-a -mtune=cortex-a9 -mfloat-abi=hard -mfpu=neon")
