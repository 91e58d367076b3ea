# The Python package's native part, built by scikit-build-core when pip
# installs client/python (pyproject.toml): the extension metaadapt._native
# over the repository's model code (built here with METAADAPT_MODEL_ONLY:
# no gRPC), and the Python code generated from proto/ (grpcio-tools, a
# pinned build requirement), installed into the package.
cmake_minimum_required(VERSION 3.25)
project(metaadapt_python LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(METAADAPT_ROOT ${CMAKE_CURRENT_SOURCE_DIR}/../.. CACHE PATH "The metaadapt repository")
# The extension is a shared object: the static libraries it takes in must be
# position independent.
set(CMAKE_POSITION_INDEPENDENT_CODE ON)
set(METAADAPT_MODEL_ONLY ON CACHE BOOL "" FORCE)
set(METAADAPT_BUILD_TESTS OFF CACHE BOOL "" FORCE)
add_subdirectory(${METAADAPT_ROOT} metaadapt EXCLUDE_FROM_ALL)

find_package(Python 3.10 REQUIRED COMPONENTS Interpreter Development.Module)
find_package(pybind11 CONFIG REQUIRED)

pybind11_add_module(_native MODULE src/native/module.cc)
target_link_libraries(_native PRIVATE metaadapt::agent metaadapt::base)
# The same instruction set as the model code it calls into (the root's
# METAADAPT_MARCH): Eigen's alignment and vector sizes are part of its ABI.
if(METAADAPT_MARCH)
  target_compile_options(_native PRIVATE -march=${METAADAPT_MARCH})
endif()
install(TARGETS _native LIBRARY DESTINATION metaadapt)

# metaadapt.v1: the API's messages and stubs, and their type stubs (.pyi).
# protoc maps proto/metaadapt/v1/x.proto to metaadapt/v1/x_pb2.py, which
# imports its siblings as metaadapt.v1.y_pb2: they land in this package.
set(protos demonstration training model auth world_model ops)
set(gen ${CMAKE_CURRENT_BINARY_DIR}/gen)
set(generated)
file(WRITE ${gen}/metaadapt/v1/__init__.py
     "\"\"\"metaadapt.v1: the API's messages and stubs, generated from proto/metaadapt/v1 at build time.\"\"\"\n")
set(proto_files)
foreach(p ${protos})
  list(APPEND proto_files ${METAADAPT_ROOT}/proto/metaadapt/v1/${p}.proto)
  list(APPEND generated ${gen}/metaadapt/v1/${p}_pb2.py ${gen}/metaadapt/v1/${p}_pb2.pyi
       ${gen}/metaadapt/v1/${p}_pb2_grpc.py)
endforeach()
# metaadapt.gym's task files: the C++ simulator's format (sim_config.proto).
list(APPEND generated ${gen}/sim/sim_config_pb2.py ${gen}/sim/sim_config_pb2.pyi)
add_custom_command(
  OUTPUT ${generated}
  COMMAND ${CMAKE_COMMAND} -E make_directory ${gen}/metaadapt/v1 ${gen}/sim
  COMMAND ${Python_EXECUTABLE} -m grpc_tools.protoc -I${METAADAPT_ROOT}/proto
          --python_out=${gen} --pyi_out=${gen} --grpc_python_out=${gen} ${proto_files}
  COMMAND ${Python_EXECUTABLE} -m grpc_tools.protoc -I${METAADAPT_ROOT}/client/sim
          --python_out=${gen}/sim --pyi_out=${gen}/sim ${METAADAPT_ROOT}/client/sim/sim_config.proto
  DEPENDS ${proto_files} ${METAADAPT_ROOT}/client/sim/sim_config.proto
  COMMENT "grpc_tools.protoc: metaadapt.v1 and sim_config")
add_custom_target(python_stubs ALL DEPENDS ${generated})
install(DIRECTORY ${gen}/metaadapt/v1 DESTINATION metaadapt)
install(FILES ${gen}/sim/sim_config_pb2.py ${gen}/sim/sim_config_pb2.pyi DESTINATION metaadapt/gym)
# The shipped task set, so that metaadapt-gym finds it outside the repository.
install(FILES ${METAADAPT_ROOT}/client/sim/tasks.textproto DESTINATION metaadapt/gym)
