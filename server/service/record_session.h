// The protocol of one Record stream, without gRPC: validates each request
// against the episode's live state, queues the writes, and reports acks as
// the writer commits them. RecordReactor (demonstration_service.cc) wires it
// to a stream; the unit tests drive it directly.
//
// Two stages per request, so that decoding frames never holds up the
// stream nor runs on a gRPC thread:
//   1. Prevalidate (no state): decode images, check feature vectors, hash
//      the content. Runs on the ingest pool, several requests (and chunks of
//      one StepBatch) at once.
//   2. Apply (in request order): the checks that need the episode's state
//      (index, shape, duplicates, override order), then queue the writes.
//      A sequencer applies requests strictly in the order they were
//      submitted, whichever pool thread finishes prevalidating first.
// The first request that fails ends the session: later ones are dropped.
//
// Every ack is produced by a write callback (for a request that writes
// nothing, an empty barrier write), so acks arrive in request order and an
// ack never reports something that is not durable.
//
// Thread safety: Submit() and SubmitClose() are called by one thread at a
// time (the stream's reads are sequential); Handle() is the synchronous
// form for tests and must not be mixed with Submit(). Sink callbacks run on
// pool and writer threads with the session's mutex held, so a Sink must not
// call back into the session (other than the counters).
//
// Lock order of the ingest path, outermost first. A thread holding one of
// these may take only those below it; the leaves are never nested.
//   1. DemonstrationServiceImpl::mu_   (the service's streams; BeginShutdown)
//   2. RecordSession::apply_mu_        (the sequencer: Apply runs under it)
//   3. EpisodeRegistry::mu_            (live episodes; Open, Find, Evict)
//   4. EpisodeState::mu                (one episode's shape, hashes, counts)
//   5. RecordSession::mu_              (the sink; held while calling it)
//   6. RecordReactor::mu_              (the stream's buffers; taken by the sink)
//   7. leaves: ThreadPool's mutex, Store::queue_mu_, tasks_mu_, readers_mu_,
//      stats_mu_ (Submit schedules on the pool under 6; Apply and Open
//      enqueue writes under 2 and 3, never under 4).
// Two rules keep callbacks out of it: the Store runs a write's `done` on its
// writer thread with none of its own locks held (never inline in the caller,
// which may hold 2 and 3), and a write's `done` takes 4, releases it, then
// 3 (Evict), then 5 -> 6, one after another. RecordReactor calls gRPC
// (StartWrite, Finish) under 6, which is safe because gRPC never runs a
// reactor's callbacks inline in those calls.
#ifndef METAADAPT_SERVER_SERVICE_RECORD_SESSION_H_
#define METAADAPT_SERVER_SERVICE_RECORD_SESSION_H_

#include <atomic>
#include <map>
#include <memory>
#include <string>
#include <vector>

#include "absl/base/thread_annotations.h"
#include "absl/container/flat_hash_map.h"
#include "absl/status/status.h"
#include "absl/synchronization/mutex.h"
#include "common/observation.h"
#include "common/thread_pool.h"
#include "metaadapt/v1/demonstration.pb.h"
#include "server/service/episode_registry.h"
#include "server/storage/store.h"

namespace metaadapt::service {

struct RecordLimits {
  ImageLimits image;
  // Steps one episode may hold (--max_episode_steps); a step beyond it is
  // RESOURCE_EXHAUSTED naming the flag. At most storage::kMaxStepIndex + 1.
  int64_t max_episode_steps = int64_t{1} << 24;
  // Episodes one stream may have started and not ended at once
  // (--max_open_episodes_per_stream): each holds its validation state (a
  // hash per step) while open. One more start is RESOURCE_EXHAUSTED.
  int max_open_episodes_per_stream = 64;
  int max_feature_dim = 65536;
  int max_labels = 64;
  int max_label_bytes = 1024;
  int max_reason_bytes = 256;
};

class RecordSession : public std::enable_shared_from_this<RecordSession> {
 public:
  class Sink {
   public:
    virtual ~Sink() = default;
    // A durable ack to send to the client.
    virtual void OnAck(const v1::RecordAck& ack) = 0;
    // A request was refused, or a queued write failed: the stream must end
    // with this status (once everything before it is acked).
    virtual void OnFailed(const absl::Status& status) = 0;
    // Something completed: a request was applied or a write committed; the
    // sink may re-check in_flight() and pending().
    virtual void OnProgress() = 0;
  };

  // pool: where prevalidation runs (nullptr: inline, on the caller - for
  // direct use without a reactor, as the unit tests do: a reactor calls
  // Submit under its own mutex, which an inline Apply would take again).
  RecordSession(storage::Store* store, EpisodeRegistry* registry, ThreadPool* pool,
                RecordLimits limits)
      : store_(store), registry_(registry), pool_(pool), limits_(limits) {}
  ~RecordSession();

  // Called with episodes.id when an episode's end commits (writer thread).
  // Set before the first Submit.
  void set_on_episode_ended(std::function<void(int64_t)> f) { on_episode_ended_ = std::move(f); }
  // The tasks the stream's token is bound to (empty: every task; the
  // reactor refuses a start of another task). A ResumeQuery for another
  // task's episode is answered as for an unknown one, and a start that
  // reuses another task's episode id does not name that task: a bound
  // client learns nothing of other tasks. Set before the first Submit.
  void set_bound_tasks(std::vector<std::string> tasks) { bound_tasks_ = std::move(tasks); }

  // Sets or clears (nullptr) the sink. Clearing waits for a running
  // callback to return; after it, no callback reaches the old sink.
  void SetSink(Sink* sink) ABSL_LOCKS_EXCLUDED(mu_);

  // Queues a request: prevalidated on the pool, then applied in order.
  // Errors arrive through Sink::OnFailed.
  void Submit(std::unique_ptr<v1::RecordRequest> request);
  // Queues the stream's end: once every request before it is applied, the
  // episodes it opened are released (see Close).
  void SubmitClose();

  // Synchronous form (tests): prevalidates and applies at once. A non-OK
  // status names the field, the episode and the step index; nothing is
  // queued for the refused part of the request.
  absl::Status Handle(const v1::RecordRequest& request);

  // Requests submitted and not yet applied (or dropped).
  int in_flight() const { return in_flight_.load(); }
  // Writes queued and not yet completed.
  int pending() const { return pending_.load(); }

  // Releases the episodes this stream had open (so DeleteEpisode may remove
  // them) and drops whatever is still in flight. Idempotent.
  void Close() ABSL_LOCKS_EXCLUDED(apply_mu_);

 private:
  // What prevalidation learnt about one step's observation.
  struct Checked {
    absl::Status status;
    uint64_t hash = 0;
    storage::EpisodeShape shape;
  };
  struct Job {
    int64_t seq = 0;
    std::unique_ptr<v1::RecordRequest> request;  // null: the close marker
    std::vector<Checked> checked;                // one per step
    std::atomic<int> chunks_left{0};
  };

  Checked Prevalidate(const v1::Step& step) const;
  void Prevalidated(std::shared_ptr<Job> job) ABSL_LOCKS_EXCLUDED(apply_mu_);
  absl::Status Apply(const v1::RecordRequest& request, const std::vector<Checked>& checked)
      ABSL_EXCLUSIVE_LOCKS_REQUIRED(apply_mu_);
  void CloseLocked() ABSL_EXCLUSIVE_LOCKS_REQUIRED(apply_mu_);

  absl::Status ApplyStart(const v1::EpisodeStart& start) ABSL_EXCLUSIVE_LOCKS_REQUIRED(apply_mu_);
  // Validates one step against its episode; on success either fills `row`
  // (a new step) or leaves row->episode_id 0 (an identical resend).
  absl::Status ApplyStep(const v1::Step& step, const Checked& checked,
                         std::shared_ptr<EpisodeState>* state, storage::StepRow* row)
      ABSL_EXCLUSIVE_LOCKS_REQUIRED(apply_mu_);
  absl::Status ApplySteps(const std::vector<const v1::Step*>& steps,
                          const std::vector<Checked>& checked)
      ABSL_EXCLUSIVE_LOCKS_REQUIRED(apply_mu_);
  absl::Status ApplyOverride(const v1::OverrideEvent& event) ABSL_EXCLUSIVE_LOCKS_REQUIRED(apply_mu_);
  absl::Status ApplyEnd(const v1::EpisodeEnd& end) ABSL_EXCLUSIVE_LOCKS_REQUIRED(apply_mu_);
  absl::Status ApplyQuery(const v1::ResumeQuery& query) ABSL_EXCLUSIVE_LOCKS_REQUIRED(apply_mu_);

  // The episode as opened on this stream, or FAILED_PRECONDITION.
  absl::StatusOr<std::shared_ptr<EpisodeState>> OpenEpisode(const std::string& field,
                                                            const std::string& episode_id)
      ABSL_EXCLUSIVE_LOCKS_REQUIRED(apply_mu_);
  // A callback for a queued write that, once it completes, updates the
  // state with `commit` (called with state->mu held: it may write the
  // fields that mu guards) and sends the episode's ack.
  storage::Store::Done AfterWrite(std::shared_ptr<EpisodeState> state,
                                  std::function<void(EpisodeState&)> commit);
  void Completed(const std::shared_ptr<EpisodeState>& state, const absl::Status& status,
                 const std::function<void(EpisodeState&)>& commit) ABSL_LOCKS_EXCLUDED(mu_);
  // An ack that does not refer to an episode's state (unknown episode).
  void QueueUnknownAck(const std::string& episode_id);
  void Report(const absl::Status& status) ABSL_LOCKS_EXCLUDED(mu_);

  storage::Store* const store_;
  EpisodeRegistry* const registry_;
  ThreadPool* const pool_;
  const RecordLimits limits_;
  std::function<void(int64_t)> on_episode_ended_;
  std::vector<std::string> bound_tasks_;
  std::atomic<int> pending_{0};
  std::atomic<int> in_flight_{0};
  int64_t next_seq_ = 0;  // the submitting thread only

  absl::Mutex mu_;  // guards sink_; held while calling it
  Sink* sink_ ABSL_GUARDED_BY(mu_) = nullptr;

  absl::Mutex apply_mu_;  // the sequencer: guards everything below
  int64_t next_apply_ ABSL_GUARDED_BY(apply_mu_) = 0;
  std::map<int64_t, std::shared_ptr<Job>> ready_ ABSL_GUARDED_BY(apply_mu_);
  bool failed_ ABSL_GUARDED_BY(apply_mu_) = false;
  bool closed_ ABSL_GUARDED_BY(apply_mu_) = false;
  // Episodes started on this stream.
  absl::flat_hash_map<std::string, std::shared_ptr<EpisodeState>> open_ ABSL_GUARDED_BY(apply_mu_);
  // Episodes in open_ whose end this stream has not sent (nor had stored
  // when it started them).
  int open_unended_ ABSL_GUARDED_BY(apply_mu_) = 0;
};

// Field checks shared with unary RPCs.
absl::Status ValidateEpisodeId(absl::string_view field, absl::string_view episode_id);
absl::Status ValidateTaskName(absl::string_view field, absl::string_view name);
// At most limits.max_labels labels, keys non-empty, key plus value at most
// limits.max_label_bytes; errors name `field`.
absl::Status ValidateLabels(absl::string_view field,
                            const google::protobuf::Map<std::string, std::string>& labels,
                            const RecordLimits& limits);

}  // namespace metaadapt::service

#endif  // METAADAPT_SERVER_SERVICE_RECORD_SESSION_H_
