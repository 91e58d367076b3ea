// The database schema and its migrations, by PRAGMA user_version.
//
// Version N is reached from N-1 by kMigrations[N-1]; a fresh file runs all
// of them in order. A file newer than this build is refused (the server
// must not write to a schema it does not know).
#ifndef METAADAPT_SERVER_STORAGE_SCHEMA_H_
#define METAADAPT_SERVER_STORAGE_SCHEMA_H_

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "common/sqlite/sqlite.h"
#include "server/storage/types.h"

namespace metaadapt::storage {

// The version this build writes.
int LatestSchemaVersion();

absl::StatusOr<int> SchemaVersion(Database& db);

// Migrates to target_version (default: latest), one transaction per step, so
// that a crash leaves the file at a whole version.
absl::Status Migrate(Database& db, int target_version = -1);

// The statement the writer inserts steps with; the ingest benchmark's bare
// SQLite baseline uses the same one.
inline constexpr char kInsertStepSql[] =
    "INSERT INTO steps(episode_id, idx, timestamp_ns, expert_action, agent_action, "
    "expert_in_control, content_hash, obs_kind, obs_width, obs_height, obs) "
    "VALUES(?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)";

}  // namespace metaadapt::storage

#endif  // METAADAPT_SERVER_STORAGE_SCHEMA_H_
