# The API as C++: metaadapt.v1 messages and services, the generated code of
# grpc.health.v1 and of reflection, and the descriptor set reflection serves.

set(METAADAPT_PROTOS
  metaadapt/v1/demonstration.proto
  metaadapt/v1/training.proto
  metaadapt/v1/model.proto
  metaadapt/v1/auth.proto
  metaadapt/v1/world_model.proto
  metaadapt/v1/ops.proto
)

# The messages alone (libprotobuf): what the model code and the Python
# extension link, without gRPC.
add_library(metaadapt_proto_messages STATIC ${METAADAPT_PROTOS})
add_library(metaadapt::proto_messages ALIAS metaadapt_proto_messages)
target_link_libraries(metaadapt_proto_messages PUBLIC protobuf::libprotobuf)
target_include_directories(metaadapt_proto_messages PUBLIC ${CMAKE_CURRENT_BINARY_DIR})
protobuf_generate(TARGET metaadapt_proto_messages LANGUAGE cpp
  IMPORT_DIRS ${CMAKE_CURRENT_SOURCE_DIR}
  PROTOC_OUT_DIR ${CMAKE_CURRENT_BINARY_DIR})
if(METAADAPT_MODEL_ONLY)
  return()
endif()

# The services' stubs on top of them.
add_library(metaadapt_proto STATIC)
add_library(metaadapt::proto ALIAS metaadapt_proto)
target_link_libraries(metaadapt_proto PUBLIC metaadapt::proto_messages gRPC::grpc++)
protobuf_generate(TARGET metaadapt_proto LANGUAGE grpc
  PROTOS ${METAADAPT_PROTOS}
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
# Reflection: the server's own service (server/service/reflection_service.h)
# and the tests' client, as grpcurl uses. Nothing links grpc++_reflection,
# which carries its own copy of these messages.
metaadapt_grpc_proto(metaadapt_reflection_proto grpc/reflection/v1alpha/reflection.proto)
add_library(metaadapt::reflection_proto ALIAS metaadapt_reflection_proto)

# The descriptors reflection serves: every file the server's services use,
# with json_name set and the comments (source info) kept, so that grpcurl
# prints lowerCamelCase JSON and `grpcurl describe` shows each RPC's and
# field's comment. The generated code's own descriptors carry neither.
metaadapt_grpc_proto(metaadapt_reflection_v1_proto grpc/reflection/v1/reflection.proto)
add_library(metaadapt::reflection_v1_proto ALIAS metaadapt_reflection_v1_proto)
set(METAADAPT_DESCRIPTOR_SET ${CMAKE_CURRENT_BINARY_DIR}/metaadapt_descriptor_set.pb)
set(METAADAPT_DESCRIPTOR_CC ${CMAKE_CURRENT_BINARY_DIR}/metaadapt_descriptor_set.cc)
set(reflected_protos)
foreach(p ${METAADAPT_PROTOS})
  list(APPEND reflected_protos ${CMAKE_CURRENT_SOURCE_DIR}/${p})
endforeach()
foreach(p grpc/health/v1/health.proto grpc/reflection/v1/reflection.proto grpc/reflection/v1alpha/reflection.proto)
  list(APPEND reflected_protos ${GRPC_PROTO_DIR}/${p})
endforeach()
add_custom_command(
  OUTPUT ${METAADAPT_DESCRIPTOR_SET}
  COMMAND protobuf::protoc --include_imports --include_source_info --descriptor_set_out=${METAADAPT_DESCRIPTOR_SET}
          -I${CMAKE_CURRENT_SOURCE_DIR} -I${GRPC_PROTO_DIR} ${reflected_protos}
  DEPENDS ${reflected_protos} protobuf::protoc
  COMMENT "protoc --descriptor_set_out (reflection)")
add_custom_command(
  OUTPUT ${METAADAPT_DESCRIPTOR_CC}
  COMMAND ${CMAKE_COMMAND} -DIN=${METAADAPT_DESCRIPTOR_SET} -DOUT=${METAADAPT_DESCRIPTOR_CC}
          -P ${CMAKE_CURRENT_SOURCE_DIR}/embed_descriptor_set.cmake
  DEPENDS ${METAADAPT_DESCRIPTOR_SET} ${CMAKE_CURRENT_SOURCE_DIR}/embed_descriptor_set.cmake
  COMMENT "embedding the descriptor set")
add_library(metaadapt_descriptor_set STATIC ${METAADAPT_DESCRIPTOR_CC})
add_library(metaadapt::descriptor_set ALIAS metaadapt_descriptor_set)
target_include_directories(metaadapt_descriptor_set PUBLIC ${CMAKE_CURRENT_SOURCE_DIR})
