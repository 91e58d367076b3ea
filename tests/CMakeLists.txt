# metaadapt_test(NAME SOURCES... LIBS ...): one GoogleTest binary, registered
# with ctest test by test so failures name the case.
include(GoogleTest)
function(metaadapt_test name)
  cmake_parse_arguments(ARG "" "" "SOURCES;LIBS" ${ARGN})
  add_executable(${name} ${ARG_SOURCES})
  target_link_libraries(${name} PRIVATE ${ARG_LIBS} metaadapt::testing GTest::gtest_main GTest::gmock metaadapt::warnings)
  gtest_discover_tests(${name} DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 300)
endfunction()

# The docs' generated blocks (results tables, the front page's status line)
# match docs/experiment/*.csv; and the check finds a changed number.
add_test(NAME docs_render_test COMMAND /usr/bin/python3 ${PROJECT_SOURCE_DIR}/docs/render.py --check)
add_test(NAME docs_render_self_test COMMAND /usr/bin/python3 ${PROJECT_SOURCE_DIR}/docs/render.py --self_test)

add_subdirectory(testing)
add_subdirectory(common)
add_subdirectory(server)
add_subdirectory(integration)
add_subdirectory(bench)
add_subdirectory(learning)
add_subdirectory(fuzz)
add_subdirectory(world_model)
if(METAADAPT_BUILD_SIM)
  add_subdirectory(sim)
endif()
