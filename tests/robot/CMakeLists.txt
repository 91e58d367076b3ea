# The robot client's pieces without a server (client/robot): pairing frames
# with commands, reading its logs. Against a real server: integration/robot_test.
metaadapt_test(robot_log_test SOURCES robot_log_test.cc LIBS metaadapt::robot)
