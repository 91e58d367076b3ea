// The states s = [z, h] of stored image steps under a world-model version
// (PAPER.md section 1), computed in batches and cached in SQLite
// (step_states), so that TrainPolicy and Adapt work on image episodes as on
// feature-vector ones.
//
// An episode's states are computed whole (V over its frames in batches, M
// step by step: WorldModel::EpisodeStates, the Agent's arithmetic) and only
// the missing rows are inserted, so an episode that grew since its last
// computation gets the states of its new steps, and cached ones never
// change. Episodes of feature vectors, or with frames of a size the model
// does not take, have no states: they are skipped and reported.
//
// Thread safety: all methods are thread safe; computations are serialised
// (one at a time: each uses the compute pool fully). EnsureAsync runs on
// the cache's own worker thread, never on the caller's (RPC threads).
#ifndef METAADAPT_SERVER_JOBS_STATE_CACHE_H_
#define METAADAPT_SERVER_JOBS_STATE_CACHE_H_

#include <atomic>
#include <cstdint>
#include <functional>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "absl/synchronization/mutex.h"
#include "common/thread_pool.h"
#include "server/jobs/dataset.h"
#include "server/jobs/world_model_store.h"
#include "server/storage/labelled_steps.h"
#include "server/storage/step_state_table.h"
#include "server/storage/store.h"

namespace metaadapt::jobs {

// The action M consumes at a step: the expert's while it was in control,
// else the agent's, else (an expert-only recording) the expert's label; 0
// (no-op) if the step carries none. The Agent feeds M the same.
int32_t ExecutedAction(const v1::Step& step);

// Reads the first `steps` steps of image episode `key` in index order:
// each frame decoded and preprocessed by `model` into pixels (steps *
// model.input().size() bytes, caller-owned), each executed action appended
// to *actions. Returns how many steps were read (fewer if the episode has
// fewer). Errors name the episode and step.
absl::StatusOr<int64_t> ReadEpisodeFrames(storage::Store& store, const std::string& key, int64_t steps,
                                          const world_model::WorldModel& model, uint8_t* pixels,
                                          std::vector<int32_t>* actions);

// What ReadStates serves: the episode (episodes.id) and the world-model
// version (0 resolved to the latest). NOT_FOUND names a missing episode or
// version; FAILED_PRECONDITION an episode without frames (feature vectors,
// or no steps yet) or with frames of a size the model does not take.
struct StatesTarget {
  int64_t episode_id = 0;
  int64_t version = 0;
};
absl::StatusOr<StatesTarget> ResolveStatesTarget(storage::Store& store, WorldModelStore& models,
                                                 const std::string& episode_key, int64_t version);

struct EnsureReport {
  int64_t episodes = 0;          // episodes looked at
  int64_t computed_steps = 0;    // states computed now
  int64_t cached_steps = 0;      // states that were already there
  std::vector<std::string> skipped;  // "episode 'k': reason", one per skipped episode
};

class StateCache {
 public:
  StateCache(storage::Store* store, WorldModelStore* models);
  ~StateCache();  // waits for background work

  // Server shutdown: computations stop at the next episode boundary with
  // UNAVAILABLE, and background work is dropped, so that streams waiting
  // for states end promptly.
  void Stop() { stopping_.store(true); }

  // Called after each episode with (episodes done, episodes, frames/s);
  // returns false to stop (CANCELLED).
  using Progress = std::function<bool(int64_t, int64_t, double)>;

  // Computes the missing states of `episode_ids` (episodes.id) under
  // `version` (an existing version, not 0).
  absl::StatusOr<EnsureReport> Ensure(int64_t version, const std::vector<int64_t>& episode_ids,
                                      const Progress& progress = {}) ABSL_LOCKS_EXCLUDED(mu_);
  // ... of every episode in the store.
  absl::StatusOr<EnsureReport> EnsureAll(int64_t version, const Progress& progress = {});
  // Ensure on the cache's worker thread; `done` runs there.
  void EnsureAsync(int64_t version, std::vector<int64_t> episode_ids,
                   std::function<void(absl::StatusOr<EnsureReport>)> done);

  // Stores states (row t = step t) computed elsewhere, exactly as
  // EnsureEpisode would have (WorldModel::LatentStates over the same
  // batched means); rows already cached are kept. Blocks until committed.
  absl::Status Insert(int64_t version, int64_t episode_id, learning::MatrixRM states);

  // Queues the episode's states under the latest world model (if any) on
  // the worker; returns at once (called on the store's writer thread).
  void OnEpisodeEnded(int64_t episode_id);

  // Cached states of one episode, steps [from, from + limit) (limit 0: all).
  using Row = storage::CachedState;
  absl::StatusOr<std::vector<Row>> Read(int64_t version, int64_t episode_id, int64_t from,
                                        int64_t limit);

 private:
  // The episode's missing states; adds to report.
  absl::Status EnsureEpisode(LoadedModel& model, int64_t episode_id, EnsureReport& report,
                             int64_t* frames) ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu_);

  storage::Store* const store_;
  storage::StepStateTable states_;
  WorldModelStore* const models_;
  absl::Mutex mu_;  // one computation at a time
  std::atomic<bool> stopping_{false};
  ThreadPool background_;
};

// States from a world model's cache: the labelled image steps of the tasks
// (episodes whose frames the model takes), states computed first if
// missing.
class WorldModelStateSource : public StateSource {
 public:
  WorldModelStateSource(storage::Store* store, StateCache* cache, v1::WorldModel header)
      : store_(store), steps_(store), cache_(cache), header_(std::move(header)) {}
  absl::StatusOr<Dataset> Load(const std::vector<storage::TaskRecord>& tasks) override;
  absl::StatusOr<int64_t> Count(const std::vector<storage::TaskRecord>& tasks) override;
  int64_t version() const { return header_.version(); }

 private:
  storage::Store* const store_;
  storage::LabelledSteps steps_;
  StateCache* const cache_;
  const v1::WorldModel header_;
};

}  // namespace metaadapt::jobs

#endif  // METAADAPT_SERVER_JOBS_STATE_CACHE_H_
