// Bearer tokens and roles on a real TLS server: the first admin token made
// with `metaadapt-server token create` before the server starts, the others
// through AuthService; then each rule with its exact status: no token, a
// malformed, unknown or wrong-secret token, the wrong role, the wrong task,
// a token revoked while its Record stream is open. Nothing is stored for a
// refused request, health stays open, and no token reaches the log.
#include <cstdio>
#include <filesystem>

#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <grpcpp/grpcpp.h>

#include "absl/strings/str_cat.h"
#include "absl/strings/strip.h"
#include "client/lib/channel.h"
#include "grpc/health/v1/health.grpc.pb.h"
#include "metaadapt/v1/auth.grpc.pb.h"
#include "metaadapt/v1/demonstration.grpc.pb.h"
#include "metaadapt/v1/model.grpc.pb.h"
#include "metaadapt/v1/training.grpc.pb.h"
#include "tests/integration/integration_util.h"
#include "tests/integration/test_certs.h"
#include "tests/testing/server_process.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::testing {
namespace {

using ::testing::AllOf;
using ::testing::HasSubstr;
using ::testing::Not;

class AuthTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = MakeTempDir("metaadapt-auth");
    certs_ = std::make_unique<TestCerts>(dir_);
    ASSERT_TRUE(certs_->MakeCa("ca"));
    ASSERT_TRUE(certs_->MakeLeaf("server", "ca", true));
    // The first admin token, on the database before any server runs.
    admin_ = std::string(absl::StripAsciiWhitespace(CommandOutput(absl::StrCat(
        METAADAPT_SERVER_BINARY, " token create --role=admin --name=root --db=", db(), " 2>/dev/null"))));
    // The command refuses what it cannot do, naming the flag.
    EXPECT_THAT(CommandOutput(absl::StrCat(METAADAPT_SERVER_BINARY, " token create --role=pilot --name=x --db=", db(),
                                        " 2>&1; echo exit=$?")),
                AllOf(HasSubstr("--role: 'pilot' is not robot, operator or admin"), HasSubstr("exit=2")));
    ASSERT_TRUE(absl::StartsWith(admin_, "mta_")) << admin_;
    server_ = std::make_unique<ServerProcess>(
        METAADAPT_SERVER_BINARY, db(),
        std::vector<std::string>{"--tls_cert=" + certs_->Path("server.pem"), "--tls_key=" + certs_->Path("server.key")});
    server_->set_credentials(certs_->Trusting("ca"));
    ASSERT_OK(server_->Start());
    admin_channel_ = Channel(admin_);
    ASSERT_OK(CreateTaskAs(admin_, "night", v1::SPLIT_TEST));
    ASSERT_OK(CreateTaskAs(admin_, "snow", v1::SPLIT_TEST));
    robot_ = CreateToken(admin_, "robot-7", v1::ROLE_ROBOT, {"night"});
    operator_ = CreateToken(admin_, "operator", v1::ROLE_OPERATOR, {});
  }
  void TearDown() override {
    server_.reset();
    std::filesystem::remove_all(dir_);
  }

  std::string db() const { return dir_ + "/db.sqlite"; }

  std::shared_ptr<grpc::Channel> Channel(const std::string& token) {
    client::ChannelOptions options;
    options.credentials = certs_->Trusting("ca");
    options.token = token;
    grpc::ChannelArguments args;
    args.SetInt(GRPC_ARG_USE_LOCAL_SUBCHANNEL_POOL, 1);
    return client::MakeChannel(server_->address(), options, args);
  }

  grpc::Status CreateTaskAs(const std::string& token, const std::string& name, v1::Split split) {
    return CreateTask(*v1::DemonstrationService::NewStub(Channel(token)), name, split);
  }

  std::string CreateToken(const std::string& as, const std::string& name, v1::Role role,
                          const std::vector<std::string>& tasks) {
    auto auth = v1::AuthService::NewStub(Channel(as));
    grpc::ClientContext context;
    v1::CreateTokenRequest request;
    request.set_name(name);
    request.set_role(role);
    for (const std::string& t : tasks) request.add_tasks(t);
    v1::CreateTokenResponse response;
    const grpc::Status status = auth->CreateToken(&context, request, &response);
    EXPECT_TRUE(status.ok()) << status.error_message();
    return response.bearer();
  }

  grpc::Status ListTasksAs(const std::string& token) {
    auto stub = v1::DemonstrationService::NewStub(Channel(token));
    grpc::ClientContext context;
    context.set_deadline(In(10));
    v1::ListTasksResponse response;
    return stub->ListTasks(&context, v1::ListTasksRequest(), &response);
  }

  int64_t EpisodesOf(const std::string& task) {
    auto stub = v1::DemonstrationService::NewStub(Channel(admin_));
    grpc::ClientContext context;
    v1::ListEpisodesRequest request;
    request.set_task(task);
    v1::ListEpisodesResponse response;
    EXPECT_TRUE(stub->ListEpisodes(&context, request, &response).ok());
    return response.episodes_size();
  }

  std::string dir_;
  std::unique_ptr<TestCerts> certs_;
  std::unique_ptr<ServerProcess> server_;
  std::shared_ptr<grpc::Channel> admin_channel_;
  std::string admin_, robot_, operator_;
};

TEST_F(AuthTest, CallsWithoutAValidTokenAreUnauthenticated) {
  EXPECT_OK(ListTasksAs(admin_));
  const std::string secret_part = robot_.substr(robot_.rfind('_') + 1);
  const std::string wrong_secret = absl::StrCat(robot_.substr(0, robot_.rfind('_') + 1), std::string(64, '0'));
  for (const std::string& bad : {std::string(), std::string("not-a-token"), std::string("mta_abc_def"),
                                 absl::StrCat("mta_000000000000_", secret_part), wrong_secret}) {
    const grpc::Status status = ListTasksAs(bad);
    EXPECT_EQ(status.error_code(), grpc::StatusCode::UNAUTHENTICATED) << "'" << bad << "'";
    EXPECT_THAT(status.error_message(), AllOf(HasSubstr("authorization: "), Not(HasSubstr(secret_part))));
  }
  // Health is open (load balancers and probes hold no token).
  auto health = grpc::health::v1::Health::NewStub(Channel(""));
  grpc::ClientContext context;
  grpc::health::v1::HealthCheckResponse response;
  ASSERT_TRUE(health->Check(&context, grpc::health::v1::HealthCheckRequest(), &response).ok());
  EXPECT_EQ(response.status(), grpc::health::v1::HealthCheckResponse::SERVING);
}

TEST_F(AuthTest, EachRoleIsRefusedWhatNeedsAHigherOneNamingTheRole) {
  // Robots may read tasks but not create them, nor start jobs.
  EXPECT_OK(ListTasksAs(robot_));
  const grpc::Status create = CreateTaskAs(robot_, "desert", v1::SPLIT_TEST);
  EXPECT_EQ(create.error_code(), grpc::StatusCode::PERMISSION_DENIED);
  EXPECT_THAT(create.error_message(), HasSubstr("CreateTask needs the operator role"));
  {
    auto training = v1::TrainingService::NewStub(Channel(robot_));
    grpc::ClientContext context;
    auto reader = training->TrainPolicy(&context, v1::TrainPolicyRequest());
    v1::JobProgress progress;
    while (reader->Read(&progress)) {
    }
    const grpc::Status status = reader->Finish();
    EXPECT_EQ(status.error_code(), grpc::StatusCode::PERMISSION_DENIED);
    EXPECT_THAT(status.error_message(), HasSubstr("TrainPolicy needs the operator role"));
  }
  // Operators do all but tokens.
  EXPECT_OK(CreateTaskAs(operator_, "desert", v1::SPLIT_TEST));
  auto auth = v1::AuthService::NewStub(Channel(operator_));
  grpc::ClientContext context;
  v1::ListTokensResponse tokens;
  const grpc::Status list = auth->ListTokens(&context, v1::ListTokensRequest(), &tokens);
  EXPECT_EQ(list.error_code(), grpc::StatusCode::PERMISSION_DENIED);
  EXPECT_THAT(list.error_message(), HasSubstr("ListTokens needs the admin role"));
  // The admin lists tokens, never a secret.
  auto admin_auth = v1::AuthService::NewStub(Channel(admin_));
  grpc::ClientContext admin_context;
  ASSERT_TRUE(admin_auth->ListTokens(&admin_context, v1::ListTokensRequest(), &tokens).ok());
  ASSERT_EQ(tokens.tokens_size(), 3);
  EXPECT_EQ(tokens.tokens(0).name(), "root");
  EXPECT_EQ(tokens.tokens(1).role(), v1::ROLE_ROBOT);
  EXPECT_THAT(tokens.tokens(1).tasks(), ::testing::ElementsAre("night"));
  const std::string listed = tokens.SerializeAsString();
  for (const std::string& bearer : {admin_, robot_, operator_}) {
    EXPECT_THAT(listed, Not(HasSubstr(bearer.substr(bearer.rfind('_') + 1))));
  }
}

TEST_F(AuthTest, ATokenBoundToATaskRecordsOnlyThatTaskAndNothingIsStoredForTheRefusal) {
  auto robot = v1::DemonstrationService::NewStub(Channel(robot_));
  StreamResult refused = RunStream(*robot, {StartRequest("snow-1", "snow"), AsRequest(FeatureStep("snow-1", 0)),
                                            EndRequest("snow-1", 1)});
  EXPECT_EQ(refused.status.error_code(), grpc::StatusCode::PERMISSION_DENIED);
  EXPECT_THAT(refused.status.error_message(), HasSubstr("not bound to task 'snow'"));
  EXPECT_EQ(EpisodesOf("snow"), 0);
  StreamResult recorded = RunStream(*robot, {StartRequest("night-1", "night"), AsRequest(FeatureStep("night-1", 0)),
                                             EndRequest("night-1", 1)});
  EXPECT_TRUE(recorded.status.ok()) << recorded.status.error_message();
  EXPECT_EQ(EpisodesOf("night"), 1);
  // Its own task's episodes it may read; others' not.
  grpc::ClientContext context;
  v1::ListEpisodesRequest all;
  v1::ListEpisodesResponse response;
  EXPECT_EQ(robot->ListEpisodes(&context, all, &response).error_code(), grpc::StatusCode::PERMISSION_DENIED);
  grpc::ClientContext policy_context;
  v1::GetPolicyRequest snow_policy;
  snow_policy.set_task("snow");
  v1::Policy policy;
  const grpc::Status denied =
      v1::ModelService::NewStub(Channel(robot_))->GetPolicy(&policy_context, snow_policy, &policy);
  EXPECT_EQ(denied.error_code(), grpc::StatusCode::PERMISSION_DENIED);
}

TEST_F(AuthTest, ARevokedTokenStopsItsOpenRecordStreamAtTheNextMessage) {
  auto robot = v1::DemonstrationService::NewStub(Channel(robot_));
  grpc::ClientContext context;
  context.set_deadline(In(30));
  auto stream = robot->Record(&context);
  ASSERT_TRUE(stream->Write(StartRequest("night-2", "night")));
  for (int i = 0; i < 5; ++i) ASSERT_TRUE(stream->Write(AsRequest(FeatureStep("night-2", i))));
  v1::RecordAck ack;
  int64_t committed = 0;
  while (committed < 5 && stream->Read(&ack)) committed = std::max(committed, ack.committed_steps());
  ASSERT_EQ(committed, 5);

  auto auth = v1::AuthService::NewStub(Channel(admin_));
  grpc::ClientContext revoke_context;
  v1::RevokeTokenRequest revoke;
  revoke.set_token_id(robot_.substr(4, 12));
  v1::Token revoked;
  ASSERT_TRUE(auth->RevokeToken(&revoke_context, revoke, &revoked).ok());
  EXPECT_TRUE(revoked.has_revoke_time());

  stream->Write(AsRequest(FeatureStep("night-2", 5)));
  stream->WritesDone();
  while (stream->Read(&ack)) committed = std::max(committed, ack.committed_steps());
  const grpc::Status status = stream->Finish();
  EXPECT_EQ(status.error_code(), grpc::StatusCode::UNAUTHENTICATED);
  EXPECT_THAT(status.error_message(), HasSubstr("revoked"));
  EXPECT_EQ(committed, 5);
  // What was acknowledged stays; nothing after the revocation was stored.
  grpc::Status read;
  EXPECT_EQ(ReadAll(*v1::DemonstrationService::NewStub(Channel(admin_)), "night-2", &read).size(), 5u);
  EXPECT_EQ(ListTasksAs(robot_).error_code(), grpc::StatusCode::UNAUTHENTICATED);

  // No bearer string reached the server's log.
  for (const std::string& bearer : {admin_, robot_, operator_}) {
    EXPECT_THAT(server_->ReadLog(), Not(HasSubstr(bearer.substr(bearer.rfind('_') + 1))));
  }
}

}  // namespace
}  // namespace metaadapt::testing
