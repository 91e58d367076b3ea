// The protocol of one Record stream, without gRPC: validates each request
// against the episode's live state, queues the writes, and reports acks as
// the writer commits them. RecordReactor (service.cc) wires it to a stream;
// the unit tests drive it directly.
//
// Every ack is produced by a write callback (for a request that writes
// nothing, an empty barrier write), so acks arrive in request order and an
// ack never reports something that is not durable.
//
// Thread safety: Handle() is called by one thread at a time (the stream's
// reads are sequential). Write callbacks arrive on the store's writer
// thread; they call the Sink with the session's mutex held, so a Sink must
// not call back into the session.
#ifndef METAADAPT_SERVER_SERVICE_RECORD_SESSION_H_
#define METAADAPT_SERVER_SERVICE_RECORD_SESSION_H_

#include <atomic>
#include <memory>
#include <string>

#include "absl/base/thread_annotations.h"
#include "absl/container/flat_hash_map.h"
#include "absl/status/status.h"
#include "absl/synchronization/mutex.h"
#include "common/observation.h"
#include "metaadapt/v1/demonstration.pb.h"
#include "server/service/episode_registry.h"
#include "server/storage/store.h"

namespace metaadapt::service {

struct RecordLimits {
  ImageLimits image;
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
    // A queued write failed: the stream must end with this status.
    virtual void OnWriteFailed(const absl::Status& status) = 0;
    // All queued writes of this session have completed.
    virtual void OnIdle() = 0;
  };

  RecordSession(storage::Store* store, EpisodeRegistry* registry, RecordLimits limits)
      : store_(store), registry_(registry), limits_(limits) {}
  ~RecordSession();

  // Sets or clears (nullptr) the sink. Clearing waits for a running
  // callback to return; after it, no callback reaches the old sink.
  void SetSink(Sink* sink) ABSL_LOCKS_EXCLUDED(mu_);

  // Validates and queues one request. A non-OK status ends the stream: it
  // names the field, the episode and the step index. Nothing is queued for
  // a rejected request.
  absl::Status Handle(const v1::RecordRequest& request);

  // Writes queued and not yet completed.
  int pending() const { return pending_.load(); }

  // Releases the episodes this stream had open (for DeleteEpisode). Called
  // when the stream stops reading, on the reading thread or after the last
  // reaction; idempotent. Handle() must not be called after it.
  void Close();

 private:
  absl::Status HandleStart(const v1::EpisodeStart& start);
  absl::Status HandleStep(const v1::Step& step);
  absl::Status HandleOverride(const v1::OverrideEvent& event);
  absl::Status HandleEnd(const v1::EpisodeEnd& end);
  absl::Status HandleQuery(const v1::ResumeQuery& query);

  // The episode as opened on this stream, or FAILED_PRECONDITION.
  absl::StatusOr<std::shared_ptr<EpisodeState>> OpenEpisode(const std::string& field,
                                                            const std::string& episode_id);
  // A callback for a queued write that, once it completes, updates the
  // state with `commit` and sends the episode's ack.
  storage::Store::Done AfterWrite(std::shared_ptr<EpisodeState> state,
                                  std::function<void(EpisodeState&)> commit);
  void Completed(const std::shared_ptr<EpisodeState>& state, const absl::Status& status,
                 const std::function<void(EpisodeState&)>& commit);
  // An ack that does not refer to an episode's state (unknown episode).
  void QueueUnknownAck(const std::string& episode_id);

  storage::Store* const store_;
  EpisodeRegistry* const registry_;
  const RecordLimits limits_;
  std::atomic<int> pending_{0};

  absl::Mutex mu_;  // guards sink_; held while calling it
  Sink* sink_ ABSL_GUARDED_BY(mu_) = nullptr;

  // Episodes started on this stream. Only the reading thread touches it.
  absl::flat_hash_map<std::string, std::shared_ptr<EpisodeState>> open_;
  bool closed_ = false;
};

// Field checks shared with unary RPCs.
absl::Status ValidateEpisodeId(absl::string_view field, absl::string_view episode_id);
absl::Status ValidateTaskName(absl::string_view field, absl::string_view name);

}  // namespace metaadapt::service

#endif  // METAADAPT_SERVER_SERVICE_RECORD_SESSION_H_
