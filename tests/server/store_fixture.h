// The Store under test: building steps as a client sends them and the rows
// the service would queue for them, and a fixture with a Store on a fresh
// file. Shared by the tests of store.h and of the tables (storage/*_table.h).
#ifndef METAADAPT_TESTS_SERVER_STORE_FIXTURE_H_
#define METAADAPT_TESTS_SERVER_STORE_FIXTURE_H_

#include <bit>
#include <filesystem>
#include <functional>
#include <future>
#include <limits>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include <gmock/gmock.h>
#include <google/protobuf/util/message_differencer.h>
#include <gtest/gtest.h>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "absl/strings/str_cat.h"
#include "absl/synchronization/notification.h"
#include "common/hash.h"
#include "common/observation.h"
#include "common/sqlite/sqlite.h"
#include "server/storage/store.h"
#include "tests/testing/server_process.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::storage::testing {

// ---- building steps as a client sends them, and their rows ----

inline cv::Mat TestRgb(int width, int height, int seed) {
  cv::Mat rgb(height, width, CV_8UC3);
  for (int y = 0; y < height; ++y) {
    for (int x = 0; x < width; ++x) {
      rgb.at<cv::Vec3b>(y, x) = cv::Vec3b(static_cast<uchar>(x * 29 + seed),
                                          static_cast<uchar>(y * 41 + seed * 3),
                                          static_cast<uchar>((x ^ y) * 13 + seed * 7));
    }
  }
  return rgb;
}

inline v1::EncodedImage PngImage(int width, int height, int seed, bool declare_size) {
  v1::EncodedImage image;
  image.set_encoding(v1::IMAGE_ENCODING_PNG);
  image.set_data(EncodePngRgb(TestRgb(width, height, seed)).value());
  if (declare_size) {
    image.set_width(width);
    image.set_height(height);
  }
  return image;
}

inline v1::EncodedImage JpegImage(int width, int height, int seed) {
  cv::Mat bgr;
  cv::cvtColor(TestRgb(width, height, seed), bgr, cv::COLOR_RGB2BGR);
  std::vector<uchar> out;
  EXPECT_TRUE(cv::imencode(".jpg", bgr, out));
  v1::EncodedImage image;
  image.set_encoding(v1::IMAGE_ENCODING_JPEG);
  image.set_data(std::string(out.begin(), out.end()));
  image.set_width(width);
  image.set_height(height);
  return image;
}

inline v1::Step Step(const std::string& key, int64_t index, std::optional<int32_t> expert,
              std::optional<int32_t> agent, bool expert_in_control) {
  v1::Step step;
  step.set_episode_id(key);
  step.set_index(index);
  step.set_timestamp_ns(1'700'000'000'000'000'000 + index * 50'000'000);
  if (expert) step.set_expert_action(*expert);
  if (agent) step.set_agent_action(*agent);
  step.set_expert_in_control(expert_in_control);
  return step;
}

inline v1::Step FeatureStep(const std::string& key, int64_t index, std::vector<float> values,
                     std::optional<int32_t> expert = 1) {
  v1::Step step = Step(key, index, expert, std::nullopt, false);
  step.mutable_observation()->mutable_features()->mutable_values()->Add(values.begin(), values.end());
  return step;
}

inline ObsKind KindOf(const v1::Observation& obs) {
  if (obs.has_features()) return ObsKind::kFeatures;
  switch (obs.image().encoding()) {
    case v1::IMAGE_ENCODING_JPEG: return ObsKind::kJpeg;
    case v1::IMAGE_ENCODING_RAW_RGB8: return ObsKind::kRawRgb8;
    default: return ObsKind::kPng;
  }
}

// The shape a first step fixes on its episode.
inline EpisodeShape ShapeOf(const v1::Step& step) {
  EpisodeShape shape;
  shape.kind = KindOf(step.observation());
  if (step.observation().has_features()) {
    shape.feature_dim = step.observation().features().values_size();
  } else {
    const ImageShape image = ValidateImage(step.observation().image()).value();
    shape.width = image.width;
    shape.height = image.height;
    shape.channels = image.channels;
  }
  return shape;
}

// The row the service would queue for step (the service is not under test).
inline StepRow RowOf(const v1::Step& step, int64_t episode_id, bool first) {
  StepRow row;
  row.episode_id = episode_id;
  row.index = step.index();
  row.timestamp_ns = step.timestamp_ns();
  if (step.has_expert_action()) row.expert_action = step.expert_action();
  if (step.has_agent_action()) row.agent_action = step.agent_action();
  row.expert_in_control = step.expert_in_control();
  row.content_hash = Hash64(step.SerializeAsString());
  row.obs_kind = KindOf(step.observation());
  if (step.observation().has_features()) {
    const auto& values = step.observation().features().values();
    row.obs = PackFeatures(std::span<const float>(values.data(), values.size()));
  } else {
    row.obs = step.observation().image().data();
    row.obs_width = step.observation().image().width();
    row.obs_height = step.observation().image().height();
  }
  if (first) row.sets_shape = ShapeOf(step);
  return row;
}

inline v1::OverrideEvent Override(const std::string& key, int64_t step_index, v1::OverrideEvent::Kind kind,
                           const std::string& reason) {
  v1::OverrideEvent event;
  event.set_episode_id(key);
  event.set_step_index(step_index);
  event.set_kind(kind);
  event.set_reason(reason);
  return event;
}

inline void ExpectSameMessage(const google::protobuf::Message& actual,
                       const google::protobuf::Message& expected) {
  google::protobuf::util::MessageDifferencer differencer;
  std::string differences;
  differencer.ReportDifferencesToString(&differences);
  EXPECT_TRUE(differencer.Compare(actual, expected)) << differences;
}

// MessageDifferencer compares floats with ==, which takes -0 for +0: compare
// the bits too.
inline void ExpectSameSteps(const std::vector<v1::Step>& actual, const std::vector<v1::Step>& expected) {
  ASSERT_EQ(actual.size(), expected.size());
  for (size_t i = 0; i < actual.size(); ++i) {
    SCOPED_TRACE(absl::StrCat("step ", i));
    ExpectSameMessage(actual[i], expected[i]);
    const auto& a = actual[i].observation().features().values();
    const auto& e = expected[i].observation().features().values();
    ASSERT_EQ(a.size(), e.size());
    for (int k = 0; k < a.size(); ++k) {
      EXPECT_EQ(std::bit_cast<uint32_t>(a[k]), std::bit_cast<uint32_t>(e[k])) << "value " << k;
    }
  }
}

inline std::vector<v1::Step> WithoutObservations(std::vector<v1::Step> steps) {
  for (v1::Step& step : steps) step.clear_observation();
  return steps;
}

// Runs submit(done) and waits for done.
inline absl::Status Await(const std::function<void(Store::Done)>& submit) {
  std::promise<absl::Status> promise;
  std::future<absl::Status> future = promise.get_future();
  submit([&promise](const absl::Status& status) { promise.set_value(status); });
  return future.get();
}

class StoreTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = metaadapt::testing::MakeTempDir("store_test");
    ASSERT_FALSE(dir_.empty());
    options_.path = dir_ + "/var/demo.db";  // the directory does not exist yet
    ASSERT_OK(Reopen());
  }
  void TearDown() override {
    store_.reset();
    std::filesystem::remove_all(dir_);
  }

  absl::Status Reopen() {
    store_.reset();
    absl::StatusOr<std::unique_ptr<Store>> store = Store::Open(options_);
    if (!store.ok()) return store.status();
    store_ = *std::move(store);
    return absl::OkStatus();
  }

  absl::StatusOr<v1::Task> CreateTask(const std::string& name, v1::Split split,
                                      int action_count = 5) {
    v1::Task task;
    task.set_name(name);
    task.set_split(split);
    task.set_action_count(action_count);
    (*task.mutable_labels())["simulator"] = "car-racing";
    (*task.mutable_labels())["theme"] = name;
    std::promise<absl::StatusOr<v1::Task>> promise;
    std::future<absl::StatusOr<v1::Task>> future = promise.get_future();
    store_->CreateTask(task, [&promise](absl::StatusOr<v1::Task> t) { promise.set_value(std::move(t)); });
    return future.get();
  }

  // Inserts an episode of `task` (which must exist) and returns its id.
  absl::StatusOr<int64_t> CreateEpisode(const std::string& key, const std::string& task,
                                        std::optional<int64_t> id = std::nullopt) {
    absl::StatusOr<TaskRecord> record = store_->FindTask(task);
    if (!record.ok()) return record.status();
    EpisodeRow row;
    row.id = id.has_value() ? *id : store_->AllocateEpisodeId();
    row.task_id = record->id;
    row.start.set_episode_id(key);
    row.start.set_task(task);
    row.start.set_trial(3);
    row.start.set_source(v1::SOURCE_AGENT);
    row.start.set_policy_version(12);
    (*row.start.mutable_labels())["driver"] = "dagger";
    row.start_time_ns = 1'700'000'000'123'456'789;
    const int64_t episode_id = row.id;
    absl::Status status = Await([&](Store::Done done) { store_->InsertEpisode(row, std::move(done)); });
    if (!status.ok()) return status;
    return episode_id;
  }

  // Writes steps (the first fixing the episode's shape) and waits for each.
  absl::Status WriteSteps(int64_t episode_id, const std::vector<v1::Step>& steps) {
    for (const v1::Step& step : steps) {
      absl::Status status = Await([&](Store::Done done) {
        store_->InsertSteps({RowOf(step, episode_id, step.index() == 0)}, std::move(done));
      });
      if (!status.ok()) return status;
    }
    return absl::OkStatus();
  }

  absl::Status WriteOverride(int64_t episode_id, const v1::OverrideEvent& event) {
    return Await([&](Store::Done done) { store_->InsertOverride(episode_id, event, std::move(done)); });
  }

  absl::Status End(int64_t episode_id, int64_t step_count) {
    return Await([&](Store::Done done) { store_->EndEpisode(episode_id, step_count, std::move(done)); });
  }

  absl::StatusOr<std::pair<int64_t, int64_t>> Delete(int64_t episode_id) {
    std::promise<absl::StatusOr<std::pair<int64_t, int64_t>>> promise;
    auto future = promise.get_future();
    store_->DeleteEpisode(episode_id, [&promise](absl::StatusOr<std::pair<int64_t, int64_t>> counts) {
      promise.set_value(std::move(counts));
    });
    return future.get();
  }

  // Parks the writer thread inside a callback until the returned
  // notification is notified: everything queued meanwhile forms one batch.
  std::shared_ptr<absl::Notification> BlockWriter() {
    auto release = std::make_shared<absl::Notification>();
    auto blocked = std::make_shared<absl::Notification>();
    store_->AfterQueuedWrites([release, blocked](const absl::Status&) {
      blocked->Notify();
      release->WaitForNotification();
    });
    blocked->WaitForNotification();
    return release;
  }

  // Opens the file with a connection of its own, to look under the Store.
  std::unique_ptr<Database> RawDatabase() {
    absl::StatusOr<std::unique_ptr<Database>> db = Database::Open(options_.path, OpenOptions());
    EXPECT_TRUE(db.ok()) << db.status();
    return db.ok() ? *std::move(db) : nullptr;
  }

  // An image episode exercising every optional field: PNG with and without
  // declared size, JPEG, raw; actions present (including 0) and absent.
  std::vector<v1::Step> ImageSteps(const std::string& key) {
    std::vector<v1::Step> steps;
    steps.push_back(Step(key, 0, 3, std::nullopt, true));
    *steps.back().mutable_observation()->mutable_image() = PngImage(8, 6, 0, true);
    steps.push_back(Step(key, 1, std::nullopt, 1, false));
    *steps.back().mutable_observation()->mutable_image() = PngImage(8, 6, 1, false);
    steps.push_back(Step(key, 2, 4, 2, true));
    *steps.back().mutable_observation()->mutable_image() = JpegImage(8, 6, 2);
    steps.push_back(Step(key, 3, std::nullopt, std::nullopt, false));
    *steps.back().mutable_observation()->mutable_image() = MakeRawRgb8(TestRgb(8, 6, 3));
    steps.push_back(Step(key, 4, 0, 0, true));
    *steps.back().mutable_observation()->mutable_image() = PngImage(8, 6, 4, true);
    return steps;
  }

  std::vector<v1::Step> FeatureSteps(const std::string& key, int count) {
    std::vector<v1::Step> steps;
    for (int i = 0; i < count; ++i) {
      steps.push_back(FeatureStep(key, i,
                                  {float(i), -0.0f, std::numeric_limits<float>::denorm_min(),
                                   std::numeric_limits<float>::max(), 1.0f / 3.0f},
                                  i % 2 == 0 ? std::optional<int32_t>(i % 5) : std::nullopt));
    }
    return steps;
  }

  std::string dir_;
  StoreOptions options_;
  std::unique_ptr<Store> store_;
};

}  // namespace metaadapt::storage::testing

#endif  // METAADAPT_TESTS_SERVER_STORE_FIXTURE_H_
