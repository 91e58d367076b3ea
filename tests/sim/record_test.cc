// A simulator trial recorded through a real metaadapt-server (127.0.0.1,
// port 0, temporary SQLite file) and read back: every step's labels and
// flags, every pixel of every observation, and every override event.
#include "client/sim/record.h"

#include <algorithm>
#include <filesystem>
#include <sstream>

#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <grpcpp/grpcpp.h>

#include "client/sim/cli.h"
#include "client/sim/drivers.h"
#include "client/sim/tasks.h"
#include "common/observation.h"
#include "tests/testing/server_process.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::sim {
namespace {

class SimRecordTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = testing::MakeTempDir("metaadapt-sim-record");
    server_ = std::make_unique<testing::ServerProcess>(METAADAPT_SERVER_BINARY, dir_ + "/db.sqlite");
    ASSERT_OK(server_->Start());
    stub_ = v1::DemonstrationService::NewStub(
        grpc::CreateChannel(server_->address(), grpc::InsecureChannelCredentials()));
  }
  void TearDown() override {
    server_.reset();
    std::filesystem::remove_all(dir_);
  }
  std::string dir_;
  std::unique_ptr<testing::ServerProcess> server_;
  std::unique_ptr<v1::DemonstrationService::Stub> stub_;
};

TEST_F(SimRecordTest, SupervisedTrialReadsBackWithLabelsPixelsAndOverrides) {
  ASSERT_OK_AND_ASSIGN(std::vector<TaskSpec> tasks, LoadTaskFile(DefaultTasksPath()));
  ASSERT_OK_AND_ASSIGN(TaskSpec task, FindTask(tasks, "snow"));  // a test task: noisy frames
  ASSERT_OK(EnsureServerTask(*stub_, task));
  ASSERT_OK(EnsureServerTask(*stub_, task));  // idempotent

  client::RecorderOptions options;
  options.target = server_->address();
  ASSERT_OK_AND_ASSIGN(auto recorder, client::Recorder::Create(options));
  ServerSinkOptions sink_options;
  sink_options.source = v1::SOURCE_AGENT;
  sink_options.trial = 2;
  ServerSink server_sink(recorder.get(), sink_options);
  CollectingSink local(/*keep_observations=*/true);
  TeeSink tee({&server_sink, &local});
  ASSERT_OK_AND_ASSIGN(auto driver, MakeDriver("scripted-bad", 3));
  ASSERT_OK_AND_ASSIGN(auto env, CarRacingEnv::Create(task));
  RolloutOptions ro;
  ASSERT_OK_AND_ASSIGN(EpisodeSummary summary, RunEpisode(*env, 11, *driver, &tee, ro));
  ASSERT_OK(recorder->Close(absl::Seconds(60)));
  ASSERT_GT(summary.overrides, 0) << "the scripted bad driver should need the expert";

  grpc::ClientContext context;
  v1::ReadStepsRequest request;
  request.set_episode_id(server_sink.episode_id());
  auto reader = stub_->ReadSteps(&context, request);
  std::vector<v1::Step> stored;
  v1::Step step;
  while (reader->Read(&step)) stored.push_back(step);
  ASSERT_TRUE(reader->Finish().ok());
  ASSERT_EQ(stored.size(), local.steps().size());
  int expert_steps = 0;
  for (size_t i = 0; i < stored.size(); ++i) {
    const CollectingSink::Step& want = local.steps()[i];
    ASSERT_EQ(stored[i].index(), want.index);
    ASSERT_EQ(stored[i].expert_action(), want.expert_action) << i;
    ASSERT_EQ(stored[i].agent_action(), want.agent_action) << i;
    ASSERT_EQ(stored[i].expert_in_control(), want.expert_in_control) << i;
    expert_steps += want.expert_in_control;
    ASSERT_OK_AND_ASSIGN(cv::Mat rgb, DecodeImageRgb(stored[i].observation().image()));
    ASSERT_EQ(rgb.rows, 64);
    ASSERT_EQ(cv::norm(rgb, want.observation, cv::NORM_INF), 0.0) << "pixels of step " << i;
  }
  EXPECT_EQ(expert_steps, summary.expert_steps);

  grpc::ClientContext episode_context;
  v1::GetEpisodeRequest get;
  get.set_episode_id(server_sink.episode_id());
  get.set_include_overrides(true);
  v1::GetEpisodeResponse episode;
  ASSERT_TRUE(stub_->GetEpisode(&episode_context, get, &episode).ok());
  EXPECT_TRUE(episode.episode().ended());
  EXPECT_EQ(episode.episode().trial(), 2);
  EXPECT_EQ(episode.episode().source(), v1::SOURCE_AGENT);
  ASSERT_EQ(episode.overrides_size(), static_cast<int>(local.overrides().size()));
  for (int i = 0; i < episode.overrides_size(); ++i) {
    EXPECT_EQ(episode.overrides(i).step_index(), local.overrides()[i].step_index);
    EXPECT_EQ(episode.overrides(i).reason(), local.overrides()[i].reason);
  }
}

// The episodes' seeds as the server stored them (the "seed" label), in
// episode-id order, for the ids starting with `prefix`.
std::vector<std::string> StoredSeeds(v1::DemonstrationService::Stub& stub, const std::string& prefix) {
  grpc::ClientContext context;
  v1::ListEpisodesRequest request;
  v1::ListEpisodesResponse response;
  EXPECT_TRUE(stub.ListEpisodes(&context, request, &response).ok());
  std::vector<std::pair<std::string, std::string>> found;
  for (const v1::Episode& e : response.episodes()) {
    if (e.episode_id().rfind(prefix, 0) == 0) found.emplace_back(e.episode_id(), e.labels().at("seed"));
  }
  std::sort(found.begin(), found.end());
  std::vector<std::string> seeds;
  for (const auto& [id, seed] : found) seeds.push_back(seed);
  return seeds;
}

TEST_F(SimRecordTest, RecordExpertRunsTheGivenSeedOrElseTheTasksOwn) {
  // --seed was ignored: every run took the task's demonstration seeds, so a
  // "second lap" with another --seed was the same lap.
  CliOptions options;
  options.server = server_->address();
  options.task = "classic";  // demonstration seeds 1, 2, 3, 4
  options.episodes = 2;
  options.max_steps = 15;
  options.progress_seconds = 0;
  std::ostringstream out, progress;
  options.seed = 500;
  options.seed_given = true;
  options.episode_prefix = "given-";
  ASSERT_OK(RunRecord(options, out, progress));
  EXPECT_THAT(StoredSeeds(*stub_, "given-"), ::testing::ElementsAre("500", "501"));
  options.seed_given = false;
  options.episode_prefix = "own-";
  ASSERT_OK(RunRecord(options, out, progress));
  EXPECT_THAT(StoredSeeds(*stub_, "own-"), ::testing::ElementsAre("1", "2"));
}

}  // namespace
}  // namespace metaadapt::sim
