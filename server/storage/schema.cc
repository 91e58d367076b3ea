#include "server/storage/schema.h"

#include <array>

#include "absl/strings/str_cat.h"

namespace metaadapt::storage {
namespace {

// Version 1: tasks, episodes, steps, overrides.
//
// steps keeps the observation last in the row so that scans of labels and
// flags never touch the blob's overflow pages. episodes.id is assigned by the
// server (not AUTOINCREMENT), so that steps can be validated and queued
// before the episode's own row is committed.
constexpr char kSchemaV1[] = R"sql(
CREATE TABLE tasks(
  id INTEGER PRIMARY KEY,
  name TEXT NOT NULL UNIQUE,
  split INTEGER NOT NULL,
  action_count INTEGER NOT NULL,
  labels BLOB NOT NULL,             -- serialized metaadapt.v1.Task (labels only)
  create_time_ns INTEGER NOT NULL
);
CREATE TABLE episodes(
  id INTEGER PRIMARY KEY,
  episode_key TEXT NOT NULL UNIQUE, -- the client's episode_id
  task_id INTEGER NOT NULL REFERENCES tasks(id),
  trial INTEGER NOT NULL,
  source INTEGER NOT NULL,
  policy_version INTEGER NOT NULL,
  labels BLOB NOT NULL,             -- serialized metaadapt.v1.EpisodeStart (labels only)
  obs_kind INTEGER,                 -- NULL until the first step
  obs_width INTEGER,
  obs_height INTEGER,
  obs_channels INTEGER,
  feature_dim INTEGER,
  ended INTEGER NOT NULL DEFAULT 0,
  final_step_count INTEGER,
  start_time_ns INTEGER NOT NULL,
  end_time_ns INTEGER
);
CREATE INDEX episodes_by_task ON episodes(task_id);
CREATE TABLE steps(
  episode_id INTEGER NOT NULL REFERENCES episodes(id) ON DELETE CASCADE,
  idx INTEGER NOT NULL,
  timestamp_ns INTEGER NOT NULL,
  expert_action INTEGER,            -- NULL: unlabeled
  agent_action INTEGER,
  expert_in_control INTEGER NOT NULL,
  content_hash INTEGER NOT NULL,    -- Hash of the step's content, to recognise resends
  obs_kind INTEGER NOT NULL,
  obs_width INTEGER NOT NULL,
  obs_height INTEGER NOT NULL,
  obs BLOB NOT NULL,                -- encoded image as received, or float32 features
  PRIMARY KEY(episode_id, idx)
);
CREATE TABLE overrides(
  id INTEGER PRIMARY KEY,
  episode_id INTEGER NOT NULL REFERENCES episodes(id) ON DELETE CASCADE,
  step_index INTEGER NOT NULL,
  kind INTEGER NOT NULL,            -- metaadapt.v1.OverrideEvent.Kind
  reason TEXT NOT NULL,
  UNIQUE(episode_id, step_index, kind)
);
)sql";

// Version 2: training and adaptation jobs, versioned policies, and the
// importance weights of each test task (PAPER.md section 3: p persists per
// test task across iterations and trials).
constexpr char kSchemaV2[] = R"sql(
CREATE TABLE jobs(
  id TEXT PRIMARY KEY,
  task TEXT NOT NULL,               -- the target: a test task, or '' for the global policy
  state INTEGER NOT NULL,           -- metaadapt.v1.JobState
  job BLOB NOT NULL,                -- serialized metaadapt.v1.Job
  create_time_ns INTEGER NOT NULL
);
CREATE INDEX jobs_by_task ON jobs(task);
CREATE TABLE policies(
  task TEXT NOT NULL,               -- '' for the global theta*
  version INTEGER NOT NULL,
  action_count INTEGER NOT NULL,
  state_dim INTEGER NOT NULL,
  parameters BLOB NOT NULL,         -- float32 theta, action_count * (state_dim + 1)
  provenance BLOB NOT NULL,         -- serialized metaadapt.v1.PolicyProvenance
  create_time_ns INTEGER NOT NULL,
  PRIMARY KEY(task, version)
);
CREATE TABLE importance_weights(
  task TEXT PRIMARY KEY,            -- the test task
  job_id TEXT NOT NULL,
  policy_version INTEGER NOT NULL,
  sharing INTEGER NOT NULL,         -- metaadapt.v1.WeightSharing
  logit_keys BLOB NOT NULL,         -- int64 per logit: step key, episode id or task id
  logits BLOB NOT NULL,             -- float32 p, one per logit
  row_keys BLOB NOT NULL,           -- int64 step key (episode id << 24 | index) per D_train row
  row_logits BLOB NOT NULL,         -- float32 p of each row's logit
  row_weights BLOB NOT NULL,        -- float32 P per row
  update_time_ns INTEGER NOT NULL
);
)sql";

// Version 3: world models (PAPER.md section 1) and the states they give
// every stored step, cached per world-model version.
constexpr char kSchemaV3[] = R"sql(
CREATE TABLE world_models(
  version INTEGER PRIMARY KEY,      -- 1, 2, 3, ...
  job_id TEXT NOT NULL,
  state_dim INTEGER NOT NULL,
  header BLOB NOT NULL,             -- serialized metaadapt.v1.WorldModel without parameters
  model BLOB NOT NULL,              -- serialized metaadapt.v1.WorldModel, parameters included
  model_xxh64 INTEGER NOT NULL,     -- XXH64 of model, as GetWorldModel announces it
  reconstruction_sheet BLOB,        -- PNG: frames beside their decodings
  create_time_ns INTEGER NOT NULL
);
CREATE TABLE step_states(
  world_model_version INTEGER NOT NULL REFERENCES world_models(version) ON DELETE CASCADE,
  episode_id INTEGER NOT NULL REFERENCES episodes(id) ON DELETE CASCADE,
  idx INTEGER NOT NULL,
  state BLOB NOT NULL,              -- float32 s, state_dim values
  PRIMARY KEY(world_model_version, episode_id, idx)
) WITHOUT ROWID;
CREATE INDEX step_states_by_episode ON step_states(episode_id);
)sql";

// Version 4: the statistics a policy's states are standardised with
// (serialized metaadapt.v1.StateStandardization; NULL: raw states).
constexpr char kSchemaV4[] = R"sql(
ALTER TABLE policies ADD COLUMN state_standardization BLOB;
)sql";

// Version 5: bearer tokens (metaadapt.v1.AuthService), the secret kept only
// as a salted SHA-256.
constexpr char kSchemaV5[] = R"sql(
CREATE TABLE tokens(
  id TEXT PRIMARY KEY,              -- public id, the bearer string's middle part
  name TEXT NOT NULL,
  role INTEGER NOT NULL,            -- metaadapt.v1.Role
  tasks BLOB NOT NULL,              -- serialized metaadapt.v1.Token (its tasks only)
  salt BLOB NOT NULL,               -- 16 random bytes
  hash BLOB NOT NULL,               -- SHA-256(salt || secret)
  create_time_ns INTEGER NOT NULL,
  revoke_time_ns INTEGER            -- NULL: valid
);
)sql";

// Version 6: the labelled steps of each episode, as a covering index
// (expert_action in it, so that the count needs no row). Episode
// listings and GetStats count them per episode and task; without it the
// count reads every step row (a page each with a 64x64 frame): 0.6 to 1 s
// on 100k steps, held as a read transaction that keeps the WAL from being
// checkpointed, while the plain step count reads the primary key's index.
constexpr char kSchemaV6[] = R"sql(
CREATE INDEX steps_labelled ON steps(episode_id, expert_action) WHERE expert_action IS NOT NULL;
)sql";

constexpr std::array<const char*, 6> kMigrations = {kSchemaV1, kSchemaV2, kSchemaV3,
                                                    kSchemaV4, kSchemaV5, kSchemaV6};

}  // namespace

int LatestSchemaVersion() { return static_cast<int>(kMigrations.size()); }

absl::StatusOr<int> SchemaVersion(Database& db) {
  absl::StatusOr<int64_t> version = db.QueryInt("PRAGMA user_version");
  if (!version.ok()) return version.status();
  return static_cast<int>(*version);
}

absl::Status Migrate(Database& db, int target_version) {
  if (target_version < 0) target_version = LatestSchemaVersion();
  if (target_version > LatestSchemaVersion()) {
    return absl::InvalidArgumentError(absl::StrCat("schema version ", target_version,
                                                   " is unknown to this build (latest ",
                                                   LatestSchemaVersion(), ")"));
  }
  absl::StatusOr<int> current = SchemaVersion(db);
  if (!current.ok()) return current.status();
  if (*current > LatestSchemaVersion()) {
    return absl::FailedPreconditionError(absl::StrCat(
        "database '", db.path(), "' has schema version ", *current,
        ", newer than this server's ", LatestSchemaVersion(), ": upgrade metaadapt-server"));
  }
  for (int version = *current; version < target_version; ++version) {
    absl::StatusOr<Transaction> txn = Transaction::Begin(db);
    if (!txn.ok()) return txn.status();
    if (absl::Status s = db.Exec(kMigrations[version]); !s.ok()) {
      return absl::Status(s.code(), absl::StrCat("migration to schema version ", version + 1,
                                                 " failed: ", s.message()));
    }
    if (absl::Status s = db.Exec(absl::StrCat("PRAGMA user_version=", version + 1)); !s.ok()) {
      return s;
    }
    if (absl::Status s = txn->Commit(); !s.ok()) return s;
  }
  return absl::OkStatus();
}

}  // namespace metaadapt::storage
