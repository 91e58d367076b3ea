# The API as C++: metaadapt.v1 messages and services, plus the generated code
# of grpc.health.v1 so that server reflection can describe the health service
# (libgrpc++ serves health without registering its descriptors).

set(METAADAPT_PROTOS
  metaadapt/v1/demonstration.proto
  metaadapt/v1/training.proto
  metaadapt/v1/model.proto
  metaadapt/v1/auth.proto
  metaadapt/v1/world_model.proto
)

add_library(metaadapt_proto STATIC ${METAADAPT_PROTOS})
add_library(metaadapt::proto ALIAS metaadapt_proto)
target_link_libraries(metaadapt_proto PUBLIC protobuf::libprotobuf gRPC::grpc++)
target_include_directories(metaadapt_proto PUBLIC ${CMAKE_CURRENT_BINARY_DIR})

protobuf_generate(TARGET metaadapt_proto LANGUAGE cpp
  IMPORT_DIRS ${CMAKE_CURRENT_SOURCE_DIR}
  PROTOC_OUT_DIR ${CMAKE_CURRENT_BINARY_DIR})
protobuf_generate(TARGET metaadapt_proto LANGUAGE grpc
  GENERATE_EXTENSIONS .grpc.pb.h .grpc.pb.cc
  PLUGIN "protoc-gen-grpc=$<TARGET_FILE:gRPC::grpc_cpp_plugin>"
  IMPORT_DIRS ${CMAKE_CURRENT_SOURCE_DIR}
  PROTOC_OUT_DIR ${CMAKE_CURRENT_BINARY_DIR})

# Protos that Debian's grpc-proto package ships (health, reflection). They
# live outside the source tree, where protobuf_generate() would misplace the
# output, so protoc runs directly.
set(GRPC_PROTO_DIR /usr/share/grpc-proto CACHE PATH "Root of the grpc-proto package's .proto files")
function(metaadapt_grpc_proto target rel_path)
  get_filename_component(dir ${rel_path} DIRECTORY)
  get_filename_component(name ${rel_path} NAME_WE)
  set(out ${CMAKE_CURRENT_BINARY_DIR}/${dir}/${name})
  add_custom_command(
    OUTPUT ${out}.pb.cc ${out}.pb.h ${out}.grpc.pb.cc ${out}.grpc.pb.h
    COMMAND protobuf::protoc --cpp_out=${CMAKE_CURRENT_BINARY_DIR} --grpc_out=${CMAKE_CURRENT_BINARY_DIR}
            --plugin=protoc-gen-grpc=$<TARGET_FILE:gRPC::grpc_cpp_plugin>
            -I${GRPC_PROTO_DIR} ${GRPC_PROTO_DIR}/${rel_path}
    DEPENDS ${GRPC_PROTO_DIR}/${rel_path} protobuf::protoc gRPC::grpc_cpp_plugin
    COMMENT "protoc ${rel_path}")
  add_library(${target} STATIC ${out}.pb.cc ${out}.grpc.pb.cc)
  target_link_libraries(${target} PUBLIC protobuf::libprotobuf gRPC::grpc++)
  target_include_directories(${target} PUBLIC ${CMAKE_CURRENT_BINARY_DIR})
endfunction()

# Server: so that reflection can describe grpc.health.v1.Health.
metaadapt_grpc_proto(metaadapt_health_proto grpc/health/v1/health.proto)
add_library(metaadapt::health_proto ALIAS metaadapt_health_proto)
# Tests only: a reflection client, as grpcurl uses (not linked with
# grpc++_reflection, which carries its own copy).
metaadapt_grpc_proto(metaadapt_reflection_proto grpc/reflection/v1alpha/reflection.proto)
add_library(metaadapt::reflection_proto ALIAS metaadapt_reflection_proto)
