# Fuzz targets (LLVMFuzzerTestOneInput). With METAADAPT_FUZZ (the "fuzz"
# preset: Debian's clang, the project compiled with
# -fsanitize=fuzzer-no-link,address,undefined) they link libFuzzer; ctest
# replays the kept inputs (-runs=0) and fuzzes each target for
# METAADAPT_FUZZ_RUNS inputs from a fixed seed, so that the suite's fuzzing
# is the same every time (deploy/fuzz.sh; its SECONDS argument is the long,
# time-bounded run). In every other build they link
# regression_main.cc, and ctest replays corpus/<target>/ through them, so
# that what fuzzing once found stays fixed.
set_property(DIRECTORY PROPERTY LABELS fuzz)
option(METAADAPT_FUZZ "link the fuzz targets with libFuzzer (clang)" OFF)
set(METAADAPT_FUZZ_RUNS 20000 CACHE STRING "inputs each fuzz target runs in ctest's fuzz build")

function(metaadapt_fuzz_target name)
  cmake_parse_arguments(ARG "" "" "LIBS" ${ARGN})
  add_executable(${name} ${name}.cc)
  target_link_libraries(${name} PRIVATE ${ARG_LIBS} metaadapt::warnings)
  target_include_directories(${name} PRIVATE ${PROJECT_SOURCE_DIR})
  set(corpus ${CMAKE_CURRENT_SOURCE_DIR}/corpus/${name})
  if(METAADAPT_FUZZ)
    target_link_options(${name} PRIVATE -fsanitize=fuzzer)
    add_test(NAME ${name}_regression COMMAND ${name} -runs=0 ${corpus})
    # New inputs go to a folder of the build (the first corpus folder);
    # the kept ones are read from the source tree.
    set(work ${CMAKE_CURRENT_BINARY_DIR}/corpus_work/${name})
    file(MAKE_DIRECTORY ${work})
    file(MAKE_DIRECTORY ${CMAKE_CURRENT_BINARY_DIR}/artifacts)
    add_test(NAME ${name}_short
             COMMAND ${name} -seed=1 -runs=${METAADAPT_FUZZ_RUNS} -timeout=10 -rss_limit_mb=2048
                     -print_final_stats=1 -artifact_prefix=${CMAKE_CURRENT_BINARY_DIR}/artifacts/${name}-
                     ${work} ${corpus})
    set_tests_properties(${name}_short PROPERTIES TIMEOUT 600)
  else()
    target_sources(${name} PRIVATE regression_main.cc)
    add_test(NAME ${name}_regression COMMAND ${name} ${corpus})
  endif()
endfunction()

metaadapt_fuzz_target(image_fuzz LIBS metaadapt::observation)
metaadapt_fuzz_target(weights_blob_fuzz LIBS metaadapt::server_lib)
metaadapt_fuzz_target(world_model_fuzz LIBS metaadapt::world_model)
metaadapt_fuzz_target(record_session_fuzz LIBS metaadapt::server_lib)
