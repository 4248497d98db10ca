# The embedded RHC step: the generated OSQP solver, the step library and its replay check.
# Plain C99 and libm; no Python. Build: cmake -S . -B build && cmake --build build
cmake_minimum_required(VERSION 3.15)
project(rhc_step C)

set(CMAKE_C_STANDARD 99)
set(CMAKE_C_STANDARD_REQUIRED ON)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()
# The target's code-generation flags, for every source: an MCU's (-mcpu=cortex-m7 ...), or a
# host's vector level (rhc-hil codegen passes -march=x86-64-v3 where the CPU has it). Empty:
# the compiler's baseline. Whatever they are, replay checks the result against Python.
set(RHC_TARGET_FLAGS "" CACHE STRING "code-generation flags for the target CPU")
separate_arguments(TARGET_FLAGS UNIX_COMMAND "${RHC_TARGET_FLAGS}")
add_compile_options(${TARGET_FLAGS})
set(WARNINGS -Wall -Wextra -Werror)
# OSQP's generated sources trip five warning classes of -Wall -Wextra; they are built with
# the same flags less those five, and everything of ours with all of them.
set(OSQP_QUIET -Wno-empty-body -Wno-missing-field-initializers -Wno-parentheses -Wno-unused-function
    -Wno-unused-parameter)

file(GLOB OSQP_SOURCES ${CMAKE_CURRENT_SOURCE_DIR}/osqp/src/*.c)
set(OSQP_INCLUDES ${CMAKE_CURRENT_SOURCE_DIR}/osqp ${CMAKE_CURRENT_SOURCE_DIR}/osqp/inc/public
    ${CMAKE_CURRENT_SOURCE_DIR}/osqp/inc/private)
set(STEP_SOURCES rhc_step.c timeline.c timeline_step.c ${OSQP_SOURCES} ${CMAKE_CURRENT_SOURCE_DIR}/osqp/workspace.c)
set_source_files_properties(${OSQP_SOURCES} ${CMAKE_CURRENT_SOURCE_DIR}/osqp/workspace.c PROPERTIES
    COMPILE_OPTIONS "${OSQP_QUIET}")

# The timeline's instants (first + j Ts) must round as Python's do, operation by operation: the
# Python copy of the timeline holds the same instants, and a move an ulp early would not be
# superseded. A fused multiply-add rounds once, so none is made there.
set_source_files_properties(timeline.c PROPERTIES COMPILE_OPTIONS "-ffp-contract=off")

add_library(rhc_step STATIC ${STEP_SOURCES})
add_library(rhc_step_shared SHARED ${STEP_SOURCES})
set_target_properties(rhc_step_shared PROPERTIES OUTPUT_NAME rhc_step)
foreach(target rhc_step rhc_step_shared)
  target_include_directories(${target} PUBLIC ${CMAKE_CURRENT_SOURCE_DIR} ${OSQP_INCLUDES})
  target_compile_options(${target} PRIVATE ${WARNINGS})
  target_link_libraries(${target} PUBLIC m)
endforeach()

add_executable(replay replay.c)
target_compile_options(replay PRIVATE ${WARNINGS})
target_link_libraries(replay PRIVATE rhc_step)

# The frames' known answers (E2E Profile 1's example, a frozen WheelCmd): `ctest`, or run it.
add_executable(protocol_check protocol_check.c rhc_moves.c rhc_protocol.c rhc_dbc.c)
target_compile_options(protocol_check PRIVATE ${WARNINGS})
target_link_libraries(protocol_check PRIVATE m)
enable_testing()
add_test(NAME protocol_check COMMAND protocol_check)

# The controller's loop core on a simulated clock, against a drive of its own: `ctest`, or run it.
set(CORE_SOURCES controller_core.c rhc_protocol.c rhc_moves.c latency.c rhc_dbc.c)
add_executable(loop_core_check loop_core_check.c ${CORE_SOURCES})
target_compile_options(loop_core_check PRIVATE ${WARNINGS})
target_link_libraries(loop_core_check PRIVATE rhc_step m)
add_test(NAME loop_core_check COMMAND loop_core_check)

# The controller process in C: SocketCAN (Linux), or the loopback bus server.
if(CMAKE_SYSTEM_NAME STREQUAL "Linux")
  add_executable(rhc-controller rhc_controller.c ${CORE_SOURCES} can_link.c)
  target_compile_options(rhc-controller PRIVATE ${WARNINGS})
  target_link_libraries(rhc-controller PRIVATE rhc_step m)
endif()
