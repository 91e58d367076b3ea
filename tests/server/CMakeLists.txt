# Unit tests of the server: one binary per file under test.
metaadapt_test(sqlite_test SOURCES sqlite_test.cc LIBS metaadapt::server_lib)
metaadapt_test(schema_test SOURCES schema_test.cc LIBS metaadapt::server_lib)
metaadapt_test(store_test SOURCES store_test.cc LIBS metaadapt::server_lib)
metaadapt_test(record_session_test SOURCES record_session_test.cc LIBS metaadapt::server_lib)
metaadapt_test(server_test SOURCES server_test.cc LIBS metaadapt::server_lib)
metaadapt_test(training_jobs_test SOURCES training_jobs_test.cc LIBS metaadapt::server_lib)
