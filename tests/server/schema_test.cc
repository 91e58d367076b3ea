// Migrations by PRAGMA user_version: a fresh file reaches the latest version,
// every older version migrates with its data, a newer file is refused.
#include "server/storage/schema.h"

#include <filesystem>
#include <functional>
#include <memory>
#include <string>
#include <vector>

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include "absl/strings/str_cat.h"
#include "common/sqlite/sqlite.h"
#include "tests/testing/server_process.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::storage {
namespace {

using ::metaadapt::testing::StatusIs;
using ::testing::ElementsAre;
using ::testing::HasSubstr;
using ::testing::IsSupersetOf;

std::vector<std::string> Names(Database& db, const std::string& type) {
  std::vector<std::string> names;
  absl::StatusOr<Statement> q = db.PrepareUncached(absl::StrCat(
      "SELECT name FROM sqlite_master WHERE type = '", type, "' AND name NOT LIKE 'sqlite_%' "
      "ORDER BY name"));
  EXPECT_TRUE(q.ok()) << q.status();
  if (!q.ok()) return names;
  while (true) {
    absl::StatusOr<bool> row = q->Step();
    EXPECT_TRUE(row.ok()) << row.status();
    if (!row.ok() || !*row) break;
    names.emplace_back(q->ColumnText(0));
  }
  return names;
}

// The whole schema as SQL text, to tell whether a file was touched.
std::string SchemaSql(Database& db) {
  std::string sql;
  absl::StatusOr<Statement> q = db.PrepareUncached("SELECT sql FROM sqlite_master ORDER BY name");
  EXPECT_TRUE(q.ok()) << q.status();
  while (q.ok()) {
    absl::StatusOr<bool> row = q->Step();
    if (!row.ok() || !*row) break;
    absl::StrAppend(&sql, q->ColumnText(0), ";\n");
  }
  return sql;
}

class SchemaTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = metaadapt::testing::MakeTempDir("schema_test");
    ASSERT_FALSE(dir_.empty());
    path_ = dir_ + "/test.db";
  }
  void TearDown() override { std::filesystem::remove_all(dir_); }
  std::unique_ptr<Database> Open() {
    absl::StatusOr<std::unique_ptr<Database>> db = Database::Open(path_, OpenOptions());
    EXPECT_TRUE(db.ok()) << db.status();
    return db.ok() ? *std::move(db) : nullptr;
  }

  std::string dir_, path_;
};

TEST_F(SchemaTest, FreshFileMigratesToTheLatestVersionWithAllTables) {
  std::unique_ptr<Database> db = Open();
  ASSERT_NE(db, nullptr);
  ASSERT_OK_AND_ASSIGN(int before, SchemaVersion(*db));
  EXPECT_EQ(before, 0);
  ASSERT_OK(Migrate(*db));
  ASSERT_OK_AND_ASSIGN(int after, SchemaVersion(*db));
  EXPECT_EQ(after, LatestSchemaVersion());
  EXPECT_THAT(Names(*db, "table"), IsSupersetOf({"episodes", "overrides", "steps", "tasks"}));
  EXPECT_THAT(Names(*db, "index"), IsSupersetOf({"episodes_by_task"}));
}

TEST_F(SchemaTest, LatestVersionIsAtLeastOne) { EXPECT_GE(LatestSchemaVersion(), 1); }

TEST_F(SchemaTest, MigratingTwiceChangesNothing) {
  std::unique_ptr<Database> db = Open();
  ASSERT_NE(db, nullptr);
  ASSERT_OK(Migrate(*db));
  const std::string schema = SchemaSql(*db);
  ASSERT_OK(Migrate(*db));
  EXPECT_EQ(SchemaSql(*db), schema);
  ASSERT_OK_AND_ASSIGN(int version, SchemaVersion(*db));
  EXPECT_EQ(version, LatestSchemaVersion());
}

TEST_F(SchemaTest, MigrateToVersionZeroLeavesAnEmptyFile) {
  std::unique_ptr<Database> db = Open();
  ASSERT_NE(db, nullptr);
  ASSERT_OK(Migrate(*db, 0));
  ASSERT_OK_AND_ASSIGN(int version, SchemaVersion(*db));
  EXPECT_EQ(version, 0);
  EXPECT_THAT(Names(*db, "table"), ::testing::IsEmpty());
}

TEST_F(SchemaTest, TargetVersionUnknownToThisBuildIsInvalidArgument) {
  std::unique_ptr<Database> db = Open();
  ASSERT_NE(db, nullptr);
  EXPECT_THAT(Migrate(*db, LatestSchemaVersion() + 1),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("unknown to this build")));
  ASSERT_OK_AND_ASSIGN(int version, SchemaVersion(*db));
  EXPECT_EQ(version, 0);
}

TEST_F(SchemaTest, FileFromANewerServerIsRefusedAndNotModified) {
  const int newer = LatestSchemaVersion() + 1;
  std::string schema;
  {
    std::unique_ptr<Database> db = Open();
    ASSERT_NE(db, nullptr);
    ASSERT_OK(db->Exec("CREATE TABLE future_table(x INTEGER); INSERT INTO future_table VALUES(9)"));
    ASSERT_OK(db->Exec(absl::StrCat("PRAGMA user_version=", newer)));
    schema = SchemaSql(*db);
  }
  {
    std::unique_ptr<Database> db = Open();
    ASSERT_NE(db, nullptr);
    EXPECT_THAT(Migrate(*db), StatusIs(absl::StatusCode::kFailedPrecondition,
                                       HasSubstr(absl::StrCat("schema version ", newer))));
    EXPECT_THAT(Migrate(*db, 0), StatusIs(absl::StatusCode::kFailedPrecondition, HasSubstr("newer")));
  }
  std::unique_ptr<Database> db = Open();
  ASSERT_NE(db, nullptr);
  ASSERT_OK_AND_ASSIGN(int version, SchemaVersion(*db));
  EXPECT_EQ(version, newer);
  EXPECT_EQ(SchemaSql(*db), schema);
  ASSERT_OK_AND_ASSIGN(int64_t x, db->QueryInt("SELECT x FROM future_table"));
  EXPECT_EQ(x, 9);
}

TEST_F(SchemaTest, FailedMigrationLeavesTheFileAtTheOldVersion) {
  // A table that the last CREATE of version 1 collides with: the tables
  // created before it in the same step must be rolled back too.
  std::unique_ptr<Database> db = Open();
  ASSERT_NE(db, nullptr);
  ASSERT_OK(db->Exec("CREATE TABLE overrides(x INTEGER)"));
  EXPECT_THAT(Migrate(*db), StatusIs(absl::StatusCode::kUnknown,
                                     HasSubstr("migration to schema version 1 failed")));
  ASSERT_OK_AND_ASSIGN(int version, SchemaVersion(*db));
  EXPECT_EQ(version, 0);
  EXPECT_THAT(Names(*db, "table"), ElementsAre("overrides"));
  // The connection is not left inside a transaction.
  ASSERT_OK_AND_ASSIGN(Transaction txn, Transaction::Begin(*db));
  ASSERT_OK(txn.Commit());
}

TEST_F(SchemaTest, LatestSchemaEnforcesForeignKeysAndCascades) {
  std::unique_ptr<Database> db = Open();
  ASSERT_NE(db, nullptr);
  ASSERT_OK(Migrate(*db));
  EXPECT_FALSE(db->Exec("INSERT INTO episodes(id, episode_key, task_id, trial, source, "
                        "policy_version, labels, start_time_ns) VALUES(1, 'e', 99, 0, 1, 0, x'', 0)")
                   .ok())
      << "an episode of a missing task was accepted";
  ASSERT_OK(db->Exec(
      "INSERT INTO tasks(id, name, split, action_count, labels, create_time_ns) "
      "VALUES(1, 't', 1, 5, x'', 0);"
      "INSERT INTO episodes(id, episode_key, task_id, trial, source, policy_version, labels, "
      "start_time_ns) VALUES(1, 'e', 1, 0, 1, 0, x'', 0);"
      "INSERT INTO steps(episode_id, idx, timestamp_ns, expert_in_control, content_hash, obs_kind, "
      "obs_width, obs_height, obs) VALUES(1, 0, 0, 0, 0, 4, 0, 0, x'0000803f');"
      "INSERT INTO overrides(episode_id, step_index, kind, reason) VALUES(1, 0, 1, 'r');"
      "DELETE FROM episodes WHERE id = 1;"));
  ASSERT_OK_AND_ASSIGN(int64_t steps, db->QueryInt("SELECT COUNT(*) FROM steps"));
  ASSERT_OK_AND_ASSIGN(int64_t overrides, db->QueryInt("SELECT COUNT(*) FROM overrides"));
  EXPECT_EQ(steps, 0);
  EXPECT_EQ(overrides, 0);
}

// ---- every earlier version migrates to the latest, keeping its data ----
//
// kSeeds[v] writes rows valid at schema version v and returns a check that
// they survived migration to the latest version. When a migration is added,
// add the seed of the version it migrates from; the test below fails until
// then.
struct Seed {
  std::function<absl::Status(Database&)> write;
  std::function<void(Database&)> check;
};

const std::vector<Seed>& Seeds() {
  static const auto* seeds = new std::vector<Seed>{
      // Version 0: an empty file. Nothing to keep.
      {[](Database&) { return absl::OkStatus(); }, [](Database&) {}},
      // Version 1: a task, an episode with its shape, a step, an override.
      {[](Database& db) {
         return db.Exec(
             "INSERT INTO tasks(id, name, split, action_count, labels, create_time_ns) "
             "VALUES(3, 'seed-task', 2, 5, x'0a01', 11);"
             "INSERT INTO episodes(id, episode_key, task_id, trial, source, policy_version, "
             "labels, obs_kind, obs_width, obs_height, obs_channels, feature_dim, ended, "
             "final_step_count, start_time_ns, end_time_ns) "
             "VALUES(7, 'seed-episode', 3, 2, 2, 4, x'', 1, 8, 6, 3, 0, 1, 1, 100, 200);"
             "INSERT INTO steps(episode_id, idx, timestamp_ns, expert_action, agent_action, "
             "expert_in_control, content_hash, obs_kind, obs_width, obs_height, obs) "
             "VALUES(7, 0, 123, 4, NULL, 1, -2, 1, 8, 6, x'89504e47');"
             "INSERT INTO overrides(episode_id, step_index, kind, reason) "
             "VALUES(7, 0, 1, 'on_grass');");
       },
       [](Database& db) {
         auto query = [&](const char* sql) { return db.QueryInt(sql).value_or(-1000); };
         EXPECT_EQ(query("SELECT COUNT(*) FROM tasks WHERE name = 'seed-task' AND split = 2"), 1);
         EXPECT_EQ(query("SELECT task_id FROM episodes WHERE episode_key = 'seed-episode'"), 3);
         EXPECT_EQ(query("SELECT content_hash FROM steps WHERE episode_id = 7 AND idx = 0"), -2);
         EXPECT_EQ(query("SELECT length(obs) FROM steps WHERE episode_id = 7"), 4);
         EXPECT_EQ(query("SELECT expert_action FROM steps WHERE episode_id = 7"), 4);
         EXPECT_EQ(query("SELECT COUNT(*) FROM overrides WHERE reason = 'on_grass'"), 1);
       }},
      // Version 2: adds a job, a policy version and a task's importance weights.
      {[](Database& db) {
         return db.Exec(
             "INSERT INTO tasks(id, name, split, action_count, labels, create_time_ns) "
             "VALUES(4, 'seed-test', 2, 5, x'', 12);"
             "INSERT INTO jobs(id, task, state, job, create_time_ns) "
             "VALUES('job-1', 'seed-test', 3, x'0a056a6f622d31', 13);"
             "INSERT INTO policies(task, version, action_count, state_dim, parameters, provenance, "
             "create_time_ns) VALUES('', 1, 5, 2, x'0000803f', x'', 14);"
             "INSERT INTO importance_weights(task, job_id, policy_version, sharing, logit_keys, "
             "logits, row_keys, row_logits, row_weights, update_time_ns) "
             "VALUES('seed-test', 'job-1', 1, 1, x'', x'', x'', x'', x'', 15);");
       },
       [](Database& db) {
         auto query = [&](const char* sql) { return db.QueryInt(sql).value_or(-1000); };
         EXPECT_EQ(query("SELECT state FROM jobs WHERE id = 'job-1'"), 3);
         EXPECT_EQ(query("SELECT length(parameters) FROM policies WHERE task = '' AND version = 1"), 4);
         // Policies from before version 4 take raw states.
         EXPECT_EQ(query("SELECT state_standardization IS NULL FROM policies WHERE task = '' "
                         "AND version = 1"),
                   1);
         EXPECT_EQ(query("SELECT policy_version FROM importance_weights WHERE task = 'seed-test'"), 1);
       }},
      // Version 3: adds a world model and a cached state of the version-1
      // seed's step.
      {[](Database& db) {
         return db.Exec(
             "INSERT INTO tasks(id, name, split, action_count, labels, create_time_ns) "
             "VALUES(5, 'seed-wm-task', 1, 5, x'', 16);"
             "INSERT INTO episodes(id, episode_key, task_id, trial, source, policy_version, "
             "labels, start_time_ns) VALUES(8, 'seed-wm-episode', 5, 0, 1, 0, x'', 17);"
             "INSERT INTO world_models(version, job_id, state_dim, header, model, model_xxh64, "
             "reconstruction_sheet, create_time_ns) VALUES(1, 'job-2', 2, x'', x'0801', 5, NULL, 18);"
             "INSERT INTO step_states(world_model_version, episode_id, idx, state) "
             "VALUES(1, 8, 0, x'0000803f0000803f');");
       },
       [](Database& db) {
         auto query = [&](const char* sql) { return db.QueryInt(sql).value_or(-1000); };
         EXPECT_EQ(query("SELECT state_dim FROM world_models WHERE version = 1"), 2);
         EXPECT_EQ(query("SELECT length(state) FROM step_states WHERE episode_id = 8"), 8);
       }},
      // Version 4: a policy on standardised states keeps its statistics.
      {[](Database& db) {
         return db.Exec(
             "INSERT INTO policies(task, version, action_count, state_dim, parameters, provenance, "
             "create_time_ns, state_standardization) "
             "VALUES('seed-test', 1, 5, 1, x'0000803f', x'', 19, x'0a040000803f12040000803f');");
       },
       [](Database& db) {
         auto query = [&](const char* sql) { return db.QueryInt(sql).value_or(-1000); };
         EXPECT_EQ(query("SELECT length(state_standardization) FROM policies "
                         "WHERE task = 'seed-test' AND version = 1"),
                   12);
       }},
      // Version 5: a bearer token, revoked, with its salt and hash.
      {[](Database& db) {
         return db.Exec(
             "INSERT INTO tokens(id, name, role, tasks, salt, hash, create_time_ns, revoke_time_ns) "
             "VALUES('0123456789ab', 'seed-robot', 1, x'', x'00112233', x'44556677', 20, 21);");
       },
       [](Database& db) {
         auto query = [&](const char* sql) { return db.QueryInt(sql).value_or(-1000); };
         EXPECT_EQ(query("SELECT revoke_time_ns FROM tokens WHERE id = '0123456789ab'"), 21);
         EXPECT_EQ(query("SELECT length(hash) FROM tokens WHERE name = 'seed-robot'"), 4);
       }},
      // Version 6: labelled and unlabelled steps, counted through the
      // partial index of labelled steps, which the count's plan must use
      // (without it the count reads every step row, frames and all).
      {[](Database& db) {
         return db.Exec(
             "INSERT INTO tasks(id, name, split, action_count, labels, create_time_ns) "
             "VALUES(9, 'seed-labels', 1, 5, x'', 22);"
             "INSERT INTO episodes(id, episode_key, task_id, trial, source, policy_version, "
             "labels, start_time_ns) VALUES(12, 'seed-labels-episode', 9, 0, 1, 0, x'', 23);"
             "INSERT INTO steps(episode_id, idx, timestamp_ns, expert_action, agent_action, "
             "expert_in_control, content_hash, obs_kind, obs_width, obs_height, obs) VALUES"
             "(12, 0, 1, 2, NULL, 0, 1, 2, 0, 0, x'00'), (12, 1, 2, NULL, 3, 0, 2, 2, 0, 0, x'00'),"
             "(12, 2, 3, 0, NULL, 1, 3, 2, 0, 0, x'00');");
       },
       [](Database& db) {
         constexpr char kCount[] =
             "SELECT COUNT(*) FROM steps s WHERE s.episode_id = 12 AND s.expert_action IS NOT NULL";
         EXPECT_EQ(db.QueryInt(kCount).value_or(-1000), 2);
         ASSERT_OK_AND_ASSIGN(StatementLease plan, db.Prepare(absl::StrCat("EXPLAIN QUERY PLAN ", kCount)));
         ASSERT_OK_AND_ASSIGN(bool row, plan->Step());
         ASSERT_TRUE(row);
         EXPECT_THAT(std::string(plan->ColumnText(3)), HasSubstr("USING COVERING INDEX steps_labelled"));
       }},
  };
  return *seeds;
}

class MigrationFromVersionTest : public SchemaTest, public ::testing::WithParamInterface<int> {};

TEST_P(MigrationFromVersionTest, ReachesTheLatestVersionKeepingTheData) {
  const int from = GetParam();
  ASSERT_LT(from, static_cast<int>(Seeds().size()))
      << "no seed data for schema version " << from << ": add one to Seeds()";
  {
    std::unique_ptr<Database> db = Open();
    ASSERT_NE(db, nullptr);
    ASSERT_OK(Migrate(*db, from));
    ASSERT_OK_AND_ASSIGN(int version, SchemaVersion(*db));
    ASSERT_EQ(version, from);
    ASSERT_OK(Seeds()[from].write(*db));
  }
  std::unique_ptr<Database> db = Open();  // as a new server would find the file
  ASSERT_NE(db, nullptr);
  ASSERT_OK(Migrate(*db));
  ASSERT_OK_AND_ASSIGN(int version, SchemaVersion(*db));
  EXPECT_EQ(version, LatestSchemaVersion());
  EXPECT_THAT(Names(*db, "table"), IsSupersetOf({"episodes", "overrides", "steps", "tasks"}));
  Seeds()[from].check(*db);
  ASSERT_OK_AND_ASSIGN(StatementLease integrity, db->Prepare("PRAGMA integrity_check"));
  ASSERT_OK_AND_ASSIGN(bool row, integrity->Step());
  ASSERT_TRUE(row);
  EXPECT_EQ(integrity->ColumnText(0), "ok");
}

INSTANTIATE_TEST_SUITE_P(EveryEarlierVersion, MigrationFromVersionTest,
                         ::testing::Range(0, LatestSchemaVersion()),
                         [](const ::testing::TestParamInfo<int>& info) {
                           return absl::StrCat("FromVersion", info.param);
                         });

TEST_F(SchemaTest, DataWrittenAtTheLatestVersionSurvivesAnotherMigrate) {
  // Exercises the newest seed, which the parameterised test only reaches once
  // a later version exists.
  const int latest = LatestSchemaVersion();
  ASSERT_LT(latest, static_cast<int>(Seeds().size())) << "no seed data for schema version " << latest;
  std::unique_ptr<Database> db = Open();
  ASSERT_NE(db, nullptr);
  ASSERT_OK(Migrate(*db));
  ASSERT_OK(Seeds()[latest].write(*db));
  ASSERT_OK(Migrate(*db));
  Seeds()[latest].check(*db);
}

}  // namespace
}  // namespace metaadapt::storage
