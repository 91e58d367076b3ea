# metaadapt-ctl: the commands (ctl.h, a library the tests can link) and a
# main that only parses flags.
add_library(metaadapt_ctl STATIC ctl.cc)
add_library(metaadapt::ctl ALIAS metaadapt_ctl)
target_link_libraries(metaadapt_ctl PUBLIC metaadapt::client_lib PRIVATE metaadapt::warnings)

add_executable(metaadapt-ctl ctl_main.cc)
target_link_libraries(metaadapt-ctl PRIVATE metaadapt::ctl metaadapt::channel_flags absl::flags absl::flags_parse
                      absl::flags_usage absl::flags_config metaadapt::warnings)
install(TARGETS metaadapt-ctl RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})
