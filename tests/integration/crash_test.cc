// Crash safety under concurrent ingest: three clients record without pause
// through a loopback proxy while the server is SIGKILLed at random moments,
// 20 times, and restarted on the same file each time (the proxy follows it
// to its new port). After every restart, every step any client had seen
// acknowledged before the kill is there; at the end every step is stored
// exactly once, byte for byte, and PRAGMA integrity_check is ok. The
// documented long run is the same test with METAADAPT_CRASH_KILLS=200.
// Also a kill in the middle of an Adapt and of a TrainWorldModel job.
#include <atomic>
#include <cstdlib>
#include <filesystem>
#include <random>
#include <thread>

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include <google/protobuf/util/message_differencer.h>

#include "absl/strings/str_cat.h"
#include "absl/synchronization/mutex.h"
#include "client/lib/recorder.h"
#include "client/lib/synthetic.h"
#include "metaadapt/v1/model.grpc.pb.h"
#include "metaadapt/v1/training.grpc.pb.h"
#include "common/sqlite/sqlite.h"
#include "tests/integration/integration_util.h"
#include "tests/testing/server_process.h"
#include "tests/testing/status_matchers.h"
#include "tests/testing/tcp_proxy.h"

namespace metaadapt::testing {
namespace {

using ::google::protobuf::util::MessageDifferencer;

constexpr int kClients = 3;

struct Client {
  std::string episode;
  std::unique_ptr<client::Recorder> recorder;
  std::thread thread;
  absl::Mutex mu;
  std::vector<v1::Step> sent ABSL_GUARDED_BY(mu);
};

int Kills() {
  const char* env = std::getenv("METAADAPT_CRASH_KILLS");
  return env != nullptr && std::atoi(env) > 0 ? std::atoi(env) : 20;
}

TEST(CrashTest, AcknowledgedStepsSurviveRepeatedKillsDuringConcurrentIngest) {
  const std::string dir = MakeTempDir("metaadapt-crash");
  const std::string db = dir + "/db.sqlite";
  auto server = std::make_unique<ServerProcess>(METAADAPT_SERVER_BINARY, db);
  ASSERT_OK(server->Start());
  ASSERT_TRUE(CreateTask(*MakeStub(server->address()), "train", v1::SPLIT_TRAIN).ok());
  ASSERT_OK_AND_ASSIGN(auto proxy, TcpProxy::Start(server->port()));

  std::atomic<bool> stop{false};
  std::vector<std::unique_ptr<Client>> clients;
  for (int c = 0; c < kClients; ++c) {
    auto client = std::make_unique<Client>();
    client->episode = absl::StrCat("client-", c);
    client::RecorderOptions options;
    options.target = proxy->address();
    options.reconnect_deadline = absl::Seconds(120);
    options.max_unacked = 2048;
    client->recorder = client::Recorder::Create(options).value();
    ASSERT_OK(client->recorder->StartEpisode(StartRequest(client->episode, "train").start()));
    Client* self = client.get();
    client->thread = std::thread([self, &stop, c] {
      for (int64_t i = 0; !stop && i < 1'000'000; ++i) {
        v1::Step step = FeatureStep(self->episode, i, 16);
        step.set_agent_action(static_cast<int32_t>((i * 7 + c) % 5));
        {
          absl::MutexLock lock(&self->mu);
          self->sent.push_back(step);
        }
        if (!self->recorder->AddStep(std::move(step)).ok()) return;
        if (i % 20 == 19) std::this_thread::sleep_for(std::chrono::milliseconds(1));
      }
    });
    clients.push_back(std::move(client));
  }

  std::mt19937 rng(2026);
  std::uniform_int_distribution<int> pause_ms(50, 400);
  const int kills = Kills();
  for (int k = 0; k < kills; ++k) {
    std::this_thread::sleep_for(std::chrono::milliseconds(pause_ms(rng)));
    // What each client has seen acknowledged before the kill.
    std::vector<int64_t> acked;
    for (auto& client : clients) acked.push_back(client->recorder->Progress(client->episode).committed_steps);
    server->Kill();
    server = std::make_unique<ServerProcess>(METAADAPT_SERVER_BINARY, db);
    SCOPED_TRACE(absl::StrCat("restart ", k));
    ASSERT_OK(server->Start());
    proxy->SetTarget(server->port());
    auto stub = MakeStub(server->address());
    for (int c = 0; c < kClients; ++c) {
      grpc::ClientContext context;
      v1::GetEpisodeRequest request;
      request.set_episode_id(clients[c]->episode);
      v1::GetEpisodeResponse response;
      const grpc::Status status = stub->GetEpisode(&context, request, &response);
      if (acked[c] == 0 && status.error_code() == grpc::StatusCode::NOT_FOUND) continue;
      ASSERT_TRUE(status.ok()) << status.error_message();
      ASSERT_GE(response.episode().step_count(), acked[c])
          << "kill " << k << ": client " << c << " had seen " << acked[c] << " acknowledged";
    }
    proxy->CutAll();  // connections to the dead server's port, if any linger
  }
  stop = true;
  for (auto& client : clients) {
    client->thread.join();
    // Each client rode through the kills on reconnects (backoff may let a
    // few kills pass between two of its attempts).
    EXPECT_GE(client->recorder->reconnects(), 1) << client->episode;
    ASSERT_OK(client->recorder->EndEpisode(client->episode));
    ASSERT_OK(client->recorder->Close(absl::Seconds(120)));
  }
  auto stub = MakeStub(server->address());
  int64_t total = 0;
  for (auto& client : clients) {
    absl::MutexLock lock(&client->mu);
    grpc::Status status;
    const std::vector<v1::Step> stored = ReadAll(*stub, client->episode, &status);
    ASSERT_TRUE(status.ok()) << status.error_message();
    ASSERT_EQ(stored.size(), client->sent.size()) << client->episode;
    for (size_t i = 0; i < stored.size(); ++i) {
      ASSERT_TRUE(MessageDifferencer::Equals(stored[i], client->sent[i])) << client->episode << " step " << i;
    }
    total += static_cast<int64_t>(stored.size());
  }
  EXPECT_GT(total, 1000) << "the clients recorded through the kills";
  ASSERT_OK_AND_ASSIGN(int code, server->Stop());
  EXPECT_EQ(code, 0);
  storage::OpenOptions read_only;
  read_only.read_only = true;
  {
    ASSERT_OK_AND_ASSIGN(std::unique_ptr<storage::Database> file, storage::Database::Open(db, read_only));
    ASSERT_OK_AND_ASSIGN(storage::StatementLease check, file->Prepare("PRAGMA integrity_check"));
    ASSERT_OK_AND_ASSIGN(bool row, check->Step());
    ASSERT_TRUE(row);
    EXPECT_EQ(check->ColumnText(0), "ok");
  }
  std::filesystem::remove_all(dir);
}

// The first progress report of a job with an iteration (bounded: 30 s).
bool AwaitRunning(v1::TrainingService::Stub& training, const std::string& job_id) {
  grpc::ClientContext context;
  context.set_deadline(In(30));
  v1::WatchJobRequest request;
  request.set_job_id(job_id);
  auto reader = training.WatchJob(&context, request);
  v1::JobProgress progress;
  while (reader->Read(&progress)) {
    if (progress.state() == v1::JOB_STATE_RUNNING && progress.iteration() > 0) {
      context.TryCancel();
      (void)reader->Finish();
      return true;
    }
  }
  (void)reader->Finish();
  return false;
}

// A job's id from the first message of the stream that starts it.
template <typename Reader>
std::string FirstJobId(Reader& reader) {
  v1::JobProgress progress;
  return reader->Read(&progress) ? progress.job_id() : "";
}

v1::Job FindJob(v1::TrainingService::Stub& training, const std::string& job_id) {
  grpc::ClientContext context;
  v1::GetJobRequest request;
  request.set_job_id(job_id);
  v1::Job job;
  EXPECT_TRUE(training.GetJob(&context, request, &job).ok());
  return job;
}

// SIGKILL in the middle of an Adapt job and of a TrainWorldModel job: after
// the restart the job is listed as FAILED (interrupted), nothing half-made
// was published, what was published before is intact, and the same job
// runs to the end on the restarted server.
TEST(CrashTest, AKillDuringAJobPublishesNothingAndKeepsWhatWasPublished) {
  const std::string dir = MakeTempDir("metaadapt-crash-jobs");
  const std::string db = dir + "/db.sqlite";
  auto server = std::make_unique<ServerProcess>(METAADAPT_SERVER_BINARY, db);
  ASSERT_OK(server->Start());
  {
    auto demos = MakeStub(server->address());
    ASSERT_TRUE(CreateTask(*demos, "train", v1::SPLIT_TRAIN).ok());
    ASSERT_TRUE(CreateTask(*demos, "test", v1::SPLIT_TEST).ok());
    ASSERT_TRUE(CreateTask(*demos, "frames", v1::SPLIT_TRAIN).ok());
    std::vector<v1::RecordRequest> train = {StartRequest("tr", "train")}, test = {StartRequest("te", "test")},
                                   frames = {StartRequest("fr", "frames")};
    for (int i = 0; i < 60; ++i) train.push_back(AsRequest(FeatureStep("tr", i)));
    for (int i = 0; i < 12; ++i) test.push_back(AsRequest(FeatureStep("te", i)));
    for (int i = 0; i < 40; ++i) frames.push_back(AsRequest(client::SyntheticPngStep("fr", 2, i)));
    train.push_back(EndRequest("tr", 60));
    test.push_back(EndRequest("te", 12));
    frames.push_back(EndRequest("fr", 40));
    for (const auto* requests : {&train, &test, &frames}) {
      const StreamResult result = RunStream(*demos, *requests);
      ASSERT_TRUE(result.status.ok()) << result.status.error_message();
    }
  }
  auto channel = grpc::CreateChannel(server->address(), grpc::InsecureChannelCredentials());
  auto training = v1::TrainingService::NewStub(channel);
  auto models = v1::ModelService::NewStub(channel);
  {
    grpc::ClientContext context;
    v1::TrainPolicyRequest request;
    request.add_train_tasks("train");
    request.mutable_parameters()->set_steps(50);
    auto reader = training->TrainPolicy(&context, request);
    ASSERT_TRUE(Drain(reader).status.ok());
  }
  // A new server process on the same file, and stubs to it.
  auto restart = [&] {
    server = std::make_unique<ServerProcess>(METAADAPT_SERVER_BINARY, db);
    ASSERT_OK(server->Start());
    channel = grpc::CreateChannel(server->address(), grpc::InsecureChannelCredentials());
    training = v1::TrainingService::NewStub(channel);
    models = v1::ModelService::NewStub(channel);
  };
  auto policy = [&](const std::string& task) {
    grpc::ClientContext context;
    v1::GetPolicyRequest request;
    request.set_task(task);
    v1::Policy p;
    const grpc::Status status = models->GetPolicy(&context, request, &p);
    return std::make_pair(status, p);
  };
  const v1::Policy theta = policy("").second;
  ASSERT_EQ(theta.version(), 1);

  // 1. Adapt, killed mid-run.
  std::string adapt_id;
  {
    grpc::ClientContext context;
    v1::AdaptRequest request;
    request.set_test_task("test");
    request.add_train_tasks("train");
    request.mutable_parameters()->set_iterations(10'000'000);
    auto reader = training->Adapt(&context, request);
    adapt_id = FirstJobId(reader);
    ASSERT_FALSE(adapt_id.empty());
    ASSERT_TRUE(AwaitRunning(*training, adapt_id));
    server->Kill();
    context.TryCancel();
    (void)reader->Finish();
  }
  ASSERT_NO_FATAL_FAILURE(restart());
  EXPECT_EQ(FindJob(*training, adapt_id).state(), v1::JOB_STATE_FAILED);
  EXPECT_EQ(policy("test").first.error_code(), grpc::StatusCode::NOT_FOUND) << "nothing half-adapted was published";
  const auto [theta_status, theta_after] = policy("");
  ASSERT_TRUE(theta_status.ok());
  EXPECT_TRUE(google::protobuf::util::MessageDifferencer::Equals(theta_after, theta)) << "theta* intact";
  {
    grpc::ClientContext context;
    v1::AdaptRequest request;
    request.set_test_task("test");
    request.add_train_tasks("train");
    request.mutable_parameters()->set_iterations(20);
    auto reader = training->Adapt(&context, request);
    const JobStream job = Drain(reader);
    ASSERT_TRUE(job.status.ok()) << job.status.error_message();
    EXPECT_EQ(job.last().policy_version(), 1);
  }

  // 2. TrainWorldModel, killed mid-run: no world model is published.
  std::string world_model_id;
  {
    grpc::ClientContext context;
    v1::TrainWorldModelRequest request;
    request.add_tasks("frames");
    *request.mutable_parameters() = TinyWorldModelParameters();
    request.mutable_parameters()->set_vae_epochs(10000);  // the most it takes: minutes
    auto reader = training->TrainWorldModel(&context, request);
    world_model_id = FirstJobId(reader);
    ASSERT_FALSE(world_model_id.empty());
    ASSERT_TRUE(AwaitRunning(*training, world_model_id));
    server->Kill();
    context.TryCancel();
    (void)reader->Finish();
  }
  ASSERT_NO_FATAL_FAILURE(restart());
  EXPECT_EQ(FindJob(*training, world_model_id).state(), v1::JOB_STATE_FAILED);
  {
    grpc::ClientContext context;
    v1::ListWorldModelsResponse list;
    ASSERT_TRUE(models->ListWorldModels(&context, v1::ListWorldModelsRequest(), &list).ok());
    EXPECT_EQ(list.world_models_size(), 0) << "nothing half-trained was published";
  }
  EXPECT_EQ(policy("test").second.version(), 1) << "the adapted policy survives the second kill";
  {
    grpc::ClientContext context;
    v1::TrainWorldModelRequest request;
    request.add_tasks("frames");
    *request.mutable_parameters() = TinyWorldModelParameters();
    auto reader = training->TrainWorldModel(&context, request);
    const JobStream job = Drain(reader);
    ASSERT_TRUE(job.status.ok()) << job.status.error_message();
  }
  ASSERT_OK_AND_ASSIGN(int code, server->Stop());
  EXPECT_EQ(code, 0);
  std::filesystem::remove_all(dir);
}

}  // namespace
}  // namespace metaadapt::testing
