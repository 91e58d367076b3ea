// The portable folder format (client/lib/dataset_folder.h) between two real
// servers: export from one, import into the other, export again gives the
// same bytes, and the steps read back equal the originals field for field;
// reruns resume and skip; a bad folder is refused, naming the file, line and
// field, before anything is written.
#include <filesystem>
#include <fstream>
#include <map>
#include <string>
#include <vector>

#include <google/protobuf/util/message_differencer.h>
#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <opencv2/imgcodecs.hpp>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_replace.h"
#include "client/lib/dataset_folder.h"
#include "client/lib/recorder.h"
#include "client/lib/synthetic.h"
#include "tests/integration/integration_util.h"
#include "tests/testing/server_process.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::testing {
namespace {

namespace fs = std::filesystem;
using ::google::protobuf::util::MessageDifferencer;
using ::testing::HasSubstr;

std::string Slurp(const fs::path& path) {
  std::ifstream in(path, std::ios::binary);
  return std::string((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
}
void Spit(const fs::path& path, const std::string& bytes) {
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  out << bytes;
}

// Every file under dir, relative path -> bytes.
std::map<std::string, std::string> Tree(const fs::path& dir) {
  std::map<std::string, std::string> out;
  for (const auto& entry : fs::recursive_directory_iterator(dir)) {
    if (entry.is_regular_file()) out[fs::relative(entry.path(), dir).string()] = Slurp(entry.path());
  }
  return out;
}

v1::Step JpegStep(const std::string& episode, int64_t index) {
  v1::Step step = client::SyntheticPngStep(episode, 7, index);
  cv::Mat rgb = cv::imdecode(cv::Mat(1, static_cast<int>(step.observation().image().data().size()), CV_8U,
                                     const_cast<char*>(step.observation().image().data().data())),
                             cv::IMREAD_COLOR);
  std::vector<uchar> jpeg;
  cv::imencode(".jpg", rgb, jpeg);
  step.mutable_observation()->mutable_image()->set_encoding(v1::IMAGE_ENCODING_JPEG);
  step.mutable_observation()->mutable_image()->set_data(std::string(jpeg.begin(), jpeg.end()));
  return step;
}

v1::Step RawStep(const std::string& episode, int64_t index) {
  v1::Step step;
  step.set_episode_id(episode);
  step.set_index(index);
  step.set_timestamp_ns(5'000'000'000 + index * 33'000'000);
  std::string pixels(16 * 8 * 3, '\0');
  for (size_t i = 0; i < pixels.size(); ++i) pixels[i] = static_cast<char>((i * 7 + index * 13) & 0xff);
  v1::EncodedImage* image = step.mutable_observation()->mutable_image();
  image->set_encoding(v1::IMAGE_ENCODING_RAW_RGB8);
  image->set_width(16);
  image->set_height(8);
  image->set_data(pixels);
  step.set_agent_action(static_cast<int32_t>(index % 3));
  return step;
}

class DatasetFolderTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = MakeTempDir("metaadapt-dataset");
    a_ = std::make_unique<ServerProcess>(METAADAPT_SERVER_BINARY, dir_ + "/a.db");
    b_ = std::make_unique<ServerProcess>(METAADAPT_SERVER_BINARY, dir_ + "/b.db");
    ASSERT_OK(a_->Start());
    ASSERT_OK(b_->Start());
    demos_a_ = MakeStub(a_->address());
    demos_b_ = MakeStub(b_->address());
  }
  void TearDown() override {
    a_.reset();
    b_.reset();
    fs::remove_all(dir_);
  }

  // On server A, task "cars" (TRAIN, labels) holds episodes of every kind:
  // PNG with labels, gaps in labelling, agent actions, overrides whose
  // reasons need quoting; JPEG; raw RGB8; feature vectors; one left open
  // with steps and one with none.
  void RecordMixedTask() {
    {
      grpc::ClientContext context;
      v1::CreateTaskRequest request;
      request.mutable_task()->set_name("cars");
      request.mutable_task()->set_split(v1::SPLIT_TRAIN);
      request.mutable_task()->set_action_count(5);
      (*request.mutable_task()->mutable_labels())["theme"] = "night";
      (*request.mutable_task()->mutable_labels())["simulator"] = "car-racing";
      v1::Task task;
      ASSERT_TRUE(demos_a_->CreateTask(&context, request, &task).ok());
    }
    client::RecorderOptions options;
    options.target = a_->address();
    ASSERT_OK_AND_ASSIGN(std::unique_ptr<client::Recorder> recorder, client::Recorder::Create(options));
    auto start = [&](const std::string& id, int trial, v1::Source source, int64_t version) {
      v1::EpisodeStart s = StartRequest(id, "cars", trial).start();
      s.set_source(source);
      s.set_policy_version(version);
      (*s.mutable_labels())["operator"] = "Zoë, \"night shift\"";
      ASSERT_OK(recorder->StartEpisode(s));
    };
    auto override_at = [&](const std::string& id, int64_t index, v1::OverrideEvent::Kind kind,
                           const std::string& reason) {
      v1::OverrideEvent e;
      e.set_episode_id(id);
      e.set_step_index(index);
      e.set_kind(kind);
      e.set_reason(reason);
      ASSERT_OK(recorder->AddOverride(e));
    };
    start("png-1", 1, v1::SOURCE_AGENT, 3);
    for (int i = 0; i < 40; ++i) {
      if (i == 10) override_at("png-1", 10, v1::OverrideEvent::KIND_START, "off_centreline, then \"grass\"");
      v1::Step step = client::SyntheticPngStep("png-1", 3, i);
      if (i % 7 == 3) step.clear_expert_action();
      step.set_agent_action(i % 5);
      step.set_expert_in_control(i >= 10 && i < 20);
      ASSERT_OK(recorder->AddStep(step));
      if (i == 19) override_at("png-1", 20, v1::OverrideEvent::KIND_END, "");
    }
    ASSERT_OK(recorder->EndEpisode("png-1"));
    start("jpeg:0", 0, v1::SOURCE_HUMAN, 0);
    for (int i = 0; i < 12; ++i) ASSERT_OK(recorder->AddStep(JpegStep("jpeg:0", i)));
    ASSERT_OK(recorder->EndEpisode("jpeg:0"));
    start("raw-0", 0, v1::SOURCE_EXPERT, 0);
    for (int i = 0; i < 9; ++i) ASSERT_OK(recorder->AddStep(RawStep("raw-0", i)));
    ASSERT_OK(recorder->EndEpisode("raw-0"));
    start("features-0", 0, v1::SOURCE_EXPERT, 0);
    for (int i = 0; i < 30; ++i) {
      v1::Step step = FeatureStep("features-0", i, 6);
      step.mutable_observation()->mutable_features()->set_values(0, 1.0f / 3.0f + 1e-7f * i);
      step.mutable_observation()->mutable_features()->set_values(1, -3.4e38f);
      step.mutable_observation()->mutable_features()->set_values(2, 1.17549435e-38f);
      ASSERT_OK(recorder->AddStep(step));
    }
    ASSERT_OK(recorder->EndEpisode("features-0"));
    start("open-0", 2, v1::SOURCE_EXPERT, 0);
    for (int i = 0; i < 5; ++i) ASSERT_OK(recorder->AddStep(client::SyntheticPngStep("open-0", 4, i)));
    override_at("open-0", 5, v1::OverrideEvent::KIND_START, "operator");
    start("empty-0", 2, v1::SOURCE_EXPERT, 0);
    ASSERT_OK(recorder->Close(absl::Seconds(60)));
  }

  client::ExportOptions ExportFrom(const ServerProcess& server, const std::string& task, const std::string& out) {
    client::ExportOptions options;
    options.target = server.address();
    options.task = task;
    options.out_dir = out;
    return options;
  }
  client::ImportOptions ImportInto(const ServerProcess& server, const std::string& in) {
    client::ImportOptions options;
    options.target = server.address();
    options.in_dir = in;
    return options;
  }

  v1::GetStatsResponse Stats(v1::DemonstrationService::Stub& stub) {
    grpc::ClientContext context;
    v1::GetStatsResponse stats;
    EXPECT_TRUE(stub.GetStats(&context, v1::GetStatsRequest(), &stats).ok());
    return stats;
  }

  v1::GetEpisodeResponse Episode(v1::DemonstrationService::Stub& stub, const std::string& id) {
    grpc::ClientContext context;
    v1::GetEpisodeRequest request;
    request.set_episode_id(id);
    request.set_include_overrides(true);
    v1::GetEpisodeResponse response;
    EXPECT_TRUE(stub.GetEpisode(&context, request, &response).ok()) << id;
    return response;
  }

  // The stored episode and steps of `id` on A equal those of `prefix + id`
  // under `task` on B: every field but the server's own times.
  void ExpectSameEpisode(const std::string& id, const std::string& prefix = "", const std::string& task = "cars") {
    v1::GetEpisodeResponse a = Episode(*demos_a_, id);
    v1::GetEpisodeResponse b = Episode(*demos_b_, prefix + id);
    for (v1::GetEpisodeResponse* r : {&a, &b}) {
      r->mutable_episode()->clear_start_time();
      r->mutable_episode()->clear_end_time();
      r->mutable_episode()->clear_episode_id();
      r->mutable_episode()->clear_task();
      for (v1::OverrideEvent& o : *r->mutable_overrides()) o.clear_episode_id();
    }
    EXPECT_TRUE(MessageDifferencer::Equals(a, b)) << a.DebugString() << "\n---\n" << b.DebugString();
    EXPECT_EQ(Episode(*demos_b_, prefix + id).episode().task(), task);
    std::vector<v1::Step> steps_a = ReadAll(*demos_a_, id);
    std::vector<v1::Step> steps_b = ReadAll(*demos_b_, prefix + id);
    ASSERT_EQ(steps_a.size(), steps_b.size()) << id;
    for (size_t i = 0; i < steps_a.size(); ++i) {
      steps_a[i].clear_episode_id();
      steps_b[i].clear_episode_id();
      EXPECT_TRUE(MessageDifferencer::Equals(steps_a[i], steps_b[i])) << id << " step " << i;
    }
  }

  std::string dir_;
  std::unique_ptr<ServerProcess> a_, b_;
  std::unique_ptr<v1::DemonstrationService::Stub> demos_a_, demos_b_;
};

const std::vector<std::string> kEpisodes = {"png-1", "jpeg:0", "raw-0", "features-0", "open-0", "empty-0"};

TEST_F(DatasetFolderTest, ExportImportExportIsByteIdenticalAndStoresTheSameSteps) {
  ASSERT_NO_FATAL_FAILURE(RecordMixedTask());
  ASSERT_OK_AND_ASSIGN(client::DatasetSummary exported, client::ExportTask(ExportFrom(*a_, "cars", dir_ + "/one")));
  EXPECT_EQ(exported.episodes, 6);
  EXPECT_EQ(exported.steps, 40 + 12 + 9 + 30 + 5);
  EXPECT_EQ(exported.overrides, 3);

  // The frames on disk are the stored bytes; the CSV carries the labels.
  const fs::path png = fs::path(dir_) / "one";
  std::vector<v1::Step> stored = ReadAll(*demos_a_, "png-1");
  ASSERT_EQ(stored.size(), 40u);
  // (trial, id) order: the trial-0 episodes, then png-1 (trial 1), then
  // the two of trial 2.
  const fs::path png_dir = png / "episode_000003";
  EXPECT_THAT(Slurp(png_dir / "episode.json"), HasSubstr("\"episode_id\": \"png-1\""));
  EXPECT_EQ(Slurp(png_dir / "frames/000017.png"), stored[17].observation().image().data());
  const std::string csv = Slurp(png_dir / "steps.csv");
  EXPECT_THAT(csv, HasSubstr("\n3,"));
  EXPECT_THAT(csv, HasSubstr(absl::StrCat("\n3,", stored[3].timestamp_ns(), ",,3,0,frames/000003.png\n")));
  EXPECT_THAT(csv, HasSubstr(absl::StrCat("\n12,", stored[12].timestamp_ns(), ",", stored[12].expert_action(),
                                          ",2,1,frames/000012.png\n")));
  EXPECT_TRUE(fs::exists(png / "episode_000000/frames/000000.rgb") ||
              fs::exists(png / "episode_000001/frames/000000.rgb") ||
              fs::exists(png / "episode_000002/frames/000000.rgb"));
  EXPECT_THAT(Slurp(png / "manifest.json"), HasSubstr("\"simulator\": \"car-racing\""));

  ASSERT_OK_AND_ASSIGN(client::DatasetSummary imported, client::ImportFolder(ImportInto(*b_, dir_ + "/one")));
  EXPECT_EQ(imported.episodes, 6);
  EXPECT_EQ(imported.steps, exported.steps);
  EXPECT_EQ(imported.frame_bytes, exported.frame_bytes);
  for (const std::string& id : kEpisodes) ExpectSameEpisode(id);
  EXPECT_FALSE(Episode(*demos_b_, "open-0").episode().ended());

  ASSERT_OK(client::ExportTask(ExportFrom(*b_, "cars", dir_ + "/two")).status());
  const std::map<std::string, std::string> one = Tree(dir_ + "/one");
  const std::map<std::string, std::string> two = Tree(dir_ + "/two");
  // 66 frames, a manifest, and each episode's episode.json and steps.csv.
  EXPECT_EQ(one.size(), 66u + 1u + 6u * 2u);
  EXPECT_EQ(one.size(), two.size());
  for (const auto& [name, bytes] : one) {
    auto it = two.find(name);
    ASSERT_NE(it, two.end()) << name;
    EXPECT_TRUE(it->second == bytes) << name << " differs";
  }
}

TEST_F(DatasetFolderTest, ARerunSkipsWholeEpisodesAndResumesAPartialOne) {
  ASSERT_NO_FATAL_FAILURE(RecordMixedTask());
  ASSERT_OK(client::ExportTask(ExportFrom(*a_, "cars", dir_ + "/one")).status());
  // An import that stopped part way: B has png-1's first 15 steps and its
  // first override, and nothing else.
  ASSERT_TRUE(CreateTask(*demos_b_, "cars", v1::SPLIT_TRAIN).ok());
  {
    client::RecorderOptions options;
    options.target = b_->address();
    ASSERT_OK_AND_ASSIGN(std::unique_ptr<client::Recorder> recorder, client::Recorder::Create(options));
    v1::EpisodeStart start = StartRequest("png-1", "cars", 1).start();
    start.set_source(v1::SOURCE_AGENT);
    start.set_policy_version(3);
    (*start.mutable_labels())["operator"] = "Zoë, \"night shift\"";
    ASSERT_OK(recorder->StartEpisode(start));
    std::vector<v1::Step> stored = ReadAll(*demos_a_, "png-1");
    for (int i = 0; i < 15; ++i) {
      if (i == 10) {
        v1::OverrideEvent e = Episode(*demos_a_, "png-1").overrides(0);
        ASSERT_OK(recorder->AddOverride(e));
      }
      ASSERT_OK(recorder->AddStep(stored[i]));
    }
    ASSERT_OK(recorder->Close(absl::Seconds(30)));
  }
  ASSERT_EQ(Episode(*demos_b_, "png-1").episode().step_count(), 15);

  ASSERT_OK_AND_ASSIGN(client::DatasetSummary first, client::ImportFolder(ImportInto(*b_, dir_ + "/one")));
  EXPECT_EQ(first.episodes, 6);
  EXPECT_EQ(first.episodes_present, 0);
  for (const std::string& id : kEpisodes) ExpectSameEpisode(id);  // no step or override twice

  const v1::GetStatsResponse before = Stats(*demos_b_);
  ASSERT_OK_AND_ASSIGN(client::DatasetSummary again, client::ImportFolder(ImportInto(*b_, dir_ + "/one")));
  // The four ended episodes are whole; the two open ones are resent and the
  // server keeps one copy of each step (identical resends are accepted).
  EXPECT_EQ(again.episodes_present, 4);
  EXPECT_EQ(again.episodes, 2);
  const v1::GetStatsResponse after = Stats(*demos_b_);
  ASSERT_EQ(after.tasks_size(), 1);
  EXPECT_EQ(after.tasks(0).steps(), before.tasks(0).steps());
  EXPECT_EQ(after.tasks(0).overrides(), before.tasks(0).overrides());
  for (const std::string& id : kEpisodes) ExpectSameEpisode(id);
}

TEST_F(DatasetFolderTest, AsTaskAndPrefixImportASecondCopy) {
  ASSERT_NO_FATAL_FAILURE(RecordMixedTask());
  ASSERT_OK(client::ExportTask(ExportFrom(*a_, "cars", dir_ + "/one")).status());
  ASSERT_OK(client::ImportFolder(ImportInto(*b_, dir_ + "/one")).status());
  // The same ids again under another task: the server refuses (ids are
  // unique), and names the episode.
  client::ImportOptions again = ImportInto(*b_, dir_ + "/one");
  again.as_task = "cars-copy";
  const v1::GetStatsResponse before = Stats(*demos_b_);
  EXPECT_THAT(client::ImportFolder(again).status(),
              StatusIs(absl::StatusCode::kAlreadyExists,
                       HasSubstr("episode 'features-0' is stored on task 'cars' (trial 0, source expert, policy "
                                 "version 0) unlike episode_000000/episode.json (task 'cars-copy'")));
  again.episode_prefix = "copy/";
  EXPECT_THAT(client::ImportFolder(again).status(),
              StatusIs(absl::StatusCode::kInvalidArgument,
                       HasSubstr("--episode_prefix: 'copy/features-0' is not an episode id")));
  // Neither refusal wrote anything (not even the task).
  EXPECT_EQ(Stats(*demos_b_).tasks_size(), before.tasks_size());
  again.episode_prefix = "copy-";
  ASSERT_OK(client::ImportFolder(again).status());
  for (const std::string& id : kEpisodes) ExpectSameEpisode(id, "copy-", "cars-copy");
}

// Each mutation of a good folder, and the error it must give. B has a
// "cars" task with one episode before each try, which stays as it was.
TEST_F(DatasetFolderTest, BadFoldersAreRefusedBeforeAnythingIsWritten) {
  ASSERT_NO_FATAL_FAILURE(RecordMixedTask());
  const std::string good = dir_ + "/good";
  ASSERT_OK(client::ExportTask(ExportFrom(*a_, "cars", good)).status());
  // B: a task of the same name, an episode on it.
  ASSERT_TRUE(CreateTask(*demos_b_, "cars", v1::SPLIT_TRAIN).ok());
  ASSERT_TRUE(RunStream(*demos_b_, {StartRequest("kept", "cars"), AsRequest(FeatureStep("kept", 0)),
                                    EndRequest("kept", 1)})
                  .status.ok());
  const v1::GetStatsResponse before = Stats(*demos_b_);

  struct Case {
    std::string name;
    std::function<void(const fs::path&)> mutate;
    std::string message;
  };
  const std::string png = "episode_000003";  // png-1
  auto edit = [](const fs::path& path, const std::string& from, const std::string& to) {
    std::string text = Slurp(path);
    const size_t at = text.find(from);
    ASSERT_NE(at, std::string::npos) << from;
    text.replace(at, from.size(), to);
    Spit(path, text);
  };
  const std::vector<Case> cases = {
      {"no manifest", [](const fs::path& d) { fs::remove(d / "manifest.json"); }, "manifest.json does not exist"},
      {"manifest not JSON", [](const fs::path& d) { Spit(d / "manifest.json", "{\"format\": "); }, "not JSON"},
      {"another format version",
       [&](const fs::path& d) { edit(d / "manifest.json", "\"format_version\": 1", "\"format_version\": 2"); },
       "format_version 2; this client reads version 1"},
      {"a split that is not one",
       [&](const fs::path& d) { edit(d / "manifest.json", "\"split\": \"train\"", "\"split\": \"both\""); },
       "task.split 'both'"},
      {"a folder outside",
       [&](const fs::path& d) { edit(d / "manifest.json", "\"episode_000000\"", "\"..\""); },
       "folder '..' is not a plain folder name"},
      {"ids that disagree",
       [&](const fs::path& d) { edit(d / "manifest.json", "\"episode_id\": \"png-1\"", "\"episode_id\": \"x\""); },
       "episode_id 'x' but episode_000003/episode.json has 'png-1'"},
      {"a source that is not one",
       [&](const fs::path& d) { edit(d / png / "episode.json", "\"source\": \"agent\"", "\"source\": \"robot\""); },
       "source 'robot' is not expert, agent or human"},
      {"a trial that is a string",
       [&](const fs::path& d) { edit(d / png / "episode.json", "\"trial\": 1", "\"trial\": \"1\""); },
       "'trial' is a string"},
      {"an override beyond the steps",
       [&](const fs::path& d) { edit(d / png / "episode.json", "\"step_index\": 20", "\"step_index\": 41"); },
       "overrides[1]: 'step_index' is 41, outside [0, 40]"},
      {"a row missing",
       [&](const fs::path& d) {
         std::string text = Slurp(d / png / "steps.csv");
         text.erase(text.rfind('\n', text.size() - 2) + 1);
         Spit(d / png / "steps.csv", text);
       },
       "39 step rows, and episode.json's step_count is 40"},
      {"a gap in the index",
       [&](const fs::path& d) { edit(d / png / "steps.csv", "\n5,", "\n6,"); }, "steps.csv:7: index '6', 5 expected"},
      {"an action out of range",
       [&](const fs::path& d) { edit(d / png / "steps.csv", ",3,0,frames/000003.png", ",9,0,frames/000003.png"); },
       "steps.csv:5: agent_action '9' is not an action in [0, 5) or empty"},
      {"a frame path outside",
       [&](const fs::path& d) { edit(d / png / "steps.csv", "frames/000002.png", "../../manifest.json"); },
       "steps.csv:4: observation '../../manifest.json' is not frames/<file> inside the episode folder"},
      {"a frame missing", [&](const fs::path& d) { fs::remove(d / png / "frames/000039.png"); },
       "steps.csv:41: observation 'frames/000039.png' does not exist"},
      {"a feature that is not a number",
       [&](const fs::path& d) {
         // features-0 is the first of the trial-0 episodes in id order.
         const fs::path csv = d / "episode_000000/steps.csv";
         std::string text = Slurp(csv);
         const size_t row = text.find("\n7,");
         const size_t last = text.find('\n', row + 1);
         const size_t comma = text.rfind(',', last);
         text.replace(comma + 1, last - comma - 1, "nan");
         Spit(csv, text);
       },
       "steps.csv:9: feature_5 'nan' is not a finite number"},
      {"a header changed",
       [&](const fs::path& d) { edit(d / png / "steps.csv", "expert_in_control", "in_control"); },
       "steps.csv:1: the header is not"},
      {"a task that exists with another split",
       [&](const fs::path& d) { edit(d / "manifest.json", "\"split\": \"train\"", "\"split\": \"test\""); },
       "task 'cars' exists with split train and 5 actions; the folder's has split test"},
  };
  ASSERT_THAT(Slurp(fs::path(good) / "episode_000000/episode.json"), HasSubstr("features-0"));
  for (const Case& c : cases) {
    SCOPED_TRACE(c.name);
    const fs::path bad = fs::path(dir_) / "bad";
    fs::remove_all(bad);
    fs::copy(good, bad, fs::copy_options::recursive);
    c.mutate(bad);
    absl::Status status = client::ImportFolder(ImportInto(*b_, bad.string())).status();
    EXPECT_FALSE(status.ok());
    EXPECT_THAT(std::string(status.message()), HasSubstr(c.message));
    const v1::GetStatsResponse now = Stats(*demos_b_);
    EXPECT_EQ(now.train_steps(), before.train_steps());
    EXPECT_EQ(now.tasks_size(), before.tasks_size());
  }
  // Export refuses a folder with files in it, and a task that is not there.
  EXPECT_THAT(client::ExportTask(ExportFrom(*a_, "cars", good)).status(),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("is not empty")));
  EXPECT_THAT(client::ExportTask(ExportFrom(*a_, "nope", dir_ + "/nope")).status(),
              StatusIs(absl::StatusCode::kNotFound, HasSubstr("nope")));
}

}  // namespace
}  // namespace metaadapt::testing
