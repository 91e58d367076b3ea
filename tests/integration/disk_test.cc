// The real server on a database whose file system fills up, or is read-only:
// a small tmpfs mounted for the test (root only; the test says so and skips
// where it may not mount). A full disk refuses the step it could not store
// with RESOURCE_EXHAUSTED, the server stays up and serves what it had
// acknowledged, and recording resumes once there is space; a read-only
// database is refused at start, naming the file.
#include <sys/mount.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <random>
#include <string>
#include <vector>

#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <opencv2/imgcodecs.hpp>

#include "grpc/health/v1/health.grpc.pb.h"
#include "common/sqlite/sqlite.h"
#include "tests/integration/integration_util.h"
#include "tests/testing/server_process.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::testing {
namespace {

namespace fs = std::filesystem;
using ::testing::HasSubstr;

// A 64x64 PNG of noise: about 12 KiB that no compression shrinks.
v1::Step NoiseStep(const std::string& episode, int64_t index, std::mt19937& rng) {
  cv::Mat rgb(64, 64, CV_8UC3);
  for (int i = 0; i < 64 * 64 * 3; ++i) rgb.data[i] = static_cast<uchar>(rng());
  std::vector<uchar> png;
  cv::imencode(".png", rgb, png);
  v1::Step step;
  step.set_episode_id(episode);
  step.set_index(index);
  step.set_timestamp_ns(1'000'000'000 + index);
  step.mutable_observation()->mutable_image()->set_encoding(v1::IMAGE_ENCODING_PNG);
  step.mutable_observation()->mutable_image()->set_data(std::string(png.begin(), png.end()));
  step.set_expert_action(static_cast<int32_t>(index % 5));
  return step;
}

class DiskTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = MakeTempDir("metaadapt-disk");
    mount_ = dir_ + "/small";
    fs::create_directories(mount_);
    if (::geteuid() != 0) GTEST_SKIP() << "mounting a small tmpfs needs root";
    if (::mount("tmpfs", mount_.c_str(), "tmpfs", 0, "size=8m") != 0) {
      GTEST_SKIP() << "cannot mount a tmpfs here: " << std::strerror(errno);
    }
    mounted_ = true;
    db_ = mount_ + "/db.sqlite";
  }
  void TearDown() override {
    server_.reset();
    if (mounted_) ::umount2(mount_.c_str(), MNT_DETACH);
    fs::remove_all(dir_);
  }

  // The database on the tmpfs; port file and log beside the test's folder,
  // so that they still work when the tmpfs is full.
  void StartServer() {
    server_ = std::make_unique<ServerProcess>(METAADAPT_SERVER_BINARY, dir_ + "/server",
                                              std::vector<std::string>{"--db=" + db_});
    ASSERT_OK(server_->Start());
    demos_ = MakeStub(server_->address());
  }

  std::string dir_, mount_, db_;
  bool mounted_ = false;
  std::unique_ptr<ServerProcess> server_;
  std::unique_ptr<v1::DemonstrationService::Stub> demos_;
};

TEST_F(DiskTest, AFullDiskRefusesTheStepItCannotStoreKeepsWhatWasAckedAndResumesWithSpace) {
  ASSERT_NO_FATAL_FAILURE(StartServer());
  ASSERT_TRUE(CreateTask(*demos_, "train", v1::SPLIT_TRAIN).ok());
  // Half the disk as ballast, removed later to make room. Freeing must
  // make room for a checkpoint: SQLite copies the WAL's pages into the
  // database file, which grows by up to the WAL's size while the WAL still
  // holds them. With a megabyte of ballast the steps' ~6 MiB could sit in
  // the WAL when the disk filled, and the freed megabyte went to a
  // checkpoint that could not finish (seen under ASan, whose slower writer
  // checkpoints at other moments). Half the disk is always enough.
  {
    std::ofstream ballast(mount_ + "/ballast", std::ios::binary);
    const std::string mib(1 << 20, 'x');
    for (int i = 0; i < 4; ++i) ballast << mib;
    ASSERT_TRUE(ballast.good());
  }
  std::mt19937 rng(7);
  std::vector<v1::Step> steps;
  for (int i = 0; i < 1200; ++i) steps.push_back(NoiseStep("full", i, rng));  // ~14 MiB: more than fits

  std::vector<v1::RecordRequest> requests = {StartRequest("full", "train")};
  for (const v1::Step& s : steps) requests.push_back(AsRequest(s));
  StreamResult filled = RunStream(*demos_, requests, /*deadline_s=*/120);
  EXPECT_EQ(filled.status.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED) << filled.status.error_message();
  EXPECT_THAT(filled.status.error_message(),
              HasSubstr("episode 'full': not stored, the server's database is out of space"));
  EXPECT_THAT(filled.status.error_message(), HasSubstr("database or disk is full"));
  const int64_t acked = CommittedSteps(filled.acks, "full");
  ASSERT_GT(acked, 100);
  ASSERT_LT(acked, 1200);

  // Up, answering, and every acknowledged step is there as sent.
  {
    auto health = grpc::health::v1::Health::NewStub(
        grpc::CreateChannel(server_->address(), grpc::InsecureChannelCredentials()));
    grpc::ClientContext context;
    grpc::health::v1::HealthCheckResponse response;
    ASSERT_TRUE(health->Check(&context, grpc::health::v1::HealthCheckRequest(), &response).ok());
    EXPECT_EQ(response.status(), grpc::health::v1::HealthCheckResponse::SERVING);
  }
  std::vector<v1::Step> stored = ReadAll(*demos_, "full");
  ASSERT_GE(static_cast<int64_t>(stored.size()), acked);
  for (int64_t i = 0; i < acked; ++i) {
    ASSERT_EQ(stored[i].observation().image().data(), steps[i].observation().image().data()) << i;
  }
  const int64_t kept = static_cast<int64_t>(stored.size());

  // Still full: a resumed stream is refused again and stores nothing more.
  {
    StreamResult again = RunStream(*demos_, {StartRequest("full", "train"), AsRequest(steps[kept])});
    EXPECT_FALSE(again.status.ok());
    EXPECT_EQ(static_cast<int64_t>(ReadAll(*demos_, "full").size()), kept);
  }

  // Room again: the same episode resumes where the acks said and ends.
  fs::remove(mount_ + "/ballast");
  std::vector<v1::RecordRequest> rest = {StartRequest("full", "train")};
  for (int64_t i = kept; i < kept + 20; ++i) rest.push_back(AsRequest(steps[i]));
  rest.push_back(EndRequest("full", kept + 20));
  StreamResult resumed = RunStream(*demos_, rest);
  ASSERT_TRUE(resumed.status.ok()) << resumed.status.error_message();
  EXPECT_EQ(CommittedSteps(resumed.acks, "full"), kept + 20);

  // A clean stop, and the file is whole with every step in it.
  ASSERT_OK_AND_ASSIGN(int code, server_->Stop());
  EXPECT_EQ(code, 0) << server_->ReadLog();
  storage::OpenOptions read_only;
  read_only.read_only = true;
  ASSERT_OK_AND_ASSIGN(std::unique_ptr<storage::Database> db, storage::Database::Open(db_, read_only));
  ASSERT_OK_AND_ASSIGN(storage::StatementLease check, db->Prepare("PRAGMA integrity_check"));
  ASSERT_OK_AND_ASSIGN(bool row, check->Step());
  ASSERT_TRUE(row);
  EXPECT_EQ(check->ColumnText(0), "ok");
  ASSERT_OK_AND_ASSIGN(storage::StatementLease count, db->Prepare("SELECT COUNT(*) FROM steps"));
  ASSERT_OK_AND_ASSIGN(row, count->Step());
  ASSERT_TRUE(row);
  EXPECT_EQ(count->ColumnInt(0), kept + 20);
}

TEST_F(DiskTest, AReadOnlyDatabaseIsRefusedAtStartNamingTheFile) {
  ASSERT_NO_FATAL_FAILURE(StartServer());
  ASSERT_TRUE(CreateTask(*demos_, "train", v1::SPLIT_TRAIN).ok());
  ASSERT_TRUE(RunStream(*demos_, {StartRequest("kept", "train"), AsRequest(FeatureStep("kept", 0)),
                                  EndRequest("kept", 1)})
                  .status.ok());
  ASSERT_OK_AND_ASSIGN(int code, server_->Stop());
  ASSERT_EQ(code, 0);
  ASSERT_EQ(::mount("tmpfs", mount_.c_str(), "tmpfs", MS_REMOUNT | MS_RDONLY, "size=8m"), 0) << std::strerror(errno);

  server_ = std::make_unique<ServerProcess>(METAADAPT_SERVER_BINARY, dir_ + "/server",
                                            std::vector<std::string>{"--db=" + db_}, "-read-only");
  EXPECT_FALSE(server_->Start().ok());
  EXPECT_NE(server_->exit_status(), 0);
  EXPECT_THAT(server_->ReadLog(), HasSubstr(db_));
  EXPECT_THAT(server_->ReadLog(), HasSubstr("Read-only file system"));

  // Writable again: the server starts on the same file, which lost nothing.
  ASSERT_EQ(::mount("tmpfs", mount_.c_str(), "tmpfs", MS_REMOUNT, "size=8m"), 0) << std::strerror(errno);
  ASSERT_NO_FATAL_FAILURE(StartServer());
  EXPECT_EQ(ReadAll(*demos_, "kept").size(), 1u);
}

}  // namespace
}  // namespace metaadapt::testing
