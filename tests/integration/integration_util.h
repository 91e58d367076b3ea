// Helpers for integration tests against the real metaadapt-server process.
#ifndef METAADAPT_TESTS_INTEGRATION_INTEGRATION_UTIL_H_
#define METAADAPT_TESTS_INTEGRATION_INTEGRATION_UTIL_H_

#include <cstdio>
#include <filesystem>
#include <memory>
#include <string>
#include <vector>

#include <gtest/gtest.h>
#include <grpcpp/grpcpp.h>

#include "metaadapt/v1/demonstration.grpc.pb.h"
#include "metaadapt/v1/model.grpc.pb.h"
#include "metaadapt/v1/training.grpc.pb.h"
#include "metaadapt/v1/world_model.pb.h"
#include "tests/testing/server_process.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::testing {

inline std::unique_ptr<v1::DemonstrationService::Stub> MakeStub(const std::string& address) {
  return v1::DemonstrationService::NewStub(
      grpc::CreateChannel(address, grpc::InsecureChannelCredentials()));
}

// What a shell command printed on stdout (add 2>&1 to see stderr too).
inline std::string CommandOutput(const std::string& command) {
  std::string out;
  FILE* pipe = ::popen(command.c_str(), "r");
  char buffer[4096];
  size_t n = 0;
  while (pipe != nullptr && (n = std::fread(buffer, 1, sizeof(buffer), pipe)) > 0) out.append(buffer, n);
  if (pipe != nullptr) ::pclose(pipe);
  return out;
}

inline std::chrono::system_clock::time_point In(int seconds) {
  return std::chrono::system_clock::now() + std::chrono::seconds(seconds);
}

inline grpc::Status CreateTask(v1::DemonstrationService::Stub& stub, const std::string& name,
                               v1::Split split, int action_count = 5) {
  grpc::ClientContext context;
  context.set_deadline(In(10));
  v1::CreateTaskRequest request;
  request.mutable_task()->set_name(name);
  request.mutable_task()->set_split(split);
  request.mutable_task()->set_action_count(action_count);
  v1::Task task;
  return stub.CreateTask(&context, request, &task);
}

inline v1::RecordRequest StartRequest(const std::string& episode, const std::string& task,
                                      int trial = 0) {
  v1::RecordRequest r;
  r.mutable_start()->set_episode_id(episode);
  r.mutable_start()->set_task(task);
  r.mutable_start()->set_trial(trial);
  r.mutable_start()->set_source(v1::SOURCE_EXPERT);
  return r;
}

inline v1::Step FeatureStep(const std::string& episode, int64_t index, int dim = 8) {
  v1::Step step;
  step.set_episode_id(episode);
  step.set_index(index);
  step.set_timestamp_ns(1000 + index);
  for (int i = 0; i < dim; ++i) {
    step.mutable_observation()->mutable_features()->add_values(0.25f * i + 0.001f * index);
  }
  step.set_expert_action(static_cast<int32_t>(index % 5));
  return step;
}

inline v1::RecordRequest AsRequest(v1::Step step) {
  v1::RecordRequest r;
  *r.mutable_step() = std::move(step);
  return r;
}

inline v1::RecordRequest EndRequest(const std::string& episode, int64_t steps) {
  v1::RecordRequest r;
  r.mutable_end()->set_episode_id(episode);
  r.mutable_end()->set_step_count(steps);
  return r;
}

// Sends `requests` on one Record stream, half-closes, reads every ack and
// returns the final status.
struct StreamResult {
  grpc::Status status;
  std::vector<v1::RecordAck> acks;
};
inline StreamResult RunStream(v1::DemonstrationService::Stub& stub,
                              const std::vector<v1::RecordRequest>& requests, int deadline_s = 30) {
  grpc::ClientContext context;
  context.set_deadline(In(deadline_s));
  auto stream = stub.Record(&context);
  for (const v1::RecordRequest& r : requests) {
    if (!stream->Write(r)) break;
  }
  stream->WritesDone();
  StreamResult result;
  v1::RecordAck ack;
  while (stream->Read(&ack)) result.acks.push_back(ack);
  result.status = stream->Finish();
  return result;
}

inline std::vector<v1::Step> ReadAll(v1::DemonstrationService::Stub& stub, const std::string& episode,
                                     grpc::Status* status = nullptr) {
  grpc::ClientContext context;
  context.set_deadline(In(30));
  v1::ReadStepsRequest request;
  request.set_episode_id(episode);
  auto reader = stub.ReadSteps(&context, request);
  std::vector<v1::Step> steps;
  v1::Step step;
  while (reader->Read(&step)) steps.push_back(step);
  grpc::Status s = reader->Finish();
  if (status != nullptr) *status = s;
  return steps;
}

inline int64_t CommittedSteps(const std::vector<v1::RecordAck>& acks, const std::string& episode) {
  int64_t n = 0;
  for (const auto& a : acks) {
    if (a.episode_id() == episode) n = std::max(n, a.committed_steps());
  }
  return n;
}

// A job's progress stream read to its end (TrainPolicy, Adapt,
// TrainWorldModel, WatchJob), and the status it ended with.
struct JobStream {
  grpc::Status status;
  std::vector<v1::JobProgress> progress;
  v1::JobProgress last() const { return progress.empty() ? v1::JobProgress() : progress.back(); }
};

template <typename Reader>
JobStream Drain(Reader& reader) {
  JobStream r;
  v1::JobProgress p;
  while (reader->Read(&p)) r.progress.push_back(p);
  r.status = reader->Finish();
  return r;
}

// Tiny world-model sizes: TrainWorldModel finishes in about a second on
// one core.
inline v1::WorldModelParameters TinyWorldModelParameters() {
  v1::WorldModelParameters p;
  p.set_latent(4);
  for (int c : {4, 8, 8, 8}) p.add_encoder_channels(c);
  p.set_decoder_dense(8);
  for (int c : {8, 8, 4, 3}) p.add_decoder_channels(c);
  p.set_hidden(8);
  p.set_components(2);
  p.set_vae_epochs(2);
  p.set_vae_batch_size(16);
  p.set_vae_learning_rate(1e-3f);
  p.set_mdn_epochs(2);
  p.set_mdn_batch_size(4);
  p.set_bptt_steps(16);
  return p;
}

// A real metaadapt-server process on 127.0.0.1 (port 0) with a SQLite file
// in a fresh temporary folder, and one channel with a stub per service; the
// server is stopped and the folder removed after each test. Subclasses
// pass the folder's prefix and extra server flags to the constructor.
class LiveServerTest : public ::testing::Test {
 protected:
  explicit LiveServerTest(std::string prefix, std::vector<std::string> flags = {})
      : prefix_(std::move(prefix)), flags_(std::move(flags)) {}

  void SetUp() override {
    dir_ = MakeTempDir(prefix_);
    ASSERT_FALSE(dir_.empty());
    StartServer();
  }
  void TearDown() override {
    server_.reset();
    std::filesystem::remove_all(dir_);
  }

  // A new server process on the same file (the old one, if any, is killed
  // first if still running).
  void StartServer() {
    server_ = std::make_unique<ServerProcess>(METAADAPT_SERVER_BINARY, db_path(), flags_);
    ASSERT_OK(server_->Start());
    Connect();
  }
  // Stops the server gracefully (expecting exit code 0), starts it again on
  // the same file and reconnects.
  void Restart() {
    ASSERT_OK_AND_ASSIGN(int code, server_->Stop());
    ASSERT_EQ(code, 0) << server_->ReadLog();
    ASSERT_OK(server_->Start());
    Connect();
  }
  void Connect() {
    channel_ = grpc::CreateChannel(server_->address(), grpc::InsecureChannelCredentials());
    demos_ = v1::DemonstrationService::NewStub(channel_);
    training_ = v1::TrainingService::NewStub(channel_);
    models_ = v1::ModelService::NewStub(channel_);
  }
  std::string db_path() const { return dir_ + "/db.sqlite"; }

  std::string dir_;
  std::unique_ptr<ServerProcess> server_;
  std::shared_ptr<grpc::Channel> channel_;
  std::unique_ptr<v1::DemonstrationService::Stub> demos_;
  std::unique_ptr<v1::TrainingService::Stub> training_;
  std::unique_ptr<v1::ModelService::Stub> models_;

 private:
  const std::string prefix_;
  const std::vector<std::string> flags_;
};

}  // namespace metaadapt::testing

#endif  // METAADAPT_TESTS_INTEGRATION_INTEGRATION_UTIL_H_
