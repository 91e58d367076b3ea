// Tokens bound to a task, against a real server that requires tokens:
// every RPC of the five metaadapt services is called under a token bound to
// task `alpha` of each role (robot, operator, admin), aimed at task `beta`
// (its task, episode, job and weights) and at names that do not exist. Each
// is PERMISSION_DENIED, the same answer for a name that exists and one that
// does not (a bound client cannot probe which exist), and nothing of `beta`
// changes. The calls a bound token may make (world models, server info,
// the global policy, lists filtered to its tasks) are checked to show only
// what is its own, and a token bound to alpha still does its own work.
#include <filesystem>
#include <map>
#include <set>

#include <google/protobuf/descriptor.h>
#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <grpcpp/grpcpp.h>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_replace.h"
#include "absl/strings/strip.h"
#include "client/lib/channel.h"
#include "client/lib/synthetic.h"
#include "metaadapt/v1/auth.grpc.pb.h"
#include "metaadapt/v1/demonstration.grpc.pb.h"
#include "metaadapt/v1/model.grpc.pb.h"
#include "metaadapt/v1/ops.grpc.pb.h"
#include "metaadapt/v1/training.grpc.pb.h"
#include "tests/integration/integration_util.h"
#include "tests/integration/test_certs.h"
#include "tests/testing/server_process.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::testing {
namespace {

using ::testing::HasSubstr;
using Channel = std::shared_ptr<grpc::Channel>;

template <class Stub, class Request, class Response>
grpc::Status Unary(std::unique_ptr<Stub> stub,
                   grpc::Status (Stub::*call)(grpc::ClientContext*, const Request&, Response*),
                   const Request& request, Response* response) {
  grpc::ClientContext context;
  context.set_deadline(In(30));
  return ((*stub).*call)(&context, request, response);
}

// Reads a server stream to its end (or `max` messages) and returns its status.
template <class Reader, class Message>
grpc::Status Drain(Reader reader, Message* last, int max = 1 << 20) {
  for (int i = 0; i < max && reader->Read(last); ++i) {
  }
  return reader->Finish();
}

// One call of a method, aimed at `value` (a task name, episode id or job id
// of another task, or one that does not exist).
struct Case {
  std::string method;   // "TrainingService/Adapt"
  std::string foreign;  // what of beta's the call names
  std::string missing;  // the same kind of name, not stored
  std::function<grpc::Status(const Channel&, const std::string&)> call;
};

class TaskBindingTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = MakeTempDir("metaadapt-binding");
    certs_ = std::make_unique<TestCerts>(dir_);
    ASSERT_TRUE(certs_->MakeCa("ca"));
    ASSERT_TRUE(certs_->MakeLeaf("server", "ca", true));
    admin_ = std::string(absl::StripAsciiWhitespace(CommandOutput(absl::StrCat(
        METAADAPT_SERVER_BINARY, " token create --role=admin --name=root --db=", dir_, "/db.sqlite 2>/dev/null"))));
    ASSERT_TRUE(absl::StartsWith(admin_, "mta_")) << admin_;
    server_ = std::make_unique<ServerProcess>(
        METAADAPT_SERVER_BINARY, dir_ + "/db.sqlite",
        std::vector<std::string>{"--tls_cert=" + certs_->Path("server.pem"), "--tls_key=" + certs_->Path("server.key")});
    server_->set_credentials(certs_->Trusting("ca"));
    ASSERT_OK(server_->Start());
    auto demos = v1::DemonstrationService::NewStub(ChannelFor(admin_));
    ASSERT_TRUE(CreateTask(*demos, "alpha", v1::SPLIT_TEST).ok());
    ASSERT_TRUE(CreateTask(*demos, "beta", v1::SPLIT_TEST).ok());
    ASSERT_TRUE(CreateTask(*demos, "gamma", v1::SPLIT_TRAIN).ok());
    RecordEpisode(admin_, "alpha-1", "alpha", 40);
    RecordEpisode(admin_, "beta-1", "beta", 40);
    RecordEpisode(admin_, "gamma-1", "gamma", 200);
    // beta's jobs: theta* (a global job) and an Adapt of beta over gamma,
    // which leaves importance weights for beta.
    v1::TrainPolicyRequest train;
    train.mutable_parameters()->set_steps(50);
    v1::JobProgress progress;
    grpc::ClientContext train_context;
    train_context.set_deadline(In(120));
    ASSERT_OK(Drain(v1::TrainingService::NewStub(ChannelFor(admin_))->TrainPolicy(&train_context, train), &progress));
    train_job_ = progress.job_id();
    grpc::ClientContext adapt_context;
    adapt_context.set_deadline(In(120));
    ASSERT_OK(Drain(v1::TrainingService::NewStub(ChannelFor(admin_))->Adapt(&adapt_context, BetaAdapt()), &progress));
    adapt_job_ = progress.job_id();
    ASSERT_FALSE(train_job_.empty());
    ASSERT_FALSE(adapt_job_.empty());
    for (v1::Role role : {v1::ROLE_ROBOT, v1::ROLE_OPERATOR, v1::ROLE_ADMIN}) {
      bound_[role] = CreateToken(absl::StrCat("bound-", v1::Role_Name(role)), role, {"alpha"});
    }
  }
  void TearDown() override {
    server_.reset();
    std::filesystem::remove_all(dir_);
  }

  Channel ChannelFor(const std::string& token) {
    client::ChannelOptions options;
    options.credentials = certs_->Trusting("ca");
    options.token = token;
    grpc::ChannelArguments args;
    args.SetInt(GRPC_ARG_USE_LOCAL_SUBCHANNEL_POOL, 1);
    return client::MakeChannel(server_->address(), options, args);
  }

  static v1::AdaptRequest BetaAdapt() {
    v1::AdaptRequest request;
    request.set_test_task("beta");
    request.add_train_tasks("gamma");
    request.set_method(v1::ADAPT_METHOD_WEIGHTED);
    request.mutable_parameters()->set_iterations(5);
    return request;
  }

  void RecordEpisode(const std::string& token, const std::string& id, const std::string& task, int steps) {
    std::vector<v1::RecordRequest> requests = {StartRequest(id, task)};
    for (int i = 0; i < steps; ++i) requests.push_back(AsRequest(FeatureStep(id, i)));
    requests.push_back(EndRequest(id, steps));
    auto stub = v1::DemonstrationService::NewStub(ChannelFor(token));
    StreamResult result = RunStream(*stub, requests);
    ASSERT_TRUE(result.status.ok()) << result.status.error_message();
  }

  std::string CreateToken(const std::string& name, v1::Role role, const std::vector<std::string>& tasks) {
    v1::CreateTokenRequest request;
    request.set_name(name);
    request.set_role(role);
    for (const std::string& t : tasks) request.add_tasks(t);
    v1::CreateTokenResponse response;
    EXPECT_OK(Unary(v1::AuthService::NewStub(ChannelFor(admin_)), &v1::AuthService::Stub::CreateToken, request,
                    &response));
    return response.bearer();
  }

  // What must not change: beta's episode, its steps, its jobs, its policy.
  std::string BetaSnapshot() {
    v1::GetEpisodeRequest get;
    get.set_episode_id("beta-1");
    v1::GetEpisodeResponse episode;
    EXPECT_OK(Unary(v1::DemonstrationService::NewStub(ChannelFor(admin_)), &v1::DemonstrationService::Stub::GetEpisode,
                    get, &episode));
    v1::ListJobsResponse jobs;
    EXPECT_OK(Unary(v1::TrainingService::NewStub(ChannelFor(admin_)), &v1::TrainingService::Stub::ListJobs,
                    v1::ListJobsRequest(), &jobs));
    v1::ListTasksResponse tasks;
    EXPECT_OK(Unary(v1::DemonstrationService::NewStub(ChannelFor(admin_)), &v1::DemonstrationService::Stub::ListTasks,
                    v1::ListTasksRequest(), &tasks));
    v1::ListPoliciesRequest all;
    all.set_all_tasks(true);
    v1::ListPoliciesResponse policies;
    EXPECT_OK(Unary(v1::ModelService::NewStub(ChannelFor(admin_)), &v1::ModelService::Stub::ListPolicies, all,
                    &policies));
    v1::ListTokensResponse tokens;
    EXPECT_OK(Unary(v1::AuthService::NewStub(ChannelFor(admin_)), &v1::AuthService::Stub::ListTokens,
                    v1::ListTokensRequest(), &tokens));
    return absl::StrCat(episode.SerializeAsString(), "|", jobs.jobs_size(), "|", tasks.SerializeAsString(), "|",
                        policies.policies_size(), "|", tokens.tokens_size());
  }

  std::vector<Case> Cases() const;

  std::string dir_;
  std::unique_ptr<TestCerts> certs_;
  std::unique_ptr<ServerProcess> server_;
  std::string admin_, train_job_, adapt_job_;
  std::map<v1::Role, std::string> bound_;
};

std::vector<Case> TaskBindingTest::Cases() const {
  using DS = v1::DemonstrationService;
  using TS = v1::TrainingService;
  using MS = v1::ModelService;
  auto demos = [](const Channel& c) { return DS::NewStub(c); };
  auto training = [](const Channel& c) { return TS::NewStub(c); };
  auto models = [](const Channel& c) { return MS::NewStub(c); };
  std::vector<Case> cases;
  auto add = [&](std::string method, std::string foreign, std::string missing,
                 std::function<grpc::Status(const Channel&, const std::string&)> call) {
    cases.push_back({std::move(method), std::move(foreign), std::move(missing), std::move(call)});
  };
  // DemonstrationService
  add("DemonstrationService/CreateTask", "beta", "delta", [=](const Channel& c, const std::string& v) {
    v1::CreateTaskRequest r;
    r.mutable_task()->set_name(v);
    r.mutable_task()->set_split(v1::SPLIT_TEST);
    v1::Task out;
    return Unary(demos(c), &DS::Stub::CreateTask, r, &out);
  });
  add("DemonstrationService/GetTask", "beta", "delta", [=](const Channel& c, const std::string& v) {
    v1::GetTaskRequest r;
    r.set_name(v);
    v1::Task out;
    return Unary(demos(c), &DS::Stub::GetTask, r, &out);
  });
  add("DemonstrationService/Record", "beta", "delta", [=](const Channel& c, const std::string& v) {
    auto stub = demos(c);
    return RunStream(*stub, {StartRequest(v + "-new", v), AsRequest(FeatureStep(v + "-new", 0))}).status;
  });
  add("DemonstrationService/ListEpisodes", "beta", "delta", [=](const Channel& c, const std::string& v) {
    v1::ListEpisodesRequest r;
    r.set_task(v);
    v1::ListEpisodesResponse out;
    return Unary(demos(c), &DS::Stub::ListEpisodes, r, &out);
  });
  add("DemonstrationService/ListEpisodes", "", "", [=](const Channel& c, const std::string&) {
    v1::ListEpisodesResponse out;
    return Unary(demos(c), &DS::Stub::ListEpisodes, v1::ListEpisodesRequest(), &out);
  });
  add("DemonstrationService/GetEpisode", "beta-1", "delta-1", [=](const Channel& c, const std::string& v) {
    v1::GetEpisodeRequest r;
    r.set_episode_id(v);
    v1::GetEpisodeResponse out;
    return Unary(demos(c), &DS::Stub::GetEpisode, r, &out);
  });
  add("DemonstrationService/ReadSteps", "beta-1", "delta-1", [=](const Channel& c, const std::string& v) {
    v1::ReadStepsRequest r;
    r.set_episode_id(v);
    grpc::ClientContext context;
    context.set_deadline(In(30));
    v1::Step step;
    return Drain(demos(c)->ReadSteps(&context, r), &step);
  });
  add("DemonstrationService/DeleteEpisode", "beta-1", "delta-1", [=](const Channel& c, const std::string& v) {
    v1::DeleteEpisodeRequest r;
    r.set_episode_id(v);
    v1::DeleteEpisodeResponse out;
    return Unary(demos(c), &DS::Stub::DeleteEpisode, r, &out);
  });
  add("DemonstrationService/GetStats", "", "", [=](const Channel& c, const std::string&) {
    v1::GetStatsResponse out;
    return Unary(demos(c), &DS::Stub::GetStats, v1::GetStatsRequest(), &out);
  });
  // TrainingService
  auto job_stream = [](auto reader) {
    v1::JobProgress progress;
    return Drain(std::move(reader), &progress);
  };
  add("TrainingService/TrainPolicy", "alpha", "alpha", [=](const Channel& c, const std::string& v) {
    v1::TrainPolicyRequest r;
    r.add_train_tasks(v);
    grpc::ClientContext context;
    context.set_deadline(In(30));
    return job_stream(training(c)->TrainPolicy(&context, r));
  });
  add("TrainingService/TrainWorldModel", "alpha", "alpha", [=](const Channel& c, const std::string& v) {
    v1::TrainWorldModelRequest r;
    r.add_tasks(v);
    grpc::ClientContext context;
    context.set_deadline(In(30));
    return job_stream(training(c)->TrainWorldModel(&context, r));
  });
  add("TrainingService/Adapt", "beta", "delta", [=](const Channel& c, const std::string& v) {
    v1::AdaptRequest r = BetaAdapt();
    r.set_test_task(v);
    grpc::ClientContext context;
    context.set_deadline(In(30));
    return job_stream(training(c)->Adapt(&context, r));
  });
  // Its own test task over a training task it is not bound to, and over
  // every TRAIN task (train_tasks empty).
  add("TrainingService/Adapt", "gamma", "delta", [=](const Channel& c, const std::string& v) {
    v1::AdaptRequest r = BetaAdapt();
    r.set_test_task("alpha");
    r.set_train_tasks(0, v);
    grpc::ClientContext context;
    context.set_deadline(In(30));
    return job_stream(training(c)->Adapt(&context, r));
  });
  add("TrainingService/Adapt", "", "", [=](const Channel& c, const std::string&) {
    v1::AdaptRequest r = BetaAdapt();
    r.set_test_task("alpha");
    r.clear_train_tasks();
    grpc::ClientContext context;
    context.set_deadline(In(30));
    return job_stream(training(c)->Adapt(&context, r));
  });
  for (const std::string& job : {train_job_, adapt_job_}) {
    add("TrainingService/GetJob", job, "job-0000", [=](const Channel& c, const std::string& v) {
      v1::GetJobRequest r;
      r.set_job_id(v);
      v1::Job out;
      return Unary(training(c), &TS::Stub::GetJob, r, &out);
    });
    add("TrainingService/WatchJob", job, "job-0000", [=](const Channel& c, const std::string& v) {
      v1::WatchJobRequest r;
      r.set_job_id(v);
      grpc::ClientContext context;
      context.set_deadline(In(30));
      return job_stream(training(c)->WatchJob(&context, r));
    });
    add("TrainingService/CancelJob", job, "job-0000", [=](const Channel& c, const std::string& v) {
      v1::CancelJobRequest r;
      r.set_job_id(v);
      v1::Job out;
      return Unary(training(c), &TS::Stub::CancelJob, r, &out);
    });
  }
  add("TrainingService/ListJobs", "beta", "delta", [=](const Channel& c, const std::string& v) {
    v1::ListJobsRequest r;
    r.set_task(v);
    v1::ListJobsResponse out;
    return Unary(training(c), &TS::Stub::ListJobs, r, &out);
  });
  // ModelService
  add("ModelService/GetPolicy", "beta", "delta", [=](const Channel& c, const std::string& v) {
    v1::GetPolicyRequest r;
    r.set_task(v);
    v1::Policy out;
    return Unary(models(c), &MS::Stub::GetPolicy, r, &out);
  });
  add("ModelService/ListPolicies", "beta", "delta", [=](const Channel& c, const std::string& v) {
    v1::ListPoliciesRequest r;
    r.set_task(v);
    v1::ListPoliciesResponse out;
    return Unary(models(c), &MS::Stub::ListPolicies, r, &out);
  });
  add("ModelService/ListPolicies", "", "", [=](const Channel& c, const std::string&) {
    v1::ListPoliciesRequest r;
    r.set_all_tasks(true);
    v1::ListPoliciesResponse out;
    return Unary(models(c), &MS::Stub::ListPolicies, r, &out);
  });
  add("ModelService/WatchPolicy", "beta", "delta", [=](const Channel& c, const std::string& v) {
    v1::WatchPolicyRequest r;
    r.set_task(v);
    grpc::ClientContext context;
    context.set_deadline(In(5));  // an allowed watch would wait: the deadline ends it
    v1::Policy policy;
    return Drain(models(c)->WatchPolicy(&context, r), &policy);
  });
  add("ModelService/GetImportanceWeights", "beta", "delta", [=](const Channel& c, const std::string& v) {
    v1::GetImportanceWeightsRequest r;
    r.set_test_task(v);
    grpc::ClientContext context;
    context.set_deadline(In(30));
    v1::ImportanceWeightsChunk chunk;
    return Drain(models(c)->GetImportanceWeights(&context, r), &chunk);
  });
  add("ModelService/ReadStates", "beta-1", "delta-1", [=](const Channel& c, const std::string& v) {
    v1::ReadStatesRequest r;
    r.set_episode_id(v);
    grpc::ClientContext context;
    context.set_deadline(In(30));
    v1::StatesChunk chunk;
    return Drain(models(c)->ReadStates(&context, r), &chunk);
  });
  // AuthService and OpsService: server-wide.
  add("AuthService/CreateToken", "beta", "delta", [=](const Channel& c, const std::string& v) {
    v1::CreateTokenRequest r;
    r.set_name("escalated");
    r.set_role(v1::ROLE_ADMIN);
    r.add_tasks(v);
    v1::CreateTokenResponse out;
    return Unary(v1::AuthService::NewStub(c), &v1::AuthService::Stub::CreateToken, r, &out);
  });
  add("AuthService/CreateToken", "", "", [=](const Channel& c, const std::string&) {
    v1::CreateTokenRequest r;  // an unbound admin token
    r.set_name("escalated");
    r.set_role(v1::ROLE_ADMIN);
    v1::CreateTokenResponse out;
    return Unary(v1::AuthService::NewStub(c), &v1::AuthService::Stub::CreateToken, r, &out);
  });
  add("AuthService/ListTokens", "", "", [=](const Channel& c, const std::string&) {
    v1::ListTokensResponse out;
    return Unary(v1::AuthService::NewStub(c), &v1::AuthService::Stub::ListTokens, v1::ListTokensRequest(), &out);
  });
  add("AuthService/RevokeToken", admin_.substr(4, 12), "000000000000", [=](const Channel& c, const std::string& v) {
    v1::RevokeTokenRequest r;
    r.set_token_id(v);
    v1::Token out;
    return Unary(v1::AuthService::NewStub(c), &v1::AuthService::Stub::RevokeToken, r, &out);
  });
  add("OpsService/GetMetrics", "", "", [=](const Channel& c, const std::string&) {
    v1::GetMetricsResponse out;
    return Unary(v1::OpsService::NewStub(c), &v1::OpsService::Stub::GetMetrics, v1::GetMetricsRequest(), &out);
  });
  add("OpsService/Backup", "", "", [=](const Channel& c, const std::string&) {
    v1::BackupResponse out;
    return Unary(v1::OpsService::NewStub(c), &v1::OpsService::Stub::Backup, v1::BackupRequest(), &out);
  });
  return cases;
}

// The methods a bound token may call whatever task it is bound to: they
// read nothing of any task (or filter their reply to its tasks), checked
// one by one in ABoundTokenSeesOnlyItsOwnInWhatItMayCall.
const std::set<std::string> kOpenToBound = {
    "DemonstrationService/GetServerInfo", "DemonstrationService/ListTasks", "ModelService/GetWorldModel",
    "ModelService/ListWorldModels"};

TEST_F(TaskBindingTest, EveryMethodIsCoveredByACaseOrIsOpenToBoundTokens) {
  std::set<std::string> covered = kOpenToBound;
  for (const Case& c : Cases()) covered.insert(c.method);
  for (const char* name : {"DemonstrationService", "TrainingService", "ModelService", "AuthService", "OpsService"}) {
    const google::protobuf::ServiceDescriptor* service =
        google::protobuf::DescriptorPool::generated_pool()->FindServiceByName(absl::StrCat("metaadapt.v1.", name));
    ASSERT_NE(service, nullptr) << name;
    for (int m = 0; m < service->method_count(); ++m) {
      EXPECT_TRUE(covered.count(absl::StrCat(service->name(), "/", service->method(m)->name())))
          << service->method(m)->full_name() << " has no case: say how a bound token reaches it";
    }
  }
}

TEST_F(TaskBindingTest, EveryRoleBoundToATaskIsDeniedAnotherTaskAndNamesThatDoNotExistAlike) {
  const std::string before = BetaSnapshot();
  for (const auto& [role, token] : bound_) {
    const Channel channel = ChannelFor(token);
    const std::string token_id = token.substr(4, 12);
    for (const Case& c : Cases()) {
      SCOPED_TRACE(absl::StrCat(v1::Role_Name(role), " ", c.method, " '", c.foreign, "'"));
      const grpc::Status foreign = c.call(channel, c.foreign);
      const grpc::Status missing = c.call(channel, c.missing);
      EXPECT_EQ(foreign.error_code(), grpc::StatusCode::PERMISSION_DENIED) << foreign.error_message();
      EXPECT_EQ(missing.error_code(), grpc::StatusCode::PERMISSION_DENIED) << missing.error_message();
      // The same words for what exists and what does not.
      const std::string method = c.method.substr(c.method.find('/') + 1);
      if (!c.foreign.empty()) {
        EXPECT_EQ(absl::StrReplaceAll(foreign.error_message(), {{c.foreign, "<name>"}}),
                  absl::StrReplaceAll(missing.error_message(), {{c.missing, "<name>"}}));
      }
      EXPECT_THAT(foreign.error_message(), HasSubstr(method));
      // An admin has every role: what refuses it is the binding.
      if (role == v1::ROLE_ADMIN) {
        EXPECT_THAT(foreign.error_message(), HasSubstr("bound to"));
        EXPECT_THAT(foreign.error_message(), HasSubstr(token_id));
      }
    }
  }
  EXPECT_EQ(BetaSnapshot(), before) << "a refused call changed beta's data, jobs, tasks, policies or tokens";
}

TEST_F(TaskBindingTest, ABoundTokenSeesOnlyItsOwnInWhatItMayCall) {
 for (const auto& [role, token] : bound_) {
  SCOPED_TRACE(v1::Role_Name(role));
  const Channel channel = ChannelFor(token);
  auto demos = v1::DemonstrationService::NewStub(channel);
  v1::ListTasksResponse tasks;
  ASSERT_OK(Unary(v1::DemonstrationService::NewStub(channel), &v1::DemonstrationService::Stub::ListTasks,
                  v1::ListTasksRequest(), &tasks));
  ASSERT_EQ(tasks.tasks_size(), 1);
  EXPECT_EQ(tasks.tasks(0).name(), "alpha");
  v1::ServerInfo info;
  EXPECT_OK(Unary(v1::DemonstrationService::NewStub(channel), &v1::DemonstrationService::Stub::GetServerInfo,
                  v1::GetServerInfoRequest(), &info));
  v1::ListWorldModelsResponse world_models;
  EXPECT_OK(Unary(v1::ModelService::NewStub(channel), &v1::ModelService::Stub::ListWorldModels,
                  v1::ListWorldModelsRequest(), &world_models));
  // No world model is stored: GetWorldModel answers as to anyone.
  v1::GetWorldModelRequest latest;
  grpc::ClientContext wm_context;
  v1::WorldModelChunk chunk;
  EXPECT_EQ(Drain(v1::ModelService::NewStub(channel)->GetWorldModel(&wm_context, latest), &chunk).error_code(),
            grpc::StatusCode::NOT_FOUND);
  // The global policy (theta*), every task's starting point.
  v1::Policy global;
  EXPECT_OK(Unary(v1::ModelService::NewStub(channel), &v1::ModelService::Stub::GetPolicy, v1::GetPolicyRequest(),
                  &global));
  // ListJobs (an operator's) lists no job of beta's or of every task.
  if (role != v1::ROLE_ROBOT) {
    v1::ListJobsResponse jobs;
    ASSERT_OK(Unary(v1::TrainingService::NewStub(channel), &v1::TrainingService::Stub::ListJobs,
                    v1::ListJobsRequest(), &jobs));
    EXPECT_EQ(jobs.jobs_size(), 0);
  }
  // A ResumeQuery for beta's episode is answered as for an unknown one.
  v1::RecordRequest query;
  query.mutable_query()->set_episode_id("beta-1");
  StreamResult queried = RunStream(*demos, {query});
  ASSERT_TRUE(queried.status.ok()) << queried.status.error_message();
  ASSERT_EQ(queried.acks.size(), 1u);
  EXPECT_FALSE(queried.acks[0].known());
  EXPECT_EQ(queried.acks[0].committed_steps(), 0);
  // Reusing beta's episode id on alpha is refused without naming beta.
  StreamResult reused = RunStream(*demos, {StartRequest("beta-1", "alpha")});
  EXPECT_EQ(reused.status.error_code(), grpc::StatusCode::ALREADY_EXISTS);
  EXPECT_THAT(reused.status.error_message(), ::testing::AllOf(HasSubstr("another task"),
                                                              ::testing::Not(HasSubstr("beta'"))));
 }
}

// The shared models are every robot's, but their provenance names only the
// caller's tasks, and the world model's reconstruction sheet (frames of its
// training episodes) only goes to a token bound to all of them.
TEST_F(TaskBindingTest, TheSharedModelsNameOnlyItsTasksAndTheSheetNeedsAllOfThem) {
  std::vector<v1::RecordRequest> frames = {StartRequest("gamma-frames", "gamma")};
  for (int i = 0; i < 24; ++i) frames.push_back(AsRequest(client::SyntheticPngStep("gamma-frames", 5, i)));
  frames.push_back(EndRequest("gamma-frames", 24));
  ASSERT_OK(RunStream(*v1::DemonstrationService::NewStub(ChannelFor(admin_)), frames).status);
  v1::TrainWorldModelRequest train;
  train.add_tasks("gamma");
  *train.mutable_parameters() = TinyWorldModelParameters();
  grpc::ClientContext train_context;
  train_context.set_deadline(In(300));
  v1::JobProgress progress;
  ASSERT_OK(Drain(v1::TrainingService::NewStub(ChannelFor(admin_))->TrainWorldModel(&train_context, train),
                  &progress));
  const std::string both = CreateToken("alpha-gamma", v1::ROLE_ROBOT, {"alpha", "gamma"});
  auto sheet = [&](const std::string& token, v1::WorldModel* header) {
    v1::GetWorldModelRequest request;
    request.set_include_reconstruction_sheet(true);
    grpc::ClientContext context;
    context.set_deadline(In(60));
    auto reader = v1::ModelService::NewStub(ChannelFor(token))->GetWorldModel(&context, request);
    v1::WorldModelChunk chunk;
    bool got_sheet = false;
    while (reader->Read(&chunk)) {
      if (chunk.has_header()) *header = chunk.header();
      got_sheet |= !chunk.reconstruction_sheet_png().empty();
    }
    const grpc::Status status = reader->Finish();
    EXPECT_EQ(got_sheet, status.ok());
    return status;
  };
  v1::WorldModel header;
  ASSERT_OK(sheet(both, &header));
  EXPECT_THAT(header.provenance().tasks(), ::testing::ElementsAre("gamma"));
  for (const auto& [role, token] : bound_) {
    SCOPED_TRACE(v1::Role_Name(role));
    const grpc::Status refused = sheet(token, &header);
    EXPECT_EQ(refused.error_code(), grpc::StatusCode::PERMISSION_DENIED);
    EXPECT_THAT(refused.error_message(), HasSubstr("include_reconstruction_sheet"));
    v1::ListWorldModelsResponse models;
    ASSERT_OK(Unary(v1::ModelService::NewStub(ChannelFor(token)), &v1::ModelService::Stub::ListWorldModels,
                    v1::ListWorldModelsRequest(), &models));
    ASSERT_EQ(models.world_models_size(), 1);
    EXPECT_THAT(models.world_models(0).provenance().tasks(), ::testing::IsEmpty());
    EXPECT_EQ(models.world_models(0).provenance().frames(), 24);
    v1::Policy global;
    ASSERT_OK(Unary(v1::ModelService::NewStub(ChannelFor(token)), &v1::ModelService::Stub::GetPolicy,
                    v1::GetPolicyRequest(), &global));
    EXPECT_THAT(global.provenance().train_tasks(), ::testing::IsEmpty());
    EXPECT_GT(global.provenance().train_samples(), 0);
  }
  v1::Policy global;
  ASSERT_OK(Unary(v1::ModelService::NewStub(ChannelFor(admin_)), &v1::ModelService::Stub::GetPolicy,
                  v1::GetPolicyRequest(), &global));
  EXPECT_THAT(global.provenance().train_tasks(), ::testing::ElementsAre("gamma"));
}

TEST_F(TaskBindingTest, ATokenBoundToItsTasksDoesItsOwnWork) {
  // Bound to alpha and gamma: it adapts alpha over gamma, reads the weights
  // and the job, and deletes alpha's episode.
  const Channel channel = ChannelFor(CreateToken("alpha-operator", v1::ROLE_OPERATOR, {"alpha", "gamma"}));
  v1::AdaptRequest adapt = BetaAdapt();
  adapt.set_test_task("alpha");
  grpc::ClientContext context;
  context.set_deadline(In(120));
  v1::JobProgress progress;
  ASSERT_OK(Drain(v1::TrainingService::NewStub(channel)->Adapt(&context, adapt), &progress));
  v1::GetJobRequest get_job;
  get_job.set_job_id(progress.job_id());
  v1::Job job;
  EXPECT_OK(Unary(v1::TrainingService::NewStub(channel), &v1::TrainingService::Stub::GetJob, get_job, &job));
  v1::ListJobsResponse jobs;
  ASSERT_OK(Unary(v1::TrainingService::NewStub(channel), &v1::TrainingService::Stub::ListJobs, v1::ListJobsRequest(),
                  &jobs));
  ASSERT_EQ(jobs.jobs_size(), 1);
  EXPECT_EQ(jobs.jobs(0).job_id(), progress.job_id());
  v1::GetImportanceWeightsRequest weights;
  weights.set_test_task("alpha");
  grpc::ClientContext weights_context;
  weights_context.set_deadline(In(30));
  v1::ImportanceWeightsChunk chunk;
  EXPECT_OK(Drain(v1::ModelService::NewStub(channel)->GetImportanceWeights(&weights_context, weights), &chunk));
  // The weights of beta were made over gamma too, but beta is not its.
  weights.set_test_task("beta");
  grpc::ClientContext beta_context;
  EXPECT_EQ(Drain(v1::ModelService::NewStub(channel)->GetImportanceWeights(&beta_context, weights), &chunk)
                .error_code(),
            grpc::StatusCode::PERMISSION_DENIED);
  v1::DeleteEpisodeRequest del;
  del.set_episode_id("alpha-1");
  v1::DeleteEpisodeResponse deleted;
  EXPECT_OK(Unary(v1::DemonstrationService::NewStub(channel), &v1::DemonstrationService::Stub::DeleteEpisode, del,
                  &deleted));
  // The weights of alpha rest on gamma; a token bound to alpha alone may not
  // read them.
  weights.set_test_task("alpha");
  grpc::ClientContext alone_context;
  const grpc::Status alone = Drain(
      v1::ModelService::NewStub(ChannelFor(bound_[v1::ROLE_OPERATOR]))->GetImportanceWeights(&alone_context, weights),
      &chunk);
  EXPECT_EQ(alone.error_code(), grpc::StatusCode::PERMISSION_DENIED);
}

}  // namespace
}  // namespace metaadapt::testing
