// Status helpers shared by every library: propagation macros and context.
// Needs only Abseil; the conversion to and from grpc::Status is in
// grpc_status.h.
//
// Usage:
//   RETURN_IF_ERROR(store.Migrate());
//   ASSIGN_OR_RETURN(Task task, store.GetTask(name));
//   return Annotate(status, "episode 'e1'");
#ifndef METAADAPT_COMMON_STATUS_H_
#define METAADAPT_COMMON_STATUS_H_

#include <string>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"

namespace metaadapt {

// Prefixes the message with context, keeping the code: "episode 'e1': ...".
absl::Status Annotate(const absl::Status& status, absl::string_view context);

}  // namespace metaadapt

#define METAADAPT_STATUS_CONCAT_INNER_(a, b) a##b
#define METAADAPT_STATUS_CONCAT_(a, b) METAADAPT_STATUS_CONCAT_INNER_(a, b)

// Returns the status from the enclosing function if it is not OK.
#define RETURN_IF_ERROR(expr)                        \
  do {                                               \
    const ::absl::Status _metaadapt_status = (expr); \
    if (!_metaadapt_status.ok()) return _metaadapt_status; \
  } while (0)

// ASSIGN_OR_RETURN(lhs, expr): evaluates expr (a StatusOr); on error returns
// its status, otherwise moves the value into lhs (which may declare a type).
#define ASSIGN_OR_RETURN(lhs, expr) \
  METAADAPT_ASSIGN_OR_RETURN_IMPL_(METAADAPT_STATUS_CONCAT_(_statusor_, __LINE__), lhs, expr)
#define METAADAPT_ASSIGN_OR_RETURN_IMPL_(statusor, lhs, expr) \
  auto statusor = (expr);                                     \
  if (!statusor.ok()) return std::move(statusor).status();    \
  lhs = std::move(statusor).value()

#endif  // METAADAPT_COMMON_STATUS_H_
