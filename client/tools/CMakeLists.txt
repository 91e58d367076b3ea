add_executable(metaadapt-ctl ctl_main.cc)
target_link_libraries(metaadapt-ctl PRIVATE metaadapt::client_lib absl::flags absl::flags_parse
                      absl::flags_usage absl::flags_config metaadapt::warnings)
