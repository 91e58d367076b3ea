# Unit and behaviour tests of the learning core (common/learning/); its
# benchmark is tests/bench/adapt_bench.cc.
metaadapt_test(policy_test SOURCES policy_test.cc LIBS metaadapt::learning)
metaadapt_test(importance_weights_test SOURCES importance_weights_test.cc LIBS metaadapt::learning)
metaadapt_test(adapt_test SOURCES adapt_test.cc LIBS metaadapt::learning)
metaadapt_test(standardize_test SOURCES standardize_test.cc LIBS metaadapt::learning)
metaadapt_test(manifold_test SOURCES manifold_test.cc LIBS metaadapt::learning)
