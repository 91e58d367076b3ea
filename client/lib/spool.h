// Spool: the Recorder's outbox on disk, so that what the server has not yet
// acknowledged survives a dropped network, a killed client and a reboot.
//
// A SQLite file (WAL) with two tables:
//   episodes  one row per episode not yet acknowledged as ended: its start,
//             and how many steps and overrides were added and whether its
//             end was (so that a restarted client knows where to go on);
//   messages  the steps, overrides and ends not yet acknowledged, each the
//             serialized v1::RecordRequest, in the order they were added.
// Each Add commits its message and its episode's counter in one
// transaction, so the two never disagree. Acked messages are deleted; an
// episode whose end the server acknowledged is deleted with all its rows.
//
// Bounded: messages beyond max_bytes (payload bytes of unacknowledged
// messages) are refused with RESOURCE_EXHAUSTED and one log line. The
// spool keeps what it holds: the oldest data, first in line to upload, is
// never dropped to make room, and nothing that is refused was acknowledged
// to anyone. Overrides and ends are small and always admitted, so that an
// episode whose steps were cut short can still be ended.
//
// Durability: synchronous=NORMAL survives the process being killed at any
// point; sync_every_message (synchronous=FULL) also survives power loss,
// at the cost of an fsync per message.
//
// Thread safety: all methods are thread safe (one connection behind a
// mutex); the Recorder calls Add from producers, Read from its sender and
// Remove* from its ack reader.
#ifndef METAADAPT_CLIENT_LIB_SPOOL_H_
#define METAADAPT_CLIENT_LIB_SPOOL_H_

#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "absl/base/thread_annotations.h"
#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/synchronization/mutex.h"
#include "metaadapt/v1/demonstration.pb.h"

namespace metaadapt::storage {
class Database;
class FileLock;
}  // namespace metaadapt::storage

namespace metaadapt::client {

struct SpoolOptions {
  std::string path;
  int64_t max_bytes = int64_t{1} << 30;  // 1 GiB of unacknowledged payload
  bool sync_every_message = false;
};

class Spool {
 public:
  enum class Kind { kStep = 1, kOverride = 2, kEnd = 3 };

  struct Episode {
    v1::EpisodeStart start;
    int64_t steps_added = 0;
    int64_t overrides_added = 0;
    bool end_added = false;
  };
  struct Message {
    int64_t id = 0;  // > 0, increasing in the order added
    std::string episode_id;
    Kind kind = Kind::kStep;
    int64_t ordinal = 0;  // step index, or the override's position in its episode
    int64_t bytes = 0;    // serialized size of the request
  };

  // Opens or creates the file. An existing spool's contents are loaded by
  // Load.
  static absl::StatusOr<std::unique_ptr<Spool>> Open(const SpoolOptions& options);
  ~Spool();
  Spool(const Spool&) = delete;
  Spool& operator=(const Spool&) = delete;

  // Everything held, episodes in the order they were started and messages
  // in the order they were added (payloads are read with Read).
  absl::Status Load(std::vector<Episode>* episodes, std::vector<Message>* messages);

  // A new episode (ALREADY_EXISTS if the spool holds it).
  absl::Status AddEpisode(const v1::EpisodeStart& start);
  // A step, override or end of a held episode, with its counter; returns
  // the message's id. RESOURCE_EXHAUSTED, naming the spool's path and
  // limit, for a step that does not fit.
  absl::StatusOr<int64_t> Add(Kind kind, const std::string& episode_id, int64_t ordinal,
                              const v1::RecordRequest& request);
  // The payload of a held message.
  absl::StatusOr<v1::RecordRequest> Read(int64_t id);
  // The server's ack of an episode: deletes its steps below committed_steps
  // and overrides below committed_overrides, and, once ended, the episode
  // with everything it still holds.
  absl::Status Acknowledge(const std::string& episode_id, int64_t committed_steps, int64_t committed_overrides,
                           bool ended);

  // Payload bytes of the messages held, and the limit.
  int64_t bytes() const;
  int64_t max_bytes() const { return options_.max_bytes; }
  const std::string& path() const { return options_.path; }
  // Steps refused because the spool was full, since Open.
  int64_t refused() const;

 private:
  explicit Spool(SpoolOptions options);

  const SpoolOptions options_;
  // Held while open: a second client on the same spool would upload the
  // same messages and disagree about the counters.
  std::unique_ptr<storage::FileLock> lock_;
  mutable absl::Mutex mu_;
  std::unique_ptr<storage::Database> db_ ABSL_GUARDED_BY(mu_);
  int64_t bytes_ ABSL_GUARDED_BY(mu_) = 0;
  int64_t refused_ ABSL_GUARDED_BY(mu_) = 0;
};

}  // namespace metaadapt::client

#endif  // METAADAPT_CLIENT_LIB_SPOOL_H_
