# metaadapt_test(NAME SOURCES... LIBS ...): one GoogleTest binary, registered
# with ctest test by test so failures name the case.
include(GoogleTest)
function(metaadapt_test name)
  cmake_parse_arguments(ARG "" "" "SOURCES;LIBS" ${ARGN})
  add_executable(${name} ${ARG_SOURCES})
  target_link_libraries(${name} PRIVATE ${ARG_LIBS} metaadapt::testing GTest::gtest_main GTest::gmock metaadapt::warnings)
  gtest_discover_tests(${name} DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 300)
endfunction()

add_subdirectory(testing)
add_subdirectory(common)
add_subdirectory(server)
add_subdirectory(client)
add_subdirectory(integration)
add_subdirectory(bench)
if(METAADAPT_BUILD_SIM AND EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/sim/CMakeLists.txt)
  add_subdirectory(sim)
endif()
