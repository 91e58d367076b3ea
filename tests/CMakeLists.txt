# metaadapt_test(NAME SOURCES... LIBS ... [LABEL unit|integration]): one
# GoogleTest binary, registered with ctest test by test so failures name the
# case. Labels say what a test needs, so that a kind runs on its own:
#   unit         nothing but the code under test (ctest -L unit: seconds)
#   integration  a real server on loopback (a child process or in-process)
#   bench        a benchmark's smoke run (tests/bench)
#   fuzz         the fuzz targets' replays and runs (build/fuzz)
# LABEL defaults to the folder's METAADAPT_TEST_LABEL, else unit.
include(GoogleTest)
function(metaadapt_test name)
  cmake_parse_arguments(ARG "" "LABEL" "SOURCES;LIBS" ${ARGN})
  if(NOT ARG_LABEL)
    set(ARG_LABEL unit)
    if(METAADAPT_TEST_LABEL)
      set(ARG_LABEL ${METAADAPT_TEST_LABEL})
    endif()
  endif()
  add_executable(${name} ${ARG_SOURCES})
  target_link_libraries(${name} PRIVATE ${ARG_LIBS} metaadapt::testing GTest::gtest_main GTest::gmock metaadapt::warnings)
  gtest_discover_tests(${name} DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 300 LABELS ${ARG_LABEL})
endfunction()

# The docs' generated blocks (results tables, the front page's status line)
# match docs/experiment/*.csv; and the check finds a changed number.
add_test(NAME docs_render_test COMMAND /usr/bin/python3 ${PROJECT_SOURCE_DIR}/docs/render.py --check)
add_test(NAME docs_render_self_test COMMAND /usr/bin/python3 ${PROJECT_SOURCE_DIR}/docs/render.py --self_test)
# The layers: the clients and the shared code include nothing of the server.
add_test(NAME layering_test COMMAND /usr/bin/python3 ${CMAKE_CURRENT_SOURCE_DIR}/layering_test.py ${PROJECT_SOURCE_DIR})
set_tests_properties(docs_render_test docs_render_self_test layering_test PROPERTIES LABELS unit)

add_subdirectory(testing)
add_subdirectory(common)
add_subdirectory(server)
add_subdirectory(integration)
add_subdirectory(robot)
add_subdirectory(bench)
add_subdirectory(learning)
add_subdirectory(fuzz)
add_subdirectory(world_model)
if(METAADAPT_BUILD_SIM)
  add_subdirectory(sim)
endif()
