# The SQLite wrapper (statements, transactions, status codes), the lock file
# that keeps one process per database, and online backups: what the
# server's store and the client's spool share.
add_library(metaadapt_sqlite STATIC backup.cc file_lock.cc sqlite.cc)
add_library(metaadapt::sqlite ALIAS metaadapt_sqlite)
target_include_directories(metaadapt_sqlite PUBLIC ${PROJECT_SOURCE_DIR})
target_link_libraries(metaadapt_sqlite PUBLIC metaadapt::base SQLite::SQLite3 absl::flat_hash_map
                      PRIVATE metaadapt::warnings)
