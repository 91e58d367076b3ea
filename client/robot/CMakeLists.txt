# The robot client: a robot's run (frames, commands, takeovers; recorded or
# live: live.h) paired in time and recorded (robot_log.h), drive mode
# (drive.h), and the metaadapt-robot binary.
find_package(OpenCV REQUIRED COMPONENTS core imgproc imgcodecs videoio)
add_library(metaadapt_robot STATIC drive.cc live.cc robot_log.cc)
add_library(metaadapt::robot ALIAS metaadapt_robot)
target_link_libraries(metaadapt_robot
  PUBLIC metaadapt::client_lib metaadapt::world_model opencv_core opencv_imgproc opencv_imgcodecs opencv_videoio
  PRIVATE metaadapt::warnings)

add_executable(metaadapt-robot main.cc)
target_link_libraries(metaadapt-robot PRIVATE metaadapt::robot metaadapt::channel_flags absl::flags absl::flags_parse absl::flags_usage
                      absl::flags_config metaadapt::warnings)
install(TARGETS metaadapt-robot RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})
