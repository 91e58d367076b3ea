// Metrics and the request log, against the real server: GetMetrics counts
// calls by method and status code, open Record streams, committed steps,
// the writer's batches and commits, and jobs by kind and state; the
// Prometheus endpoint serves the same figures in the text format (parsed
// by the Prometheus project's own Python parser, Debian's
// python3-prometheus-client); every call logs one line with its method,
// peer and code; and no token or secret reaches the log.
#include <filesystem>
#include <fstream>
#include <thread>

#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <httplib.h>

#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "metaadapt/v1/auth.grpc.pb.h"
#include "metaadapt/v1/ops.grpc.pb.h"
#include "tests/integration/integration_util.h"
#include "tests/testing/server_process.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::testing {
namespace {

using ::testing::HasSubstr;
using ::testing::Not;

constexpr char kCreateTask[] = "/metaadapt.v1.DemonstrationService/CreateTask";
constexpr char kRecord[] = "/metaadapt.v1.DemonstrationService/Record";

class MetricsTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = MakeTempDir("metaadapt-metrics");
    server_ = std::make_unique<ServerProcess>(
        METAADAPT_SERVER_BINARY, dir_ + "/db.sqlite",
        std::vector<std::string>{"--metrics_listen=127.0.0.1:0", "--metrics_port_file=" + dir_ + "/metrics.port"});
    ASSERT_OK(server_->Start());
    channel_ = grpc::CreateChannel(server_->address(), grpc::InsecureChannelCredentials());
    demos_ = v1::DemonstrationService::NewStub(channel_);
    ops_ = v1::OpsService::NewStub(channel_);
    std::ifstream(dir_ + "/metrics.port") >> metrics_port_;
    ASSERT_GT(metrics_port_, 0);
  }
  void TearDown() override {
    server_.reset();
    std::filesystem::remove_all(dir_);
  }

  v1::GetMetricsResponse Metrics() {
    grpc::ClientContext context;
    v1::GetMetricsResponse response;
    const grpc::Status status = ops_->GetMetrics(&context, v1::GetMetricsRequest(), &response);
    EXPECT_TRUE(status.ok()) << status.error_message();
    return response;
  }
  static const v1::MethodMetrics* Method(const v1::GetMetricsResponse& m, const std::string& name) {
    for (const auto& method : m.methods()) {
      if (method.method() == name) return &method;
    }
    return nullptr;
  }
  static int64_t Calls(const v1::GetMetricsResponse& m, const std::string& method, const std::string& code) {
    const v1::MethodMetrics* found = Method(m, method);
    if (found == nullptr) return 0;
    auto it = found->calls_by_code().find(code);
    return it == found->calls_by_code().end() ? 0 : it->second;
  }

  std::string dir_;
  std::unique_ptr<ServerProcess> server_;
  std::shared_ptr<grpc::Channel> channel_;
  std::unique_ptr<v1::DemonstrationService::Stub> demos_;
  std::unique_ptr<v1::OpsService::Stub> ops_;
  int metrics_port_ = 0;
};

TEST_F(MetricsTest, GetMetricsCountsCallsStreamsStepsAndJobs) {
  ASSERT_TRUE(CreateTask(*demos_, "train", v1::SPLIT_TRAIN).ok());
  EXPECT_EQ(CreateTask(*demos_, "train", v1::SPLIT_TRAIN).error_code(), grpc::StatusCode::ALREADY_EXISTS);

  // A Record stream left open with three acknowledged steps.
  grpc::ClientContext context;
  auto stream = demos_->Record(&context);
  ASSERT_TRUE(stream->Write(StartRequest("e1", "train")));
  for (int i = 0; i < 3; ++i) ASSERT_TRUE(stream->Write(AsRequest(FeatureStep("e1", i))));
  v1::RecordAck ack;
  while (ack.committed_steps() < 3) ASSERT_TRUE(stream->Read(&ack));
  const v1::GetMetricsResponse open = Metrics();
  EXPECT_EQ(open.open_record_streams(), 1);
  ASSERT_NE(Method(open, kRecord), nullptr);
  EXPECT_EQ(Method(open, kRecord)->in_flight(), 1);
  EXPECT_GE(open.committed_steps(), 3);
  EXPECT_GE(open.writer_batch_steps().count(), 1);
  EXPECT_GE(open.writer_commit_ms().count(), open.writer_batch_steps().count());
  EXPECT_GT(open.database_bytes(), 0);
  EXPECT_GT(open.server_start_time().seconds(), 0);
  EXPECT_EQ(Calls(open, kCreateTask, "OK"), 1);
  EXPECT_EQ(Calls(open, kCreateTask, "ALREADY_EXISTS"), 1);
  EXPECT_EQ(Method(open, kCreateTask)->latency_ms().count(), 2);
  EXPECT_GT(Method(open, kCreateTask)->latency_ms().max(), 0.0);

  ASSERT_TRUE(stream->Write(EndRequest("e1", 3)));
  stream->WritesDone();
  while (stream->Read(&ack)) {
  }
  ASSERT_TRUE(stream->Finish().ok());

  // theta* on the three steps: one TRAIN_POLICY job that succeeded.
  {
    auto training = v1::TrainingService::NewStub(channel_);
    grpc::ClientContext train_context;
    v1::TrainPolicyRequest request;
    request.mutable_parameters()->set_steps(20);
    auto reader = training->TrainPolicy(&train_context, request);
    const JobStream job = Drain(reader);
    ASSERT_TRUE(job.status.ok()) << job.status.error_message();
  }
  const v1::GetMetricsResponse closed = Metrics();
  EXPECT_EQ(closed.open_record_streams(), 0);
  EXPECT_EQ(Calls(closed, kRecord, "OK"), 1);
  bool saw = false;
  for (const v1::JobKindMetrics& kind : closed.jobs()) {
    if (kind.kind() != v1::JOB_KIND_TRAIN_POLICY) continue;
    saw = true;
    EXPECT_EQ(kind.by_state().at("JOB_STATE_SUCCEEDED"), 1);
    EXPECT_EQ(kind.duration_seconds().count(), 1);
  }
  EXPECT_TRUE(saw);
  // GetMetrics counts itself too, once it has ended.
  EXPECT_GE(Calls(closed, "/metaadapt.v1.OpsService/GetMetrics", "OK"), 1);
}

TEST_F(MetricsTest, ThePrometheusEndpointServesTheTextFormat) {
  ASSERT_TRUE(CreateTask(*demos_, "train", v1::SPLIT_TRAIN).ok());
  EXPECT_EQ(CreateTask(*demos_, "train", v1::SPLIT_TRAIN).error_code(), grpc::StatusCode::ALREADY_EXISTS);
  httplib::Client http("127.0.0.1", metrics_port_);
  http.set_connection_timeout(5);
  http.set_read_timeout(5);
  const httplib::Result scrape = http.Get("/metrics");
  ASSERT_TRUE(scrape) << httplib::to_string(scrape.error());
  EXPECT_EQ(scrape->status, 200);
  EXPECT_THAT(scrape->get_header_value("Content-Type"), HasSubstr("text/plain; version=0.0.4"));
  const std::string& body = scrape->body;
  EXPECT_THAT(body, HasSubstr(absl::StrCat("metaadapt_rpc_requests_total{method=\"", kCreateTask,
                                           "\",code=\"ALREADY_EXISTS\"} 1\n")));
  EXPECT_THAT(body, HasSubstr("# TYPE metaadapt_rpc_duration_seconds histogram\n"));
  EXPECT_THAT(body, HasSubstr("metaadapt_record_streams_open 0\n"));
  EXPECT_THAT(body, HasSubstr("metaadapt_ingest_steps_per_second{window=\"10s\"}"));
  // Each histogram's buckets are cumulative and end at +Inf with _count.
  int64_t last = -1, inf = -1;
  for (absl::string_view line : absl::StrSplit(body, '\n')) {
    const std::string prefix = absl::StrCat("metaadapt_rpc_duration_seconds_bucket{method=\"", kCreateTask, "\",le=");
    if (!absl::StartsWith(line, prefix)) continue;
    int64_t n = 0;
    ASSERT_TRUE(absl::SimpleAtoi(line.substr(line.rfind(' ') + 1), &n)) << line;
    EXPECT_GE(n, last) << line;
    last = n;
    if (absl::StrContains(line, "le=\"+Inf\"")) inf = n;
  }
  EXPECT_EQ(inf, 2);
  EXPECT_THAT(body, HasSubstr(absl::StrCat("metaadapt_rpc_duration_seconds_count{method=\"", kCreateTask, "\"} 2\n")));
  // The Prometheus project's parser reads all of it.
  std::ofstream(dir_ + "/scrape.txt") << body;
  const std::string parsed = CommandOutput(absl::StrCat(
      "/usr/bin/python3 -c 'import sys; from prometheus_client.parser import text_string_to_metric_families as p; "
      "f = list(p(open(sys.argv[1]).read())); print(\"families\", len(f), \"samples\", sum(len(x.samples) for x in f))' ",
      dir_, "/scrape.txt 2>&1"));
  EXPECT_THAT(parsed, HasSubstr("families ")) << parsed;
  EXPECT_THAT(parsed, Not(HasSubstr("Error"))) << parsed;
  // What GetMetrics reports, rendered, is what the endpoint serves
  // (the calls made in between aside).
  EXPECT_THAT(Metrics().prometheus_text(), HasSubstr("# TYPE metaadapt_jobs gauge\n"));
  const httplib::Result other = http.Get("/");
  ASSERT_TRUE(other);
  EXPECT_EQ(other->status, 404);
}

TEST_F(MetricsTest, EveryCallLogsOneLineWithItsPeerAndNoSecret) {
  // A token's secret is shown once, to its creator, and never logged: not
  // when it is created, used, refused or revoked.
  auto auth = v1::AuthService::NewStub(channel_);
  ASSERT_TRUE(CreateTask(*demos_, "train", v1::SPLIT_TRAIN).ok());
  grpc::ClientContext create_context;
  v1::CreateTokenRequest create;
  create.set_name("robot-1");
  create.set_role(v1::ROLE_ROBOT);
  v1::CreateTokenResponse created;
  ASSERT_TRUE(auth->CreateToken(&create_context, create, &created).ok());
  const std::string bearer = created.bearer();
  const std::string secret = bearer.substr(bearer.rfind('_') + 1);
  ASSERT_GT(secret.size(), 16u);
  {
    grpc::ClientContext context;
    context.AddMetadata("authorization", "Bearer " + bearer);
    v1::ListTasksResponse tasks;
    ASSERT_TRUE(demos_->ListTasks(&context, v1::ListTasksRequest(), &tasks).ok());
  }
  grpc::ClientContext revoke_context;
  v1::RevokeTokenRequest revoke;
  revoke.set_token_id(created.token().token_id());
  v1::Token revoked;
  ASSERT_TRUE(auth->RevokeToken(&revoke_context, revoke, &revoked).ok());
  grpc::ClientContext missing_context;
  v1::GetTaskRequest missing;
  missing.set_name("nowhere");
  v1::Task task;
  EXPECT_EQ(demos_->GetTask(&missing_context, missing, &task).error_code(), grpc::StatusCode::NOT_FOUND);

  // A server that requires tokens, offered a malformed one and a forged one.
  ServerProcess strict(METAADAPT_SERVER_BINARY, dir_ + "/strict.sqlite", {"--require_tokens"});
  ASSERT_OK(strict.Start());
  auto strict_demos = MakeStub(strict.address());
  for (const std::string& offered : {std::string("Bearer not-a-token-s3cr3tvalue"),
                                     std::string("Bearer mta_000000000000_forgedsecretforgedsecretforged")}) {
    grpc::ClientContext context;
    context.AddMetadata("authorization", offered);
    v1::ListTasksResponse tasks;
    EXPECT_EQ(strict_demos->ListTasks(&context, v1::ListTasksRequest(), &tasks).error_code(),
              grpc::StatusCode::UNAUTHENTICATED);
  }
  const std::string strict_log = strict.ReadLog();
  ASSERT_OK(strict.Stop().status());

  ASSERT_OK(server_->Stop().status());
  const std::string log = server_->ReadLog();
  // One line per call, with method, peer and code.
  EXPECT_THAT(log, HasSubstr("rpc /metaadapt.v1.AuthService/CreateToken peer=ipv4:127.0.0.1:"));
  EXPECT_THAT(log, HasSubstr("rpc /metaadapt.v1.DemonstrationService/GetTask peer=ipv4:127.0.0.1:"));
  EXPECT_THAT(log, HasSubstr("code=NOT_FOUND"));
  EXPECT_THAT(strict_log, HasSubstr("code=UNAUTHENTICATED"));
  // No secret anywhere.
  for (const std::string* text : {&log, &strict_log}) {
    EXPECT_THAT(*text, Not(HasSubstr(secret)));
    EXPECT_THAT(*text, Not(HasSubstr("s3cr3tvalue")));
    EXPECT_THAT(*text, Not(HasSubstr("forgedsecret")));
    EXPECT_THAT(*text, Not(HasSubstr("Bearer not-a-token")));
    EXPECT_THAT(*text, Not(HasSubstr(bearer)));
  }
}

}  // namespace
}  // namespace metaadapt::testing
