// The live state of the episodes being recorded, shared by every Record
// stream that writes to them.
//
// An EpisodeState is what validation needs without a database read: the
// shape the first step fixed, the content hash of every accepted step (to
// recognise resends), the accepted overrides, and how much of it is
// committed. "Accepted" runs ahead of "committed" by the writes still queued
// in the store.
//
// Ownership: the registry maps episode ids to weak pointers; Record streams
// that have an episode open, and queued writes, hold shared pointers. When
// the last one lets go, the state is dropped and is reloaded from SQLite
// the next time it is needed, so the registry holds only what is in use.
//
// Thread safety: EpisodeRegistry is thread safe. An EpisodeState's fields
// are guarded by its own mu.
#ifndef METAADAPT_SERVER_SERVICE_EPISODE_REGISTRY_H_
#define METAADAPT_SERVER_SERVICE_EPISODE_REGISTRY_H_

#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "absl/base/thread_annotations.h"
#include "absl/container/flat_hash_map.h"
#include "absl/status/statusor.h"
#include "absl/synchronization/mutex.h"
#include "metaadapt/v1/demonstration.pb.h"
#include "server/storage/store.h"

namespace metaadapt::service {

struct EpisodeState {
  EpisodeState(int64_t id, storage::TaskRecord task, v1::EpisodeStart start)
      : id(id), task(std::move(task)), start(std::move(start)) {}

  const int64_t id;                 // episodes.id
  const storage::TaskRecord task;
  const v1::EpisodeStart start;     // as first recorded

  absl::Mutex mu;
  std::optional<storage::EpisodeShape> shape ABSL_GUARDED_BY(mu);
  // hashes[i]: content hash of accepted step i.
  std::vector<uint64_t> hashes ABSL_GUARDED_BY(mu);
  std::vector<v1::OverrideEvent> overrides ABSL_GUARDED_BY(mu);  // accepted, in order
  int64_t committed_steps ABSL_GUARDED_BY(mu) = 0;
  int64_t committed_overrides ABSL_GUARDED_BY(mu) = 0;
  bool end_accepted ABSL_GUARDED_BY(mu) = false;
  bool ended ABSL_GUARDED_BY(mu) = false;  // EpisodeEnd committed
  int open_streams ABSL_GUARDED_BY(mu) = 0;
  bool deleting ABSL_GUARDED_BY(mu) = false;
  // Not OK once a queued write failed or the episode was deleted: the
  // accepted state no longer matches the file. It is the failure as the
  // stream that queued the write reports it, so that any request the
  // episode refuses after it names the same cause with the same code,
  // whichever of the two ends the stream first.
  absl::Status poison ABSL_GUARDED_BY(mu);

  v1::RecordAck Ack() ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu);
};

// Two starts describe the same episode if everything but the id matches:
// task, trial, source, policy version and labels. ALREADY_EXISTS naming the
// first field that differs, with both values. Used for a start on a new
// stream (against the stored episode) and a repeated start on the same one.
// name_task: an id of another task names it (not to a caller bound to tasks).
absl::Status SameStart(const v1::EpisodeStart& existing, const v1::EpisodeStart& request, bool name_task = true);

class EpisodeRegistry {
 public:
  explicit EpisodeRegistry(storage::Store* store) : store_(store) {}

  // The live state, or loaded from the store; nullptr if there is no such
  // episode.
  absl::StatusOr<std::shared_ptr<EpisodeState>> Find(const std::string& episode_id)
      ABSL_LOCKS_EXCLUDED(mu_);

  struct Opened {
    std::shared_ptr<EpisodeState> state;
    bool created = false;  // a new episode: its row insert is queued
  };
  // Opens an episode for a Record stream (incrementing open_streams): the
  // existing one if `start` matches it, or a new one whose row is queued for
  // insertion: make_done(state) gives the callback for that insert (it is
  // not called for an existing episode). Errors: NOT_FOUND (task),
  // ALREADY_EXISTS (the id is taken with other settings), UNAVAILABLE
  // (being deleted).
  using MakeDone = std::function<storage::Store::Done(std::shared_ptr<EpisodeState>)>;
  // name_task: whether an ALREADY_EXISTS for an id of another task names
  // that task (not to a caller bound to tasks).
  absl::StatusOr<Opened> Open(const v1::EpisodeStart& start, const MakeDone& make_done, bool name_task = true)
      ABSL_LOCKS_EXCLUDED(mu_);

  // Deletes an episode unless a Record stream still writes to it.
  void Delete(const std::string& episode_id,
              std::function<void(absl::StatusOr<v1::DeleteEpisodeResponse>)> done)
      ABSL_LOCKS_EXCLUDED(mu_);

  // Forgets a state (after a failed write), so that it is reloaded.
  void Evict(const std::shared_ptr<EpisodeState>& state) ABSL_LOCKS_EXCLUDED(mu_);

 private:
  absl::StatusOr<std::shared_ptr<EpisodeState>> FindLocked(const std::string& episode_id)
      ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu_);

  storage::Store* const store_;
  absl::Mutex mu_;  // guards live_
  absl::flat_hash_map<std::string, std::weak_ptr<EpisodeState>> live_ ABSL_GUARDED_BY(mu_);
};

}  // namespace metaadapt::service

#endif  // METAADAPT_SERVER_SERVICE_EPISODE_REGISTRY_H_
