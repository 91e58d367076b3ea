// Recorder: the client side of DemonstrationService.Record. It streams an
// episode's start, steps, override events and end; keeps every message
// until the server acknowledges it as committed; and when the connection
// drops (UNAVAILABLE), reconnects with exponential backoff, re-opens its
// episodes, learns from the acks of those starts what is already stored,
// and resends the rest. The server recognises a resent message that it
// already committed, so nothing is lost and nothing is stored twice.
//
// Usage:
//   ASSIGN_OR_RETURN(auto recorder, Recorder::Create({.target = "127.0.0.1:50051"}));
//   RETURN_IF_ERROR(recorder->StartEpisode(start));
//   for (...) RETURN_IF_ERROR(recorder->AddStep(step));   // index 0, 1, ...
//   RETURN_IF_ERROR(recorder->EndEpisode(start.episode_id()));
//   RETURN_IF_ERROR(recorder->Flush(absl::Seconds(30)));  // all committed
//
// Memory: at most max_unacked messages are held; AddStep blocks beyond that
// until acks arrive (backpressure instead of unbounded buffering).
//
// Spool (options.spool.path set): every message is committed to an
// on-disk spool (spool.h) before the call that adds it returns, and read
// back from it to be sent, so the memory bound gives way to the spool's
// size bound, and what the server has not acknowledged survives the
// process. A Recorder created on an existing spool takes up its episodes
// where the last one left them (recovered(), Added()) and uploads the rest.
// A step that does not fit in a full spool is refused (RESOURCE_EXHAUSTED)
// without ending the recording.
//
// Thread safety: all public methods are thread safe. One background thread
// writes the stream, another reads its acks.
#ifndef METAADAPT_CLIENT_LIB_RECORDER_H_
#define METAADAPT_CLIENT_LIB_RECORDER_H_

#include <cstdint>
#include <deque>
#include <functional>
#include <optional>
#include <memory>
#include <string>
#include <thread>
#include <vector>

#include <grpcpp/grpcpp.h>

#include "absl/base/thread_annotations.h"
#include "absl/container/node_hash_map.h"
#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/synchronization/mutex.h"
#include "absl/time/time.h"
#include "client/lib/spool.h"
#include "metaadapt/v1/demonstration.grpc.pb.h"

namespace metaadapt::client {

// Committed progress of one episode, as the server last acknowledged it.
struct EpisodeProgress {
  int64_t committed_steps = 0;
  int64_t committed_overrides = 0;
  bool ended = false;
};

struct RecorderOptions {
  // host:port of metaadapt-server.
  std::string target = "127.0.0.1:50051";
  // Default: insecure (loopback). Remote robots pass TLS credentials.
  std::shared_ptr<grpc::ChannelCredentials> credentials;
  // The bearer token sent with every stream (empty: none).
  std::string token;
  // Messages held until acked; AddStep blocks beyond this.
  int max_unacked = 4096;
  // Consecutive queued steps are sent as one StepBatch of at most this many
  // steps or (about) this many bytes; 1 sends every step on its own.
  int max_batch_steps = 64;
  int max_batch_bytes = 1 << 20;
  // While fewer than max_batch_steps / 2 steps wait, the sender waits up to
  // this long for more (starts, overrides, ends and Flush send at once).
  // Bounds the added latency; 0 sends every step as soon as it is queued.
  absl::Duration linger = absl::Milliseconds(2);
  // Reconnect backoff: doubles from initial to max, with jitter.
  absl::Duration initial_backoff = absl::Milliseconds(50);
  absl::Duration max_backoff = absl::Seconds(2);
  // Give up (fail with UNAVAILABLE) after this long without a working stream.
  absl::Duration reconnect_deadline = absl::Seconds(60);
  // HTTP/2 keepalive on the stream (ChannelOptions): a link that dies
  // silently is found within keepalive + keepalive_timeout, and the
  // Recorder reconnects.
  absl::Duration keepalive = absl::Seconds(20);
  absl::Duration keepalive_timeout = absl::Seconds(10);
  // Empty path: messages are held in memory only.
  SpoolOptions spool;
  // Called for every ack with the episode's committed progress, on the
  // thread that reads acks, with no lock held: keep it short (a progress
  // line, a latency sample). It may call Progress but nothing that waits
  // for acks (Flush, Close, a blocking AddStep).
  std::function<void(const std::string& episode_id, const EpisodeProgress& progress)> on_ack;
};

// What has been added to an episode (by this Recorder, or by an earlier
// one on the same spool).
struct EpisodeAdded {
  int64_t steps = 0;
  int64_t overrides = 0;
  bool ended = false;
};

class Recorder {
 public:
  static absl::StatusOr<std::unique_ptr<Recorder>> Create(RecorderOptions options);
  // Closes (see Close) with a short timeout.
  ~Recorder();
  Recorder(const Recorder&) = delete;
  Recorder& operator=(const Recorder&) = delete;

  // Queues messages for sending. They fail only with the error that ended
  // the recording (a rejected message, or the reconnect deadline passed),
  // or FAILED_PRECONDITION for misuse (a step for an unknown episode).
  absl::Status StartEpisode(const v1::EpisodeStart& start);
  // step.episode_id names a started episode; step.index must be the next.
  absl::Status AddStep(v1::Step step);
  absl::Status AddOverride(v1::OverrideEvent event);
  // Ends the episode with the number of steps added.
  absl::Status EndEpisode(const std::string& episode_id);

  // Waits until everything queued is committed. DEADLINE_EXCEEDED on
  // timeout; the recording's error if it failed.
  absl::Status Flush(absl::Duration timeout);
  // Flush, then close the stream; returns within about `timeout` whatever
  // the server or the link does: a stream whose end has not come by then
  // (everything acked, but no status) is cancelled. Further calls fail.
  absl::Status Close(absl::Duration timeout = absl::Seconds(30));

  EpisodeProgress Progress(const std::string& episode_id) const;
  // nullopt for an episode this Recorder does not hold.
  std::optional<EpisodeAdded> Added(const std::string& episode_id) const;
  // Episodes taken up from the spool at Create, in the order they started.
  const std::vector<std::string>& recovered() const { return recovered_; }
  // Bytes the spool holds unacknowledged (0 without a spool).
  int64_t spooled_bytes() const { return spool_ == nullptr ? 0 : spool_->bytes(); }
  // Times the stream was re-established after a failure.
  int reconnects() const;
  // The first error that ended the recording, or OK.
  absl::Status status() const;

 private:
  enum class Kind { kStart, kStep, kOverride, kEnd };
  struct Episode;
  struct Item {
    Kind kind;
    Episode* episode;  // owned by episodes_ (node map: stable)
    int64_t ordinal;   // step index, or the override's position in its episode
    // Shared so that the sender copies it into a batch outside the lock.
    // Null for a spooled message: the sender reads it from the spool.
    std::shared_ptr<const v1::RecordRequest> request;
    int64_t spool_id = 0;  // > 0: the spool's message
    int64_t bytes = 0;     // serialized size
  };
  struct Episode {
    v1::EpisodeStart start;
    int64_t steps_added = 0;
    int64_t overrides_added = 0;
    bool end_added = false;
    EpisodeProgress progress;
    bool start_acked = false;  // on the current stream
    // What the spool was last told was acknowledged (reader thread only).
    EpisodeProgress spool_acked;
  };

  explicit Recorder(RecorderOptions options);
  absl::Status Recover() ABSL_LOCKS_EXCLUDED(mu_);
  // Adds one step, override or end: checks it against the episode, spools
  // it (with a spool), then queues it. Producers are serialised by add_mu_,
  // so that an episode's messages reach the spool and the outbox in the
  // order of their ordinals.
  absl::Status Add(Kind kind, v1::RecordRequest request) ABSL_LOCKS_EXCLUDED(mu_, add_mu_);
  absl::Status Enqueue(Item item) ABSL_LOCKS_EXCLUDED(mu_);
  bool Acked(const Item& item) const ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu_);
  void PruneLocked() ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu_);
  void HandleAck(const v1::RecordAck& ack) ABSL_LOCKS_EXCLUDED(mu_);
  void Run();
  // One stream's life: returns its final status.
  grpc::Status RunStream();

  const RecorderOptions options_;
  std::shared_ptr<grpc::Channel> channel_;
  std::unique_ptr<v1::DemonstrationService::Stub> stub_;
  std::unique_ptr<Spool> spool_;
  std::vector<std::string> recovered_;  // set by Create, then constant
  std::thread worker_;

  absl::Mutex add_mu_ ABSL_ACQUIRED_BEFORE(mu_);
  mutable absl::Mutex mu_;  // guards everything below
  absl::node_hash_map<std::string, Episode> episodes_ ABSL_GUARDED_BY(mu_);
  // Unacked messages in the order they were queued; next_send_ is the first
  // not yet written on the current stream.
  std::deque<Item> outbox_ ABSL_GUARDED_BY(mu_);
  size_t next_send_ ABSL_GUARDED_BY(mu_) = 0;
  bool stream_broken_ ABSL_GUARDED_BY(mu_) = false;
  bool closing_ ABSL_GUARDED_BY(mu_) = false;
  bool urgent_ ABSL_GUARDED_BY(mu_) = false;  // send without lingering
  bool stopped_ ABSL_GUARDED_BY(mu_) = false;
  bool worker_done_ ABSL_GUARDED_BY(mu_) = false;  // Run has returned
  // The current stream's context, so that Close can cancel a stream whose
  // end the server does not send (null between streams).
  grpc::ClientContext* active_context_ ABSL_GUARDED_BY(mu_) = nullptr;
  absl::Status error_ ABSL_GUARDED_BY(mu_);
  int reconnects_ ABSL_GUARDED_BY(mu_) = 0;
  // Acks that moved an episode's committed progress on, since Create: a
  // stream that raised it made progress, however short it was.
  int64_t acks_with_progress_ ABSL_GUARDED_BY(mu_) = 0;
};

}  // namespace metaadapt::client

#endif  // METAADAPT_CLIENT_LIB_RECORDER_H_
