cmake_minimum_required(VERSION 3.18)
project(posesplat LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

find_package(Python 3.10 COMPONENTS Interpreter Development.Module REQUIRED)
execute_process(COMMAND "${Python_EXECUTABLE}" -m nanobind --cmake_dir
                OUTPUT_STRIP_TRAILING_WHITESPACE OUTPUT_VARIABLE nanobind_ROOT)
find_package(nanobind CONFIG REQUIRED)
find_package(Threads REQUIRED)

# The extension is built where it is installed, so it may use that CPU's vector units;
# set POSESPLAT_NATIVE=OFF to build a portable binary (e.g. for a wheel shipped elsewhere).
option(POSESPLAT_NATIVE "Optimise for the building machine's CPU" ON)
include(CheckCXXCompilerFlag)
set(POSESPLAT_ARCH_FLAGS "")
if(POSESPLAT_NATIVE)
  check_cxx_compiler_flag("-march=native" HAS_MARCH_NATIVE)
  check_cxx_compiler_flag("-mcpu=native" HAS_MCPU_NATIVE)
  if(HAS_MARCH_NATIVE)
    set(POSESPLAT_ARCH_FLAGS "-march=native")
  elseif(HAS_MCPU_NATIVE)
    set(POSESPLAT_ARCH_FLAGS "-mcpu=native")
  endif()
endif()

nanobind_add_module(_C NB_STATIC NOSTRIP
  csrc/bindings.cpp
  csrc/project.cpp
  csrc/binning.cpp
  csrc/rasterize.cpp
  csrc/ssim.cpp
  csrc/threads.cpp)
target_include_directories(_C PRIVATE csrc)
target_link_libraries(_C PRIVATE Threads::Threads)
if(NOT MSVC)
  # no -ffast-math: results must stay IEEE so that float64 gradchecks and bitwise tests hold
  # -ffp-contract=off: vector and scalar code round alike, so backward replays forward exactly
  # -fno-trapping-math (no value changes): lets GCC if-convert the compositing loops, which it
  # must do to vectorise them with AVX2 (without it they ran scalar on AVX2 machines)
  target_compile_options(_C PRIVATE -O3 ${POSESPLAT_ARCH_FLAGS} -ffp-contract=off -fno-math-errno
                         -fno-trapping-math -fopenmp-simd -Wall)
endif()
install(TARGETS _C LIBRARY DESTINATION posesplat)
