# The C++ Pinocchio peer of benchmarks/bench_real_arms.py: the same CCTC law and RK4 as
# oscarm's closed-loop kernel, on numeric Pinocchio from the wheel this environment imports
# (libpinocchio_default and its URDF parser library), -O3 without -march=native.
cmake_minimum_required(VERSION 3.24)
project(oscarm_pinocchio_peer LANGUAGES CXX)
set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_BUILD_TYPE Release)
set(CMAKE_CXX_FLAGS_RELEASE "-O3 -DNDEBUG")
find_package(pinocchio CONFIG REQUIRED)
find_package(Threads REQUIRED)
add_executable(pinocchio_cctc pinocchio_cctc.cpp)
target_link_libraries(pinocchio_cctc PRIVATE pinocchio::pinocchio_default pinocchio::pinocchio_parsers Threads::Threads)
