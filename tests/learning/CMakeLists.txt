# Unit and behaviour tests of the learning core (common/learning/), and its
# benchmark (tests/bench/adapt_bench.cc, built here with the library).
metaadapt_test(policy_test SOURCES policy_test.cc LIBS metaadapt::learning)
metaadapt_test(importance_weights_test SOURCES importance_weights_test.cc LIBS metaadapt::learning)
metaadapt_test(adapt_test SOURCES adapt_test.cc LIBS metaadapt::learning)

add_executable(adapt_bench ${CMAKE_SOURCE_DIR}/tests/bench/adapt_bench.cc)
target_link_libraries(adapt_bench PRIVATE metaadapt::learning metaadapt::warnings)
# Where it finds its PyTorch baseline script (tests/bench/adapt_torch_bench.py).
target_compile_definitions(adapt_bench PRIVATE METAADAPT_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
add_test(NAME adapt_bench_smoke COMMAND adapt_bench --smoke)
set_tests_properties(adapt_bench_smoke PROPERTIES TIMEOUT 60)
metaadapt_test(standardize_test SOURCES standardize_test.cc LIBS metaadapt::learning)
metaadapt_test(manifold_test SOURCES manifold_test.cc LIBS metaadapt::learning)
