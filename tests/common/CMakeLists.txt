# Unit tests of the code server and clients share (common/).
metaadapt_test(hash_test SOURCES hash_test.cc LIBS metaadapt::common)
metaadapt_test(observation_test SOURCES observation_test.cc LIBS metaadapt::common PkgConfig::SPNG)
metaadapt_test(log_test SOURCES log_test.cc LIBS metaadapt::common)
metaadapt_test(status_matchers_test SOURCES status_matchers_test.cc LIBS metaadapt::common gRPC::grpc++)
