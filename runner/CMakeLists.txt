# murso-run: the board program, one static executable (ncnn + murso_run.cpp; no Python, no shared libraries).
#
# Built by `murso-edge build-runner --arch armv7|aarch64|x86_64` (src/murso_edge/runner_build.py), which fetches
# ncnn's source (the registry's sdist, pinned by sha256 in ncnn-source.json) into build/ncnn-src and passes
#   -DNCNN_SOURCE_DIR=<that folder> [-DCMAKE_TOOLCHAIN_FILE=toolchains/<arch>.toolchain.cmake]
# Needs: cmake, a C++ compiler for the target, nlohmann-json3-dev (header only) and libsodium-dev for the target
# (static libsodium.a: SHA-256 of the bundle files, Ed25519 for --trust).
cmake_minimum_required(VERSION 3.16)
project(murso_run CXX C)

# static only: point FindOpenMP (inside ncnn) at the compiler's libgomp.a, which -static links into the program
set(CMAKE_FIND_LIBRARY_SUFFIXES .a)
foreach(_lib gomp pthread)
    execute_process(COMMAND ${CMAKE_CXX_COMPILER} -print-file-name=lib${_lib}.a OUTPUT_VARIABLE _path
                    OUTPUT_STRIP_TRAILING_WHITESPACE)
    if(EXISTS "${_path}")
        set(OpenMP_${_lib}_LIBRARY "${_path}" CACHE FILEPATH "" FORCE)
    endif()
endforeach()

if(NOT CMAKE_BUILD_TYPE)
    set(CMAKE_BUILD_TYPE Release CACHE STRING "" FORCE)
endif()
if(NOT NCNN_SOURCE_DIR OR NOT EXISTS "${NCNN_SOURCE_DIR}/src/net.h")
    message(FATAL_ERROR "NCNN_SOURCE_DIR must name an unpacked ncnn source tree (murso-edge build-runner fetches it)")
endif()

# --- ncnn, as small as the model allows: CPU only, no tools, only the layers a pnnx-converted Mobile-URSONet uses
# (Input, Split, Convolution, ConvolutionDepthWise, BinaryOp, Pooling, InnerProduct; Gemm, whose int8 tiles the
# convolutions call), those int8 inference creates
# internally (Quantize, Dequantize, Requantize, Cast, Packing), the fused activations ncnn instantiates as layers (ReLU, Clip,
# Sigmoid, HardSwish, Mish, Swish) and a few shape layers a converter may emit around the heads. A model with any
# other layer is refused at load time, by name.
set(MURSO_NCNN_LAYERS
    input split convolution convolutiondepthwise binaryop pooling innerproduct gemm
    quantize dequantize requantize cast packing
    relu clip sigmoid hardswish mish swish
    flatten reshape softmax concat slice padding eltwise noop dropout memorydata crop permute unaryop)
file(GLOB _all_layers RELATIVE "${NCNN_SOURCE_DIR}/src/layer" "${NCNN_SOURCE_DIR}/src/layer/*.cpp")
foreach(_f ${_all_layers})
    string(REGEX REPLACE "\\.cpp$" "" _name "${_f}")
    list(FIND MURSO_NCNN_LAYERS "${_name}" _keep)
    if(_keep EQUAL -1)
        set(WITH_LAYER_${_name} OFF CACHE BOOL "" FORCE)
    else()
        set(WITH_LAYER_${_name} ON CACHE BOOL "" FORCE)
    endif()
endforeach()

macro(murso_ncnn_option name value)
    set(${name} ${value} CACHE BOOL "" FORCE)
endmacro()
murso_ncnn_option(NCNN_VULKAN OFF)
murso_ncnn_option(NCNN_BUILD_TOOLS OFF)
murso_ncnn_option(NCNN_BUILD_EXAMPLES OFF)
murso_ncnn_option(NCNN_BUILD_BENCHMARK OFF)
murso_ncnn_option(NCNN_BUILD_TESTS OFF)
murso_ncnn_option(NCNN_PYTHON OFF)
murso_ncnn_option(NCNN_SHARED_LIB OFF)
murso_ncnn_option(NCNN_INSTALL_SDK OFF)
murso_ncnn_option(NCNN_SIMPLEOCV ON)        # cv::imdecode via ncnn's own copy of stb_image (PNG, JPEG, BMP)
murso_ncnn_option(NCNN_PIXEL_ROTATE OFF)
murso_ncnn_option(NCNN_PIXEL_AFFINE OFF)
murso_ncnn_option(NCNN_PIXEL_DRAWING OFF)
murso_ncnn_option(NCNN_C_API OFF)
murso_ncnn_option(NCNN_PLATFORM_API OFF)
murso_ncnn_option(NCNN_BF16 OFF)
murso_ncnn_option(NCNN_INT8 ON)
murso_ncnn_option(NCNN_OPENMP ON)           # libgomp.a links statically (measured: see docs)
# One ISA per binary, fixed at compile time: no runtime dispatch into kernels the target core may not have.
murso_ncnn_option(NCNN_RUNTIME_CPU OFF)
if(MURSO_ARCH STREQUAL "armv7")
    murso_ncnn_option(NCNN_VFPV4 OFF)       # Cortex-A9: VFPv3 + NEON only
elseif(MURSO_ARCH STREQUAL "aarch64")
    foreach(_opt NCNN_ARM82 NCNN_ARM82DOT NCNN_ARM82FP16FML NCNN_ARM84BF16 NCNN_ARM84I8MM NCNN_ARM86SVE)
        murso_ncnn_option(${_opt} OFF)     # Cortex-A53: ARMv8.0
    endforeach()
elseif(MURSO_ARCH STREQUAL "x86_64")
    foreach(_opt NCNN_AVX NCNN_FMA NCNN_F16C NCNN_AVX2 NCNN_AVXVNNI NCNN_AVX512 NCNN_XOP NCNN_FMA4)
        murso_ncnn_option(${_opt} OFF)     # baseline x86-64 (SSE2): runs on any x86_64 host
    endforeach()
endif()
add_subdirectory("${NCNN_SOURCE_DIR}" ncnn EXCLUDE_FROM_ALL)
# Cross-ISA parity (docs/deploy.md): the x86_64 build (SSE2, no FMA) and armv7 (VFPv3/NEON: vmla is not fused) round
# every multiply and every add; on aarch64 GCC would contract a * b + c into one fused fmla (ncnn builds with -Ofast
# -ffast-math, GNU dialect), so ncnn's floats there would differ from the others in the last bit. Given after ncnn's
# own options, this wins. runner/patches/0002 and 0003 take the explicit fused multiply-adds out of aarch64's
# Dequantize and of the stem conv's kernel.
if(MURSO_ARCH STREQUAL "aarch64")
    target_compile_options(ncnn PRIVATE -ffp-contract=off)
endif()
# ncnn's -ffast-math also lets GCC reorder float sums and turn a division into a multiplication by a rounded
# reciprocal, and it does so differently per ISA: the x86_64 build vectorised the generic global average pool's sum
# (4 partial sums) while ARM's NEON kernel sums each channel in order, so 113 of 1,280 pooled values differed in the
# last bit on one of 128 images (seed 11) and moved the heads' int8 input. Scalar code keeps the source's order and
# exact division on every arch (intrinsic kernels are not affected; runner/patches/0004 makes ARM's pool divide).
target_compile_options(ncnn PRIVATE -fno-associative-math -fno-reciprocal-math)

# --- the program
find_path(NLOHMANN_JSON_INCLUDE nlohmann/json.hpp PATHS /usr/include NO_CMAKE_FIND_ROOT_PATH REQUIRED)
# Debian multiarch: libsodium-dev:<arch> puts libsodium.a in /usr/lib/<triplet> (pass -DSODIUM_STATIC=... elsewhere)
find_path(SODIUM_INCLUDE sodium.h PATHS /usr/include NO_CMAKE_FIND_ROOT_PATH REQUIRED)
find_library(SODIUM_STATIC NAMES libsodium.a PATHS "/usr/lib/${CMAKE_LIBRARY_ARCHITECTURE}" NO_CMAKE_FIND_ROOT_PATH
             NO_DEFAULT_PATH REQUIRED)

add_executable(murso-run murso_run.cpp)
set_target_properties(murso-run PROPERTIES CXX_STANDARD 17 CXX_STANDARD_REQUIRED ON)
target_include_directories(murso-run PRIVATE "${NLOHMANN_JSON_INCLUDE}" "${SODIUM_INCLUDE}")
target_link_libraries(murso-run PRIVATE ncnn "${SODIUM_STATIC}")
target_link_options(murso-run PRIVATE -static -s)
# run.py's float32 arithmetic, operation by operation: no fused multiply-add contraction (aarch64 would fuse)
target_compile_options(murso-run PRIVATE -ffp-contract=off -Wall)
# 64-bit file sizes and inode numbers on armv7 too (stat() and readdir() fail with EOVERFLOW on large file systems)
target_compile_definitions(murso-run PRIVATE MURSO_ARCH="${MURSO_ARCH}" _FILE_OFFSET_BITS=64)
