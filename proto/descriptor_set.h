// The FileDescriptorSet of every file the server's services use (the
// metaadapt.v1 protos, health, reflection v1 and v1alpha, and their
// imports), as protoc wrote it with --include_source_info: json_name set
// on every field and the comments kept. Server reflection serves it.
#ifndef METAADAPT_PROTO_DESCRIPTOR_SET_H_
#define METAADAPT_PROTO_DESCRIPTOR_SET_H_

#include <cstddef>

namespace metaadapt::proto {

extern const unsigned char kDescriptorSet[];
extern const size_t kDescriptorSetSize;

}  // namespace metaadapt::proto

#endif  // METAADAPT_PROTO_DESCRIPTOR_SET_H_
