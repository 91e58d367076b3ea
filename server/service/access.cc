#include "server/service/access.h"

#include <algorithm>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "google/protobuf/descriptor.h"
#include "metaadapt/v1/auth.pb.h"
#include "metaadapt/v1/demonstration.pb.h"
#include "metaadapt/v1/model.pb.h"
#include "metaadapt/v1/ops.pb.h"
#include "metaadapt/v1/world_model.pb.h"
#include "server/jobs/job_manager.h"
#include "server/storage/store.h"

namespace metaadapt::service {
namespace {

using google::protobuf::Message;

// A rule's task extractor from a function of the method's own request type.
template <class Request, RequestTasks (*F)(const Request&)>
RequestTasks Typed(const Message& request) {
  return F(static_cast<const Request&>(request));
}

void Add(RequestTasks& out, std::string field, const std::string& task) {
  if (!task.empty()) out.named.push_back({std::move(field), task});
}

RequestTasks CreateTaskTasks(const v1::CreateTaskRequest& r) {
  RequestTasks t;
  Add(t, "task.name", r.task().name());
  return t;
}
RequestTasks GetTaskTasks(const v1::GetTaskRequest& r) {
  RequestTasks t;
  Add(t, "name", r.name());
  return t;
}
RequestTasks ListEpisodesTasks(const v1::ListEpisodesRequest& r) {
  RequestTasks t;
  Add(t, "task", r.task());
  if (r.task().empty()) t.every_field = "task is empty (the episodes of every task)";
  return t;
}
RequestTasks AdaptTasks(const v1::AdaptRequest& r) {
  RequestTasks t;
  Add(t, "test_task", r.test_task());
  for (int i = 0; i < r.train_tasks_size(); ++i) Add(t, absl::StrCat("train_tasks[", i, "]"), r.train_tasks(i));
  if (r.train_tasks().empty()) t.every_field = "train_tasks is empty (the demonstrations of every TRAIN task)";
  return t;
}
RequestTasks ListJobsTasks(const v1::ListJobsRequest& r) {
  RequestTasks t;
  Add(t, "task", r.task());
  return t;
}
// An empty task is the global policy (theta*), which every task's robots
// start from: a bound token may fetch it.
RequestTasks GetPolicyTasks(const v1::GetPolicyRequest& r) {
  RequestTasks t;
  Add(t, "task", r.task());
  return t;
}
RequestTasks ListPoliciesTasks(const v1::ListPoliciesRequest& r) {
  RequestTasks t;
  Add(t, "task", r.task());
  if (r.all_tasks()) t.every_field = "all_tasks is set (the policies of every task)";
  return t;
}
RequestTasks WatchPolicyTasks(const v1::WatchPolicyRequest& r) {
  RequestTasks t;
  Add(t, "task", r.task());
  return t;
}
RequestTasks ImportanceWeightsTasks(const v1::GetImportanceWeightsRequest& r) {
  RequestTasks t;
  Add(t, "test_task", r.test_task());
  return t;
}

constexpr absl::string_view kGlobalPolicy = "publishes the global policy every task adapts from";
constexpr absl::string_view kGlobalWorldModel = "publishes the world model every task's states come from";
constexpr absl::string_view kTokens = "tokens reach every task: a bound admin could make an unbound token";

// The table. Tests check that it has exactly one rule per method of the
// services (access_test) and call every method under bound tokens of every
// role (integration/task_binding_test).
const AccessRule kRules[] = {
    // DemonstrationService
    {"/metaadapt.v1.DemonstrationService/CreateTask", v1::ROLE_OPERATOR, TaskScope::kRequest,
     Typed<v1::CreateTaskRequest, CreateTaskTasks>},
    {"/metaadapt.v1.DemonstrationService/GetTask", v1::ROLE_ROBOT, TaskScope::kRequest,
     Typed<v1::GetTaskRequest, GetTaskTasks>},
    {"/metaadapt.v1.DemonstrationService/ListTasks", v1::ROLE_ROBOT, TaskScope::kFiltered},
    {"/metaadapt.v1.DemonstrationService/Record", v1::ROLE_ROBOT, TaskScope::kRecord},
    {"/metaadapt.v1.DemonstrationService/ListEpisodes", v1::ROLE_ROBOT, TaskScope::kRequest,
     Typed<v1::ListEpisodesRequest, ListEpisodesTasks>},
    {"/metaadapt.v1.DemonstrationService/GetEpisode", v1::ROLE_ROBOT, TaskScope::kEpisode},
    {"/metaadapt.v1.DemonstrationService/ReadSteps", v1::ROLE_ROBOT, TaskScope::kEpisode},
    {"/metaadapt.v1.DemonstrationService/DeleteEpisode", v1::ROLE_OPERATOR, TaskScope::kEpisode},
    {"/metaadapt.v1.DemonstrationService/GetServerInfo", v1::ROLE_ROBOT, TaskScope::kNone, nullptr,
     "the server's limits and start time"},
    {"/metaadapt.v1.DemonstrationService/GetStats", v1::ROLE_OPERATOR, TaskScope::kEveryTask, nullptr,
     "counts every task's episodes and the server's totals"},
    // TrainingService
    {"/metaadapt.v1.TrainingService/TrainPolicy", v1::ROLE_OPERATOR, TaskScope::kEveryTask, nullptr,
     kGlobalPolicy},
    {"/metaadapt.v1.TrainingService/Adapt", v1::ROLE_OPERATOR, TaskScope::kRequest,
     Typed<v1::AdaptRequest, AdaptTasks>},
    {"/metaadapt.v1.TrainingService/GetJob", v1::ROLE_OPERATOR, TaskScope::kJob},
    {"/metaadapt.v1.TrainingService/ListJobs", v1::ROLE_OPERATOR, TaskScope::kFiltered,
     Typed<v1::ListJobsRequest, ListJobsTasks>},
    {"/metaadapt.v1.TrainingService/WatchJob", v1::ROLE_OPERATOR, TaskScope::kJob},
    {"/metaadapt.v1.TrainingService/CancelJob", v1::ROLE_OPERATOR, TaskScope::kJob},
    {"/metaadapt.v1.TrainingService/TrainWorldModel", v1::ROLE_OPERATOR, TaskScope::kEveryTask, nullptr,
     kGlobalWorldModel},
    // ModelService
    {"/metaadapt.v1.ModelService/GetPolicy", v1::ROLE_ROBOT, TaskScope::kRequest,
     Typed<v1::GetPolicyRequest, GetPolicyTasks>},
    {"/metaadapt.v1.ModelService/ListPolicies", v1::ROLE_ROBOT, TaskScope::kRequest,
     Typed<v1::ListPoliciesRequest, ListPoliciesTasks>},
    {"/metaadapt.v1.ModelService/WatchPolicy", v1::ROLE_ROBOT, TaskScope::kRequest,
     Typed<v1::WatchPolicyRequest, WatchPolicyTasks>},
    {"/metaadapt.v1.ModelService/GetImportanceWeights", v1::ROLE_OPERATOR, TaskScope::kRequest,
     Typed<v1::GetImportanceWeightsRequest, ImportanceWeightsTasks>},
    {"/metaadapt.v1.ModelService/GetWorldModel", v1::ROLE_ROBOT, TaskScope::kNone, nullptr,
     "every robot drives with the world model (its parameters, no demonstration)"},
    {"/metaadapt.v1.ModelService/ListWorldModels", v1::ROLE_ROBOT, TaskScope::kNone, nullptr,
     "the world models' headers"},
    {"/metaadapt.v1.ModelService/ReadStates", v1::ROLE_OPERATOR, TaskScope::kEpisode},
    // AuthService
    {"/metaadapt.v1.AuthService/CreateToken", v1::ROLE_ADMIN, TaskScope::kEveryTask, nullptr, kTokens},
    {"/metaadapt.v1.AuthService/ListTokens", v1::ROLE_ADMIN, TaskScope::kEveryTask, nullptr, kTokens},
    {"/metaadapt.v1.AuthService/RevokeToken", v1::ROLE_ADMIN, TaskScope::kEveryTask, nullptr, kTokens},
    // OpsService
    {"/metaadapt.v1.OpsService/GetMetrics", v1::ROLE_OPERATOR, TaskScope::kEveryTask, nullptr,
     "server-wide figures: every task's ingest and jobs"},
    {"/metaadapt.v1.OpsService/Backup", v1::ROLE_ADMIN, TaskScope::kEveryTask, nullptr,
     "a copy of the whole database"},
};

// The request's string field `name` (kEpisode: episode_id, kJob: job_id);
// empty if it has none.
std::string StringField(const Message& request, const char* name) {
  const google::protobuf::FieldDescriptor* field = request.GetDescriptor()->FindFieldByName(name);
  if (field == nullptr || field->type() != google::protobuf::FieldDescriptor::TYPE_STRING) return {};
  return request.GetReflection()->GetString(request, field);
}

std::string BoundTo(const security::Caller& caller) {
  return absl::StrCat("token '", caller.token_id, "' is bound to task", caller.tasks.size() == 1 ? " '" : "s '",
                      absl::StrJoin(caller.tasks, "', '"), "'");
}

}  // namespace

absl::Span<const AccessRule> AccessRules() { return kRules; }

const AccessRule* FindAccessRule(absl::string_view method) {
  for (const AccessRule& rule : kRules) {
    if (rule.method == method) return &rule;
  }
  return nullptr;
}

absl::string_view ShortName(absl::string_view method) {
  const size_t slash = method.rfind('/');
  return slash == absl::string_view::npos ? method : method.substr(slash + 1);
}

std::optional<std::vector<std::string>> JobTasks(const v1::Job& job) {
  if (job.kind() != v1::JOB_KIND_ADAPT) return std::nullopt;
  const v1::AdaptRequest& r = job.adapt_request();
  if (r.train_tasks().empty()) return std::nullopt;
  std::vector<std::string> tasks = {r.test_task()};
  tasks.insert(tasks.end(), r.train_tasks().begin(), r.train_tasks().end());
  return tasks;
}

bool Access::Reaches(const security::Caller& caller, absl::string_view task) {
  return caller.tasks.empty() || std::find(caller.tasks.begin(), caller.tasks.end(), task) != caller.tasks.end();
}

bool Access::ReachesJob(const security::Caller& caller, const v1::Job& job) {
  if (caller.tasks.empty()) return true;
  std::optional<std::vector<std::string>> tasks = JobTasks(job);
  return tasks.has_value() &&
         std::all_of(tasks->begin(), tasks->end(), [&](const std::string& t) { return Reaches(caller, t); });
}

namespace {

void KeepReached(const security::Caller& caller, google::protobuf::RepeatedPtrField<std::string>* tasks) {
  tasks->erase(std::remove_if(tasks->begin(), tasks->end(),
                              [&](const std::string& t) { return !Access::Reaches(caller, t); }),
               tasks->end());
}

}  // namespace

void Access::Redact(const security::Caller& caller, v1::Policy* policy) {
  if (!caller.tasks.empty()) KeepReached(caller, policy->mutable_provenance()->mutable_train_tasks());
}

void Access::Redact(const security::Caller& caller, v1::WorldModel* model) {
  if (!caller.tasks.empty()) KeepReached(caller, model->mutable_provenance()->mutable_tasks());
}

absl::StatusOr<security::Caller> Access::Authenticate(const grpc::CallbackServerContext* context,
                                                      const AccessRule& rule, absl::string_view what) const {
  if (tokens_ == nullptr) return security::Caller{"", v1::ROLE_ADMIN, {}};
  absl::string_view authorization;
  const auto& metadata = context->client_metadata();
  if (auto it = metadata.find("authorization"); it != metadata.end()) {
    authorization = absl::string_view(it->second.data(), it->second.size());
  }
  absl::StatusOr<security::Caller> caller = tokens_->Authenticate(authorization);
  if (!caller.ok()) return caller.status();
  if (absl::Status s = security::RequireRole(*caller, rule.role, what); !s.ok()) return s;
  return caller;
}

absl::Status Access::CheckTasks(const security::Caller& caller, const AccessRule& rule, absl::string_view what,
                                const Message& request) const {
  switch (rule.scope) {
    case TaskScope::kNone:
    case TaskScope::kRecord:
      return absl::OkStatus();
    case TaskScope::kEveryTask:
      return absl::PermissionDeniedError(
          absl::StrCat(what, " reaches every task (it ", rule.why, "); ", BoundTo(caller), ": it needs an unbound token"));
    case TaskScope::kRequest:
    case TaskScope::kFiltered: {
      if (rule.tasks == nullptr) return absl::OkStatus();
      const RequestTasks tasks = rule.tasks(request);
      for (const RequestTasks::Named& named : tasks.named) {
        if (!Reaches(caller, named.task)) {
          return absl::PermissionDeniedError(absl::StrCat(what, ": ", named.field, ": token '", caller.token_id,
                                                          "' is not bound to task '", named.task, "'"));
        }
      }
      if (rule.scope == TaskScope::kRequest && !tasks.every_field.empty()) {
        return absl::PermissionDeniedError(
            absl::StrCat(what, ": ", tasks.every_field, ", and ", BoundTo(caller), ": name them"));
      }
      return absl::OkStatus();
    }
    case TaskScope::kEpisode: {
      // Missing and foreign episodes get the same answer.
      const std::string id = StringField(request, "episode_id");
      absl::StatusOr<v1::Episode> episode = store_->GetEpisode(id);
      if (episode.ok() && Reaches(caller, episode->task())) return absl::OkStatus();
      if (!episode.ok() && !absl::IsNotFound(episode.status())) return episode.status();
      return absl::PermissionDeniedError(absl::StrCat(what, ": episode_id: ", BoundTo(caller), "; episode '", id,
                                                      "' is not one of theirs (or does not exist)"));
    }
    case TaskScope::kJob: {
      const std::string id = StringField(request, "job_id");
      absl::StatusOr<v1::Job> job = jobs_->Get(id);
      if (job.ok() && ReachesJob(caller, *job)) return absl::OkStatus();
      if (!job.ok() && !absl::IsNotFound(job.status())) return job.status();
      return absl::PermissionDeniedError(absl::StrCat(what, ": job_id: ", BoundTo(caller), "; job '", id,
                                                      "' does not reach those tasks alone (or does not exist)"));
    }
  }
  return absl::InternalError(absl::StrCat(what, ": unknown task scope"));
}

absl::StatusOr<security::Caller> Access::Check(const grpc::CallbackServerContext* context, absl::string_view method,
                                               const Message& request) const {
  const AccessRule* rule = FindAccessRule(method);
  const absl::string_view what = ShortName(method);
  if (rule == nullptr) return absl::InternalError(absl::StrCat(method, ": no access rule"));
  absl::StatusOr<security::Caller> caller = Authenticate(context, *rule, what);
  if (!caller.ok() || caller->tasks.empty()) return caller;
  if (absl::Status s = CheckTasks(*caller, *rule, what, request); !s.ok()) return s;
  return caller;
}

absl::StatusOr<security::Caller> Access::CheckStream(const grpc::CallbackServerContext* context,
                                                     absl::string_view method) const {
  const AccessRule* rule = FindAccessRule(method);
  if (rule == nullptr || rule->scope != TaskScope::kRecord) {
    return absl::InternalError(absl::StrCat(method, ": no stream access rule"));
  }
  return Authenticate(context, *rule, ShortName(method));
}

absl::Status Access::StillValid(const security::Caller& caller) const {
  return tokens_ == nullptr ? absl::OkStatus() : tokens_->StillValid(caller);
}

}  // namespace metaadapt::service
