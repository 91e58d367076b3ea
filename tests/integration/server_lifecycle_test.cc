// The server process's life, against the real binary: what start-up refuses
// (a database another server holds, a taken port, a corrupt or unwritable
// database) and how it says so; --help of every binary; health per
// service; the start-up line; the writer's statistics; the memory a
// stalled reader pins; and frames as large as the server's limit read back
// through a channel sized from GetServerInfo.
#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <unistd.h>

#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <random>
#include <sstream>
#include <thread>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "client/lib/channel.h"
#include "grpc/health/v1/health.grpc.pb.h"
#include "tests/integration/integration_util.h"
#include "tests/testing/server_process.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::testing {
namespace {

using ::testing::AllOf;
using ::testing::HasSubstr;
using ::testing::Not;

class ServerLifecycleTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = MakeTempDir("metaadapt-lifecycle");
    ASSERT_FALSE(dir_.empty());
  }
  void TearDown() override { std::filesystem::remove_all(dir_); }

  std::string Db(const std::string& name = "db.sqlite") const { return dir_ + "/" + name; }

  // The lines of a log that the server printed as "metaadapt-server: ...",
  // its own start-up refusals.
  static std::vector<std::string> RefusalLines(const std::string& log) {
    std::vector<std::string> lines;
    for (absl::string_view line : absl::StrSplit(log, '\n')) {
      if (absl::StartsWith(line, "metaadapt-server: ")) lines.emplace_back(line);
    }
    return lines;
  }

  // Expects the server to have exited at start with status 1 (not a
  // signal) and exactly one refusal line containing `cause`.
  static void ExpectRefusedAtStart(ServerProcess& server, const std::string& cause) {
    const absl::Status started = server.Start();
    ASSERT_FALSE(started.ok()) << "the server started; log:\n" << server.ReadLog();
    EXPECT_EQ(server.exit_status(), 1) << server.ReadLog();
    const std::vector<std::string> lines = RefusalLines(server.ReadLog());
    ASSERT_EQ(lines.size(), 1u) << server.ReadLog();
    EXPECT_THAT(lines[0], HasSubstr(cause));
  }

  std::string dir_;
};

// Runs a command and returns what it printed on stdout and stderr.
std::string Output(const std::string& command) { return CommandOutput(command + " 2>&1"); }

// The server's resident memory, from /proc.
int64_t ResidentBytes(pid_t pid) {
  std::ifstream status(absl::StrCat("/proc/", pid, "/status"));
  std::string line;
  while (std::getline(status, line)) {
    if (absl::StartsWith(line, "VmRSS:")) {
      std::istringstream fields(line.substr(6));
      int64_t kib = 0;
      fields >> kib;
      return kib * 1024;
    }
  }
  return -1;
}

v1::Step RawStep(const std::string& episode, int64_t index, int width, int height) {
  v1::Step step = FeatureStep(episode, index);
  v1::EncodedImage* image = step.mutable_observation()->mutable_image();
  image->set_encoding(v1::IMAGE_ENCODING_RAW_RGB8);
  image->set_width(width);
  image->set_height(height);
  std::string data(static_cast<size_t>(width) * height * 3, '\0');
  for (size_t i = 0; i < data.size(); ++i) data[i] = static_cast<char>((i * 7 + index * 13) & 0xff);
  image->set_data(std::move(data));
  return step;
}

TEST_F(ServerLifecycleTest, ASecondServerOnTheSameDatabaseIsRefusedNamingTheHolder) {
  ServerProcess first(METAADAPT_SERVER_BINARY, Db(), {}, ".first");
  ASSERT_OK(first.Start());
  auto stub = MakeStub(first.address());
  ASSERT_TRUE(CreateTask(*stub, "train-a", v1::SPLIT_TRAIN).ok());

  // It served with stale tables before: CreateTask said ALREADY_EXISTS,
  // Record said NOT_FOUND, its writes failed on UNIQUE constraints.
  ServerProcess second(METAADAPT_SERVER_BINARY, Db(), {}, ".second");
  ExpectRefusedAtStart(second, "in use by another metaadapt server");
  EXPECT_THAT(second.ReadLog(), HasSubstr(absl::StrCat("pid ", first.pid())));

  // The first still serves, and what it stored is intact.
  StreamResult r = RunStream(*stub, {StartRequest("e", "train-a"), AsRequest(FeatureStep("e", 0)),
                                     EndRequest("e", 1)});
  EXPECT_TRUE(r.status.ok()) << r.status.error_message();
  EXPECT_EQ(ReadAll(*stub, "e").size(), 1u);
  ASSERT_OK_AND_ASSIGN(int code, first.Stop());
  EXPECT_EQ(code, 0);
  // Once the first has stopped, the database is free again.
  ServerProcess third(METAADAPT_SERVER_BINARY, Db(), {}, ".third");
  ASSERT_OK(third.Start());
  EXPECT_EQ(ReadAll(*MakeStub(third.address()), "e").size(), 1u);
}

TEST_F(ServerLifecycleTest, ASecondServerOnATakenPortExitsWithAMessage) {
  ServerProcess first(METAADAPT_SERVER_BINARY, Db("a.sqlite"));
  ASSERT_OK(first.Start());
  // gRPC's SO_REUSEPORT let a second server bind the same port and take
  // half of the new connections to its own database.
  ServerProcess second(METAADAPT_SERVER_BINARY, Db("b.sqlite"),
                       {absl::StrCat("--listen=127.0.0.1:", first.port())});
  ExpectRefusedAtStart(second,
                       absl::StrCat("listen: cannot serve on '127.0.0.1:", first.port(), "': port ",
                                    first.port(), " is already in use"));
  // Every new connection reaches the first server.
  for (int i = 0; i < 8; ++i) {
    auto stub = MakeStub(first.address());
    EXPECT_TRUE(CreateTask(*stub, absl::StrCat("t", i), v1::SPLIT_TRAIN).ok()) << i;
  }
}

TEST_F(ServerLifecycleTest, ACorruptDatabaseExitsWithOneLineNotACrash) {
  {
    std::ofstream garbage(Db(), std::ios::binary);
    std::mt19937 random(7);
    for (int i = 0; i < 5000; ++i) garbage.put(static_cast<char>(random()));
  }
  ServerProcess server(METAADAPT_SERVER_BINARY, Db());
  ExpectRefusedAtStart(server, absl::StrCat("db '", Db(), "'"));
  EXPECT_THAT(server.ReadLog(), HasSubstr("not a database"));
}

TEST_F(ServerLifecycleTest, AnUnwritableDatabasePathExitsWithOneLineNotACrash) {
  // A regular file where the database's directory should be.
  { std::ofstream file(dir_ + "/file"); }
  // The test keeps the server's log (named after the first --db) beside.
  ServerProcess server(METAADAPT_SERVER_BINARY, Db("logs"),
                       {"--db=" + dir_ + "/file/db.sqlite"});
  ExpectRefusedAtStart(server, "db: cannot create directory");
  // A directory where the database file should be.
  std::filesystem::create_directories(Db("a-directory"));
  ServerProcess on_a_directory(METAADAPT_SERVER_BINARY, Db("other"), {"--db=" + Db("a-directory")});
  ExpectRefusedAtStart(on_a_directory, "db");
}

TEST_F(ServerLifecycleTest, HelpListsEachBinarysOwnFlags) {
  // Abseil's --help listed only flags of a file named after the binary:
  // "No flags matched" for all three.
  const std::string server = Output(absl::StrCat(METAADAPT_SERVER_BINARY, " --help"));
  EXPECT_THAT(server, AllOf(HasSubstr("--db"), HasSubstr("--listen"), HasSubstr("--max_message_bytes"),
                            HasSubstr("--read_ahead_bytes"), Not(HasSubstr("No flags matched"))));
  // Abseil's own flags stay under --helpfull.
  EXPECT_THAT(server, Not(HasSubstr("--flagfile")));
  const std::string ctl = Output(absl::StrCat(METAADAPT_CTL_BINARY, " --help"));
  EXPECT_THAT(ctl, AllOf(HasSubstr("--server"), Not(HasSubstr("No flags matched"))));
#ifdef METAADAPT_SIM_BINARY
  const std::string sim = Output(absl::StrCat(METAADAPT_SIM_BINARY, " --help"));
  EXPECT_THAT(sim, AllOf(HasSubstr("--episodes"), HasSubstr("--seed"), Not(HasSubstr("No flags matched"))));
#endif
}

TEST_F(ServerLifecycleTest, HealthAnswersForEachServiceAndTurnsNotServingAtShutdown) {
  ServerProcess server(METAADAPT_SERVER_BINARY, Db());
  ASSERT_OK(server.Start());
  auto channel = grpc::CreateChannel(server.address(), grpc::InsecureChannelCredentials());
  auto health = grpc::health::v1::Health::NewStub(channel);
  auto check = [&](const std::string& service, grpc::health::v1::HealthCheckResponse* response) {
    grpc::ClientContext context;
    context.set_deadline(In(10));
    grpc::health::v1::HealthCheckRequest request;
    request.set_service(service);
    return health->Check(&context, request, response);
  };
  for (const std::string service : {"", "metaadapt.v1.DemonstrationService",
                                    "metaadapt.v1.TrainingService", "metaadapt.v1.ModelService"}) {
    grpc::health::v1::HealthCheckResponse response;
    const grpc::Status status = check(service, &response);
    ASSERT_TRUE(status.ok()) << "'" << service << "': " << status.error_message();
    EXPECT_EQ(response.status(), grpc::health::v1::HealthCheckResponse::SERVING) << service;
  }
  grpc::health::v1::HealthCheckResponse unknown;
  EXPECT_EQ(check("metaadapt.v1.NoSuchService", &unknown).error_code(), grpc::StatusCode::NOT_FOUND);

  // A watcher of one service sees it turn NOT_SERVING when shutdown begins.
  grpc::ClientContext watch_context;
  watch_context.set_deadline(In(30));
  grpc::health::v1::HealthCheckRequest watch_request;
  watch_request.set_service("metaadapt.v1.DemonstrationService");
  auto watch = health->Watch(&watch_context, watch_request);
  grpc::health::v1::HealthCheckResponse seen;
  ASSERT_TRUE(watch->Read(&seen));
  EXPECT_EQ(seen.status(), grpc::health::v1::HealthCheckResponse::SERVING);
  std::thread stop([&server] { (void)server.Stop(); });
  bool saw_not_serving = false;
  while (watch->Read(&seen)) {
    if (seen.status() == grpc::health::v1::HealthCheckResponse::NOT_SERVING) {
      saw_not_serving = true;
      break;
    }
  }
  watch_context.TryCancel();
  stop.join();
  EXPECT_TRUE(saw_not_serving);
  EXPECT_EQ(server.exit_status(), 0);
}

TEST_F(ServerLifecycleTest, TheStartupLineNamesTheHostAndAPlaintextListenerOffLoopbackWarns) {
  ServerProcess loopback(METAADAPT_SERVER_BINARY, Db("a.sqlite"));  // --insecure
  ASSERT_OK(loopback.Start());
  EXPECT_THAT(loopback.ReadLog(),
              AllOf(HasSubstr(absl::StrCat("listening on 127.0.0.1:", loopback.port(), " (port ",
                                           loopback.port(), ", plaintext")),
                    Not(HasSubstr("listening in plaintext"))));
  // All interfaces, forced: bound, never connected to from anywhere but
  // loopback.
  ServerProcess everywhere(METAADAPT_SERVER_BINARY, Db("b.sqlite"),
                           {"--listen=0.0.0.0:0", "--insecure_allow_remote"});
  ASSERT_OK(everywhere.Start());
  EXPECT_THAT(everywhere.ReadLog(),
              AllOf(HasSubstr(absl::StrCat("listening on 0.0.0.0:", everywhere.port())),
                    HasSubstr("listening in plaintext on 0.0.0.0:")));
}

// Plaintext only when asked for, and off loopback only when forced: flag
// errors exit with status 2 and one line naming the flag.
TEST_F(ServerLifecycleTest, PlaintextNeedsInsecureAndOffLoopbackAlsoItsForcingFlag) {
  const std::vector<std::pair<std::vector<std::string>, std::string>> cases = {
      {{"--tls_key=/nonexistent"}, "--tls_cert: --tls_cert and --tls_key go together"},
      {{"--insecure", "--listen=0.0.0.0:0"}, "--insecure: plaintext only on a loopback address"},
      {{"--insecure", "--tls_client_ca=/x"}, "--tls_client_ca: mutual TLS needs"},
  };
  for (size_t i = 0; i < cases.size(); ++i) {
    ServerProcess server(METAADAPT_SERVER_BINARY, Db(absl::StrCat("flags-", i)), cases[i].first);
    ASSERT_FALSE(server.Start().ok()) << server.ReadLog();
    EXPECT_EQ(server.exit_status(), 2) << server.ReadLog();
    const std::vector<std::string> lines = RefusalLines(server.ReadLog());
    ASSERT_EQ(lines.size(), 1u) << server.ReadLog();
    EXPECT_THAT(lines[0], HasSubstr(cases[i].second));
  }
  // Neither TLS nor --insecure: the binary itself, without the test's default.
  const std::string out = Output(absl::StrCat("{ ", METAADAPT_SERVER_BINARY, " --listen=127.0.0.1:0 --db=",
                                              Db("none"), " 2>&1; echo exit=$?; }"));
  EXPECT_THAT(out, AllOf(HasSubstr("metaadapt-server: --tls_cert: no TLS certificate given"),
                         HasSubstr("exit=2")));
}

TEST_F(ServerLifecycleTest, StepsPerTransactionCountsOnlyTransactionsThatWroteSteps) {
  ServerProcess server(METAADAPT_SERVER_BINARY, Db());
  ASSERT_OK(server.Start());
  auto stub = MakeStub(server.address());
  ASSERT_TRUE(CreateTask(*stub, "train-a", v1::SPLIT_TRAIN).ok());
  // Each step alone in its transaction (its ack awaited), with a resume
  // query between steps: an empty barrier transaction each, which the
  // figure counted (0.42 steps per transaction after 5 steps).
  grpc::ClientContext context;
  context.set_deadline(In(30));
  auto stream = stub->Record(&context);
  v1::RecordAck ack;
  ASSERT_TRUE(stream->Write(StartRequest("e", "train-a")));
  ASSERT_TRUE(stream->Read(&ack));
  for (int i = 0; i < 5; ++i) {
    ASSERT_TRUE(stream->Write(AsRequest(FeatureStep("e", i))));
    ASSERT_TRUE(stream->Read(&ack));
    ASSERT_EQ(ack.committed_steps(), i + 1);
    v1::RecordRequest query;
    query.mutable_query()->set_episode_id("e");
    ASSERT_TRUE(stream->Write(query));
    ASSERT_TRUE(stream->Read(&ack));
  }
  stream->WritesDone();
  while (stream->Read(&ack)) {
  }
  ASSERT_TRUE(stream->Finish().ok());

  grpc::ClientContext stats_context;
  v1::GetStatsResponse stats;
  ASSERT_TRUE(stub->GetStats(&stats_context, v1::GetStatsRequest(), &stats).ok());
  EXPECT_EQ(stats.committed_steps_since_start(), 5);
  EXPECT_EQ(stats.step_transactions_since_start(), 5);
  EXPECT_GT(stats.write_transactions_since_start(), 10);
  EXPECT_DOUBLE_EQ(stats.mean_steps_per_transaction(), 1.0);
}

TEST_F(ServerLifecycleTest, StalledReadersPinAFewFramesNotAChunkOfSixtyFour) {
  // 72 frames of 2.1 MB. ReadSteps buffered 64 steps whatever their size:
  // 134 MB per reader that stops reading, 400 MB for three.
  constexpr int kWidth = 1000, kHeight = 700, kSteps = 72;
  constexpr int64_t kFrameBytes = int64_t{kWidth} * kHeight * 3;
  {
    ServerProcess recorder(METAADAPT_SERVER_BINARY, Db());
    ASSERT_OK(recorder.Start());
    auto stub = MakeStub(recorder.address());
    ASSERT_TRUE(CreateTask(*stub, "train-a", v1::SPLIT_TRAIN).ok());
    std::vector<v1::RecordRequest> requests = {StartRequest("big", "train-a")};
    for (int i = 0; i < kSteps; ++i) requests.push_back(AsRequest(RawStep("big", i, kWidth, kHeight)));
    requests.push_back(EndRequest("big", kSteps));
    StreamResult r = RunStream(*stub, requests, 120);
    ASSERT_TRUE(r.status.ok()) << r.status.error_message();
    ASSERT_EQ(CommittedSteps(r.acks, "big"), kSteps);
  }
  // A fresh process, so that the memory recording used is not there to be
  // reused unseen.
  ServerProcess server(METAADAPT_SERVER_BINARY, Db());
  ASSERT_OK(server.Start());
  const int64_t before = ResidentBytes(server.pid());
  ASSERT_GT(before, 0);

  struct Reader {
    std::unique_ptr<v1::DemonstrationService::Stub> stub;
    grpc::ClientContext context;
    std::unique_ptr<grpc::ClientReader<v1::Step>> stream;
  };
  std::vector<std::unique_ptr<Reader>> readers;
  for (int i = 0; i < 3; ++i) {
    auto reader = std::make_unique<Reader>();
    reader->stub = MakeStub(server.address());
    reader->context.set_deadline(In(60));
    v1::ReadStepsRequest request;
    request.set_episode_id("big");
    reader->stream = reader->stub->ReadSteps(&reader->context, request);
    v1::Step first;
    ASSERT_TRUE(reader->stream->Read(&first));
    ASSERT_EQ(first.index(), 0);
    readers.push_back(std::move(reader));
  }
  // The readers stop reading; give the server time to fill what it reads
  // ahead, and take the largest footprint seen.
  int64_t peak = before;
  for (int i = 0; i < 30; ++i) {
    std::this_thread::sleep_for(std::chrono::milliseconds(100));
    peak = std::max(peak, ResidentBytes(server.pid()));
  }
  const int64_t grown = peak - before;
  std::printf("3 stalled readers of %lld-byte frames: server RSS grew by %.1f MiB\n",
              static_cast<long long>(kFrameBytes), grown / double(1 << 20));
  // 8 MiB of read-ahead per stream (3 frames) plus the frame in gRPC's
  // hands: about 40 MB for three readers; the bound leaves room for
  // allocator slack, far below the 400 MB of a 64-step chunk.
  EXPECT_LT(grown, 128 << 20) << "grew by " << grown / (1 << 20) << " MiB for 3 stalled readers of "
                              << kFrameBytes << "-byte frames";
  for (auto& reader : readers) reader->context.TryCancel();
  for (auto& reader : readers) (void)reader->stream->Finish();
  // A reader that keeps reading still gets every step, in order.
  grpc::Status status;
  auto channel = client::ConnectToServer(server.address());
  ASSERT_OK(channel.status());
  std::vector<v1::Step> all = ReadAll(*v1::DemonstrationService::NewStub(*channel), "big", &status);
  ASSERT_TRUE(status.ok()) << status.error_message();
  ASSERT_EQ(all.size(), static_cast<size_t>(kSteps));
  for (int i = 0; i < kSteps; ++i) EXPECT_EQ(all[i].index(), i);
  EXPECT_EQ(all.back().observation().image().data(),
            RawStep("big", kSteps - 1, kWidth, kHeight).observation().image().data());
}

TEST_F(ServerLifecycleTest, AFrameNearTheServersLimitReadsBackThroughAChannelSizedFromGetServerInfo) {
  ServerProcess server(METAADAPT_SERVER_BINARY, Db());  // --max_message_bytes: 16 MiB
  ASSERT_OK(server.Start());
  ASSERT_OK_AND_ASSIGN(v1::ServerInfo info, client::GetServerInfo(server.address()));
  EXPECT_EQ(info.max_message_bytes(), 16 << 20);
  EXPECT_EQ(info.read_ahead_bytes(), 8 << 20);
  EXPECT_GT(info.server_start_time().seconds(), 0);

  auto stub = MakeStub(server.address());
  ASSERT_TRUE(CreateTask(*stub, "train-a", v1::SPLIT_TRAIN).ok());
  const v1::Step frame = RawStep("large", 0, 2000, 2000);  // 12 MB
  StreamResult r = RunStream(*stub, {StartRequest("large", "train-a"), AsRequest(frame),
                                     EndRequest("large", 1)});
  ASSERT_TRUE(r.status.ok()) << r.status.error_message();

  // A client left at gRPC's default 4 MiB receive limit cannot read it...
  grpc::Status status;
  EXPECT_TRUE(ReadAll(*stub, "large", &status).empty());
  EXPECT_EQ(status.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED) << status.error_message();
  // ...one sized from the server's advertised limit can, byte for byte.
  ASSERT_OK_AND_ASSIGN(std::shared_ptr<grpc::Channel> channel, client::ConnectToServer(server.address()));
  std::vector<v1::Step> steps = ReadAll(*v1::DemonstrationService::NewStub(channel), "large", &status);
  ASSERT_TRUE(status.ok()) << status.error_message();
  ASSERT_EQ(steps.size(), 1u);
  EXPECT_EQ(steps[0].observation().image().data(), frame.observation().image().data());
}

TEST_F(ServerLifecycleTest, ConnectToServerNamesATargetThatDoesNotAnswer) {
  // A port nothing listens on: bound and released here.
  ServerProcess server(METAADAPT_SERVER_BINARY, Db());
  ASSERT_OK(server.Start());
  const std::string address = server.address();
  ASSERT_OK(server.Stop().status());
  client::ChannelOptions options;
  options.timeout = absl::Seconds(1);
  absl::StatusOr<std::shared_ptr<grpc::Channel>> channel = client::ConnectToServer(address, options);
  EXPECT_THAT(channel.status(), StatusIs(absl::StatusCode::kDeadlineExceeded,
                                         HasSubstr("GetServerInfo from " + address)));
}

}  // namespace
}  // namespace metaadapt::testing
