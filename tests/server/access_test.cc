// The access table (server/service/access.h) against the API: exactly one
// rule per method of the five metaadapt services, each rule complete for
// its scope, and the tasks a request or a job reaches as the table says.
// The rules' effect on real calls is tests/integration/task_binding_test.cc.
#include "server/service/access.h"

#include <set>
#include <string>
#include <utility>
#include <vector>

#include <google/protobuf/descriptor.h>
#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include "absl/strings/str_cat.h"
#include "metaadapt/v1/auth.pb.h"
#include "metaadapt/v1/demonstration.pb.h"
#include "metaadapt/v1/model.pb.h"
#include "metaadapt/v1/ops.pb.h"
#include "metaadapt/v1/training.pb.h"

namespace metaadapt::service {
namespace {

using ::testing::ElementsAre;
using ::testing::IsEmpty;

TEST(AccessTest, EveryMethodHasExactlyOneRuleAndEveryRuleAMethod) {
  std::set<std::string> methods;
  // Each service from its own file, through a message of that file (which
  // also links the file's descriptor into this binary).
  for (const auto& [name, file] : std::vector<std::pair<const char*, const google::protobuf::FileDescriptor*>>{
           {"DemonstrationService", v1::GetTaskRequest::descriptor()->file()},
           {"TrainingService", v1::AdaptRequest::descriptor()->file()},
           {"ModelService", v1::GetPolicyRequest::descriptor()->file()},
           {"AuthService", v1::CreateTokenRequest::descriptor()->file()},
           {"OpsService", v1::GetMetricsRequest::descriptor()->file()}}) {
    const google::protobuf::ServiceDescriptor* service = file->FindServiceByName(name);
    ASSERT_NE(service, nullptr) << name;
    for (int m = 0; m < service->method_count(); ++m) {
      methods.insert(absl::StrCat("/", service->full_name(), "/", service->method(m)->name()));
    }
  }
  std::set<std::string> ruled;
  for (const AccessRule& rule : AccessRules()) {
    EXPECT_TRUE(ruled.insert(std::string(rule.method)).second) << rule.method << " has two rules";
    EXPECT_TRUE(methods.count(std::string(rule.method))) << rule.method << " is no method of the API";
    EXPECT_EQ(FindAccessRule(rule.method), &rule);
    EXPECT_NE(rule.role, v1::ROLE_UNSPECIFIED) << rule.method;
    if (rule.scope == TaskScope::kRequest) {
      EXPECT_NE(rule.tasks, nullptr) << rule.method << " names no field";
    }
    if (rule.scope == TaskScope::kNone || rule.scope == TaskScope::kEveryTask) {
      EXPECT_FALSE(rule.why.empty()) << rule.method << " says not why";
    }
  }
  EXPECT_EQ(ruled, methods);
  EXPECT_EQ(FindAccessRule("/metaadapt.v1.TrainingService/Nope"), nullptr);
}

TEST(AccessTest, AnAdaptReachesItsTestAndTrainingTasksAndAnEmptyListMeansEveryTask) {
  const AccessRule* rule = FindAccessRule("/metaadapt.v1.TrainingService/Adapt");
  ASSERT_NE(rule, nullptr);
  v1::AdaptRequest request;
  request.set_test_task("night");
  RequestTasks tasks = rule->tasks(request);
  ASSERT_EQ(tasks.named.size(), 1u);
  EXPECT_EQ(tasks.named[0].field, "test_task");
  EXPECT_THAT(tasks.every_field, ::testing::HasSubstr("train_tasks is empty"));
  request.add_train_tasks("classic");
  request.add_train_tasks("desert");
  tasks = rule->tasks(request);
  ASSERT_EQ(tasks.named.size(), 3u);
  EXPECT_EQ(tasks.named[2].field, "train_tasks[1]");
  EXPECT_EQ(tasks.named[2].task, "desert");
  EXPECT_THAT(tasks.every_field, IsEmpty());
}

TEST(AccessTest, TheGlobalPolicyNamesNoTaskAndAllTasksMeansEvery) {
  EXPECT_THAT(FindAccessRule("/metaadapt.v1.ModelService/GetPolicy")->tasks(v1::GetPolicyRequest()).named, IsEmpty());
  v1::ListPoliciesRequest all;
  all.set_all_tasks(true);
  EXPECT_THAT(FindAccessRule("/metaadapt.v1.ModelService/ListPolicies")->tasks(all).every_field,
              ::testing::HasSubstr("all_tasks"));
}

TEST(AccessTest, OnlyAnAdaptOverNamedTasksReachesFewerThanEveryTask) {
  v1::Job job;
  job.set_kind(v1::JOB_KIND_TRAIN_POLICY);
  EXPECT_FALSE(JobTasks(job).has_value());
  job.set_kind(v1::JOB_KIND_ADAPT);
  job.mutable_adapt_request()->set_test_task("night");
  EXPECT_FALSE(JobTasks(job).has_value());  // over every TRAIN task
  job.mutable_adapt_request()->add_train_tasks("classic");
  ASSERT_TRUE(JobTasks(job).has_value());
  EXPECT_THAT(*JobTasks(job), ElementsAre("night", "classic"));

  security::Caller bound{"t", v1::ROLE_OPERATOR, {"night"}};
  EXPECT_FALSE(Access::ReachesJob(bound, job));
  bound.tasks.push_back("classic");
  EXPECT_TRUE(Access::ReachesJob(bound, job));
  EXPECT_TRUE(Access::ReachesJob(security::Caller{"", v1::ROLE_ADMIN, {}}, v1::Job()));
  EXPECT_TRUE(Access::Reaches(bound, "classic"));
  EXPECT_FALSE(Access::Reaches(bound, "snow"));
}

}  // namespace
}  // namespace metaadapt::service
