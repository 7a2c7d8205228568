# CMake toolchain file for `tools/test.sh --jpeg-c-only`: builds the vendored
# libjpeg-turbo (turbojpeg-sys) without its SIMD code, as on a machine without
# nasm, so that its plain C code paths are what the JPEG test compares with
# TensorFlow. (option() keeps a value already in the cache.)
set(WITH_SIMD OFF CACHE BOOL "libjpeg-turbo without SIMD extensions" FORCE)
