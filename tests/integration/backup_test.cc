// Online backup, while a client keeps recording into the real server: the
// Backup RPC and the `metaadapt-server backup` subcommand each give a copy
// that passes PRAGMA integrity_check and holds every step acknowledged
// before the backup started, byte for byte; refusals name their field.
#include <atomic>
#include <filesystem>
#include <thread>

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include "absl/strings/str_cat.h"
#include "client/lib/recorder.h"
#include "client/lib/synthetic.h"
#include "metaadapt/v1/ops.grpc.pb.h"
#include "common/sqlite/sqlite.h"
#include "tests/integration/integration_util.h"
#include "tests/testing/server_process.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::testing {
namespace {

using ::testing::HasSubstr;

class BackupTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = MakeTempDir("metaadapt-backup");
    server_ = std::make_unique<ServerProcess>(METAADAPT_SERVER_BINARY, dir_ + "/db.sqlite",
                                              std::vector<std::string>{"--backup_dir=" + dir_ + "/backups"});
    ASSERT_OK(server_->Start());
    channel_ = grpc::CreateChannel(server_->address(), grpc::InsecureChannelCredentials());
    demos_ = v1::DemonstrationService::NewStub(channel_);
    ops_ = v1::OpsService::NewStub(channel_);
    ASSERT_TRUE(CreateTask(*demos_, "train", v1::SPLIT_TRAIN).ok());
  }
  void TearDown() override {
    StopRecording();
    server_.reset();
    std::filesystem::remove_all(dir_);
  }

  // A client recording 64x64 PNG steps into episode "live" until stopped.
  void StartRecording() {
    client::RecorderOptions options;
    options.target = server_->address();
    recorder_ = client::Recorder::Create(options).value();
    ASSERT_OK(recorder_->StartEpisode(StartRequest("live", "train").start()));
    recording_ = std::thread([this] {
      for (int i = 0; !stop_ && i < 200000; ++i) {
        sent_.push_back(client::SyntheticPngStep("live", 3, i));
        if (!recorder_->AddStep(sent_.back()).ok()) return;
        if (i % 50 == 49) std::this_thread::sleep_for(std::chrono::milliseconds(2));
      }
    });
    // Bounded: until the server has acknowledged some.
    for (int i = 0; i < 500 && recorder_->Progress("live").committed_steps < 200; ++i) {
      std::this_thread::sleep_for(std::chrono::milliseconds(10));
    }
    ASSERT_GE(recorder_->Progress("live").committed_steps, 200);
  }
  void StopRecording() {
    stop_ = true;
    if (recording_.joinable()) recording_.join();
    if (recorder_ != nullptr) (void)recorder_->Close(absl::Seconds(30));
  }

  // The copy is whole and holds steps 0 .. acked-1 of "live", as sent.
  void ExpectCopyHolds(const std::string& path, int64_t acked) {
    storage::OpenOptions read_only;
    read_only.read_only = true;
    ASSERT_OK_AND_ASSIGN(std::unique_ptr<storage::Database> copy, storage::Database::Open(path, read_only));
    ASSERT_OK_AND_ASSIGN(storage::StatementLease check, copy->Prepare("PRAGMA integrity_check"));
    ASSERT_OK_AND_ASSIGN(bool row, check->Step());
    ASSERT_TRUE(row);
    EXPECT_EQ(check->ColumnText(0), "ok");
    ASSERT_OK_AND_ASSIGN(storage::StatementLease q,
                         copy->Prepare("SELECT s.idx, s.obs FROM steps s JOIN episodes e ON s.episode_id = e.id "
                                       "WHERE e.episode_key = 'live' AND s.idx < ?1 ORDER BY s.idx"));
    q->BindInt(1, acked);
    int64_t next = 0;
    while (true) {
      ASSERT_OK_AND_ASSIGN(bool more, q->Step());
      if (!more) break;
      ASSERT_EQ(q->ColumnInt(0), next);
      ASSERT_EQ(q->ColumnBlob(1), sent_[next].observation().image().data()) << "step " << next;
      ++next;
    }
    EXPECT_EQ(next, acked) << "every step acknowledged before the backup is in the copy";
  }

  std::string dir_;
  std::unique_ptr<ServerProcess> server_;
  std::shared_ptr<grpc::Channel> channel_;
  std::unique_ptr<v1::DemonstrationService::Stub> demos_;
  std::unique_ptr<v1::OpsService::Stub> ops_;
  std::unique_ptr<client::Recorder> recorder_;
  std::thread recording_;
  std::atomic<bool> stop_{false};
  std::vector<v1::Step> sent_;  // written by the recording thread, read after it stops
};

TEST_F(BackupTest, TheBackupRpcCopiesAConsistentDatabaseWhileRecordingGoesOn) {
  StartRecording();
  const int64_t acked = recorder_->Progress("live").committed_steps;
  grpc::ClientContext context;
  v1::BackupRequest request;
  request.set_file_name("copy-1.db");
  v1::BackupResponse response;
  const grpc::Status status = ops_->Backup(&context, request, &response);
  ASSERT_TRUE(status.ok()) << status.error_message();
  const int64_t after = recorder_->Progress("live").committed_steps;
  StopRecording();
  EXPECT_EQ(response.path(), dir_ + "/backups/copy-1.db");
  EXPECT_GE(response.steps(), acked);
  EXPECT_GT(response.bytes(), 0);
  EXPECT_GT(after, acked) << "recording went on during the backup";
  ExpectCopyHolds(response.path(), acked);

  // Never over an existing file; a name is a name, not a path.
  grpc::ClientContext again_context;
  EXPECT_EQ(ops_->Backup(&again_context, request, &response).error_code(), grpc::StatusCode::ALREADY_EXISTS);
  for (const std::string bad : {"../escape.db", ".hidden", "", "a/b"}) {
    grpc::ClientContext bad_context;
    v1::BackupRequest bad_request;
    bad_request.set_file_name(bad);
    const grpc::Status refused = ops_->Backup(&bad_context, bad_request, &response);
    EXPECT_EQ(refused.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << bad;
    EXPECT_THAT(refused.error_message(), HasSubstr("file_name")) << bad;
  }
  EXPECT_FALSE(std::filesystem::exists(dir_ + "/escape.db"));
}

TEST_F(BackupTest, TheSubcommandCopiesTheFileOfARunningServer) {
  StartRecording();
  const int64_t acked = recorder_->Progress("live").committed_steps;
  const std::string out = CommandOutput(absl::StrCat("{ ", METAADAPT_SERVER_BINARY, " backup --db=", dir_,
                                                     "/db.sqlite --out=", dir_, "/offline-copy.db 2>&1; echo exit=$?; }"));
  StopRecording();
  ASSERT_THAT(out, HasSubstr("exit=0")) << out;
  EXPECT_THAT(out, HasSubstr("backup: " + dir_ + "/offline-copy.db ("));
  ExpectCopyHolds(dir_ + "/offline-copy.db", acked);
  // It never overwrites either.
  const std::string again = CommandOutput(absl::StrCat("{ ", METAADAPT_SERVER_BINARY, " backup --db=", dir_,
                                                       "/db.sqlite --out=", dir_, "/offline-copy.db 2>&1; echo exit=$?; }"));
  EXPECT_THAT(again, HasSubstr("exists; a backup never overwrites"));
  EXPECT_THAT(again, HasSubstr("exit=2"));
}

TEST(BackupRefusalTest, AServerWithoutABackupDirRefusesNamingTheFlag) {
  const std::string dir = MakeTempDir("metaadapt-backup-none");
  ServerProcess server(METAADAPT_SERVER_BINARY, dir + "/db.sqlite");
  ASSERT_OK(server.Start());
  auto ops = v1::OpsService::NewStub(grpc::CreateChannel(server.address(), grpc::InsecureChannelCredentials()));
  grpc::ClientContext context;
  v1::BackupRequest request;
  request.set_file_name("x.db");
  v1::BackupResponse response;
  const grpc::Status status = ops->Backup(&context, request, &response);
  EXPECT_EQ(status.error_code(), grpc::StatusCode::FAILED_PRECONDITION);
  EXPECT_THAT(status.error_message(), HasSubstr("--backup_dir"));
  std::filesystem::remove_all(dir);
}

}  // namespace
}  // namespace metaadapt::testing
