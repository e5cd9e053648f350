# Builds oscarm.symbolic._bridge: Pinocchio's headers instantiated for casadi::SX.
cmake_minimum_required(VERSION 3.24)
project(oscarm_bridge LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
# Template instantiation for SX dominates the build; -O1 is as fast to build as -O0 and the
# bridge runs once per model variant, so optimising it further buys nothing.
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()
set(CMAKE_CXX_FLAGS_RELEASE "-O1")

find_package(Python 3.11 REQUIRED COMPONENTS Interpreter Development.Module)

# Everything is located through the Python that runs the build, so the bridge links exactly the
# libcasadi.so and the Pinocchio headers that the same environment imports.
execute_process(
  COMMAND "${Python_EXECUTABLE}" -c
    "import os, casadi, nanobind, cmeel; print(os.path.join(os.path.dirname(casadi.__file__), 'cmake') + ';' + nanobind.cmake_dir() + ';' + cmeel.__path__[0].rsplit(os.sep, 1)[0] + '/cmeel.prefix')"
  OUTPUT_VARIABLE _oscarm_prefixes OUTPUT_STRIP_TRAILING_WHITESPACE COMMAND_ERROR_IS_FATAL ANY)
list(GET _oscarm_prefixes 0 casadi_DIR)
list(GET _oscarm_prefixes 1 nanobind_DIR)
list(GET _oscarm_prefixes 2 _cmeel_prefix)
list(PREPEND CMAKE_PREFIX_PATH "${_cmeel_prefix}")

find_package(nanobind CONFIG REQUIRED)
find_package(casadi CONFIG REQUIRED)
find_package(pinocchio CONFIG REQUIRED)

nanobind_add_module(_bridge NB_STATIC bridge.cpp)
# casadi::casadi carries the definitions libcasadi was built with (thread-safe symbolics), which
# change class layouts; pinocchio_headers is header-only, so no Pinocchio library is linked.
target_link_libraries(_bridge PRIVATE casadi::casadi pinocchio::pinocchio_headers)
target_link_options(_bridge PRIVATE "LINKER:--as-needed")
file(READ "${CMAKE_CURRENT_SOURCE_DIR}/bridge.cpp" _bridge_source)
string(SHA256 _bridge_hash "${_bridge_source}")
string(SUBSTRING "${_bridge_hash}" 0 16 _bridge_hash)
cmake_path(GET CMAKE_CURRENT_SOURCE_DIR PARENT_PATH _oscarm_source_dir)
target_compile_definitions(_bridge PRIVATE
  OSCARM_BRIDGE_VERSION="${_bridge_hash}"
  OSCARM_SOURCE_DIR="${_oscarm_source_dir}")
# Found at run time next to the casadi package that Python imports: site-packages/casadi.
set_target_properties(_bridge PROPERTIES INSTALL_RPATH "$ORIGIN/../../casadi")
install(TARGETS _bridge LIBRARY DESTINATION oscarm/symbolic)
