// Who may call what, declared once: every RPC's access rule (the role it
// needs and how the tasks it reaches are found) in one table, checked in one
// place (Access::Check), before a handler reads or stores anything.
//
// Roles come first: a call needs at least its rule's role (auth.proto).
// Then task binding: a token bound to tasks reaches those tasks and no
// other, for every role. How a call's tasks are found is its TaskScope:
//
//   scope        the tasks                          a bound token is refused when
//   kNone        none (world models, server info)   never
//   kRequest     named by request fields            a named task is not bound, or an
//                                                   empty field means "every task"
//   kFiltered    named by request fields (optional) a named task is not bound; the
//                                                   reply lists only bound tasks' entries
//   kEpisode     the task of request.episode_id     that task is not bound
//   kJob         the tasks of request.job_id's job  one is not bound, or the job reaches
//                                                   every task
//   kEveryTask   every task, or the server whole    always
//   kRecord      each EpisodeStart's task           per message (RecordReactor)
//
// Refusals are PERMISSION_DENIED naming the method, the field and the task.
// A refusal does not tell a bound token whether a name exists: task names
// are checked before any lookup, and an episode or job that does not exist
// is refused exactly like one of another task. Replies do not name other
// tasks either (Redact). One thing a bound client can learn: episode ids
// are one namespace across tasks, so a Record start that reuses an id
// another task holds is ALREADY_EXISTS (without naming that task).
//
// Thread safety: Access is immutable after construction; Check may run on
// any number of threads.
#ifndef METAADAPT_SERVER_SERVICE_ACCESS_H_
#define METAADAPT_SERVER_SERVICE_ACCESS_H_

#include <optional>
#include <string>
#include <vector>

#include <google/protobuf/message.h>
#include <grpcpp/server_context.h>

#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "absl/types/span.h"
#include "metaadapt/v1/model.pb.h"
#include "metaadapt/v1/training.pb.h"
#include "metaadapt/v1/world_model.pb.h"
#include "server/security/tokens.h"

namespace metaadapt::jobs {
class JobManager;
}
namespace metaadapt::storage {
class Store;
}

namespace metaadapt::service {

enum class TaskScope { kNone, kRequest, kFiltered, kEpisode, kJob, kEveryTask, kRecord };

// The tasks a request names. `every_field` is set when the request reaches
// every task because that field is empty ("train_tasks": every TRAIN task).
struct RequestTasks {
  struct Named {
    std::string field;  // "test_task", "train_tasks[2]"
    std::string task;
  };
  std::vector<Named> named;
  std::string every_field;
};

struct AccessRule {
  absl::string_view method;  // the full method name, "/metaadapt.v1.TrainingService/Adapt"
  v1::Role role;
  TaskScope scope;
  // kRequest and kFiltered: the tasks `request` (of the method's request
  // type) names; null for kFiltered rules whose request names none.
  RequestTasks (*tasks)(const google::protobuf::Message& request) = nullptr;
  // Why the scope is what it is, for kNone and kEveryTask (the table is the
  // documentation).
  absl::string_view why = {};
};

// Every RPC's rule (tests: one per method of the five metaadapt services).
absl::Span<const AccessRule> AccessRules();
const AccessRule* FindAccessRule(absl::string_view method);

// The tasks a job reaches: what it reads and what it publishes for.
// std::nullopt: every task (a global policy or world model, or an Adapt over
// every TRAIN task).
std::optional<std::vector<std::string>> JobTasks(const v1::Job& job);

class Access {
 public:
  // None owned. tokens null: no authorization (an anonymous admin). store
  // and jobs find the tasks of episodes and jobs.
  Access(const security::TokenRegistry* tokens, storage::Store* store, jobs::JobManager* jobs)
      : tokens_(tokens), store_(store), jobs_(jobs) {}

  // The caller, if it may call `method` with `request`: UNAUTHENTICATED for
  // a missing or invalid token, PERMISSION_DENIED for a role or a task it
  // lacks, INTERNAL for a method without a rule (a server bug: fail closed).
  absl::StatusOr<security::Caller> Check(const grpc::CallbackServerContext* context, absl::string_view method,
                                         const google::protobuf::Message& request) const;
  // The same without a request: for streams whose requests come later
  // (Record, kRecord).
  absl::StatusOr<security::Caller> CheckStream(const grpc::CallbackServerContext* context,
                                               absl::string_view method) const;

  // UNAUTHENTICATED once the caller's token has been revoked.
  absl::Status StillValid(const security::Caller& caller) const;

  // Whether the caller reaches `task` / every one of `tasks` (kFiltered
  // replies, Record's starts, the weights of a test task).
  static bool Reaches(const security::Caller& caller, absl::string_view task);
  static bool ReachesJob(const security::Caller& caller, const v1::Job& job);

  // What the shared models (the global policy, the world models, a policy
  // adapted over training tasks) say to a caller bound to tasks: their
  // provenance names only tasks it is bound to (its counts still cover
  // all). Unbound callers get them whole.
  static void Redact(const security::Caller& caller, v1::Policy* policy);
  static void Redact(const security::Caller& caller, v1::WorldModel* model);

 private:
  absl::StatusOr<security::Caller> Authenticate(const grpc::CallbackServerContext* context,
                                                const AccessRule& rule, absl::string_view what) const;
  absl::Status CheckTasks(const security::Caller& caller, const AccessRule& rule, absl::string_view what,
                          const google::protobuf::Message& request) const;

  const security::TokenRegistry* const tokens_;
  storage::Store* const store_;
  jobs::JobManager* const jobs_;
};

// "Adapt" from "/metaadapt.v1.TrainingService/Adapt": the name refusals use.
absl::string_view ShortName(absl::string_view method);

}  // namespace metaadapt::service

#endif  // METAADAPT_SERVER_SERVICE_ACCESS_H_
