// DemonstrationService over gRPC's callback API. Handlers are thin: they
// check fields, call the store or a RecordSession, and finish with the
// status converted by ToGrpcStatus. Reads run on the calling gRPC thread
// (short SQLite queries); writes are queued to the store's writer thread and
// the RPC finishes from its callback, so no handler waits on a commit.
//
// Thread safety: all methods are called by gRPC from many threads; the
// service's own state (the set of open Record streams) is guarded by mu_.
#ifndef METAADAPT_SERVER_SERVICE_DEMONSTRATION_SERVICE_H_
#define METAADAPT_SERVER_SERVICE_DEMONSTRATION_SERVICE_H_

#include <functional>
#include <memory>

#include "absl/base/thread_annotations.h"
#include "absl/container/flat_hash_set.h"
#include "absl/synchronization/mutex.h"
#include "absl/time/time.h"
#include "metaadapt/v1/demonstration.grpc.pb.h"
#include "common/grpc_status.h"
#include "common/thread_pool.h"
#include "server/service/access.h"
#include "server/service/episode_registry.h"
#include "server/service/record_session.h"
#include "server/storage/store.h"

namespace metaadapt::service {

class RecordReactor;

struct DemonstrationServiceOptions {
  RecordLimits limits;
  // A Record stream stops reading once this many of its writes are queued
  // and resumes at half: bounds the memory one fast client can pin.
  int max_pending_writes_per_stream = 2048;
  // The observation bytes one ReadSteps stream holds read ahead of its
  // client (at least one step's): bounds what a reader that stops reading
  // pins, whatever the frame size.
  int64_t read_ahead_bytes_per_stream = 8 << 20;
  // How long one ReadSteps stream may last (--max_read_seconds). Past it the
  // stream ends with DEADLINE_EXCEEDED naming the flag and the start_index
  // to read on from; a client that stopped reading is cancelled a grace
  // period later (this long again, at most 10 s), so it pins its read-ahead
  // for that long at most.
  absl::Duration max_read_duration = absl::Hours(1);
  // The largest Record request (the server's --max_message_bytes); also
  // reported by GetServerInfo so that clients can size their receive limit.
  int64_t max_message_bytes = 16 << 20;
  // Record streams open at once, in all and from one client address
  // (--max_record_streams, --max_record_streams_per_peer); one more is
  // refused with RESOURCE_EXHAUSTED naming the flag.
  int max_record_streams = 256;
  int max_record_streams_per_peer = 32;
  // Threads that decode and check incoming frames (0: one per core).
  int ingest_threads = 0;
  // Once the last open Record stream has closed, hand the allocator's free
  // memory back to the system (malloc_trim, on the ingest pool). Large
  // frames are freed once stored, but glibc keeps freed heap memory for
  // reuse, so without this the resident set stays near its peak
  // (tests/bench/memory_bench.cc measures both).
  bool release_memory_after_streams = true;
  // Called with episodes.id once an episode's end is durable, on the
  // store's writer thread: must be quick (the server queues the episode's
  // world-model states, server/jobs/state_cache.h).
  std::function<void(int64_t)> on_episode_ended;
  // Who may call what (not owned; required).
  const Access* access = nullptr;
};

// The generated CallbackService with Record taken raw (ByteBuffer in and
// out): gRPC reports a request that does not parse exactly as it reports a
// half-close (OnReadDone(false)), so the stream would end OK and silently
// drop everything after it. Record parses its requests itself and ends the
// stream with INVALID_ARGUMENT instead. A method added to the service must
// be added here too; one left out would stay a synchronous stub answering
// UNIMPLEMENTED, so Server::Start refuses to start with one.
using DemonstrationCallbackBase = v1::DemonstrationService::WithCallbackMethod_CreateTask<
    v1::DemonstrationService::WithCallbackMethod_GetTask<
        v1::DemonstrationService::WithCallbackMethod_ListTasks<
            v1::DemonstrationService::WithRawCallbackMethod_Record<
                v1::DemonstrationService::WithCallbackMethod_ListEpisodes<
                    v1::DemonstrationService::WithCallbackMethod_GetEpisode<
                        v1::DemonstrationService::WithCallbackMethod_ReadSteps<
                            v1::DemonstrationService::WithCallbackMethod_DeleteEpisode<
                                v1::DemonstrationService::WithCallbackMethod_GetServerInfo<
                                    v1::DemonstrationService::WithCallbackMethod_GetStats<
                                        v1::DemonstrationService::Service>>>>>>>>>>;

class DemonstrationServiceImpl final : public DemonstrationCallbackBase {
 public:
  DemonstrationServiceImpl(storage::Store* store, DemonstrationServiceOptions options);
  ~DemonstrationServiceImpl() override;

  grpc::ServerUnaryReactor* CreateTask(grpc::CallbackServerContext* context,
                                       const v1::CreateTaskRequest* request,
                                       v1::Task* response) override;
  grpc::ServerUnaryReactor* GetTask(grpc::CallbackServerContext* context,
                                    const v1::GetTaskRequest* request, v1::Task* response) override;
  grpc::ServerUnaryReactor* ListTasks(grpc::CallbackServerContext* context,
                                      const v1::ListTasksRequest* request,
                                      v1::ListTasksResponse* response) override;
  // Requests arrive as RecordRequest bytes and acks leave as RecordAck
  // bytes (see DemonstrationCallbackBase).
  grpc::ServerBidiReactor<grpc::ByteBuffer, grpc::ByteBuffer>* Record(
      grpc::CallbackServerContext* context) override;
  grpc::ServerUnaryReactor* ListEpisodes(grpc::CallbackServerContext* context,
                                         const v1::ListEpisodesRequest* request,
                                         v1::ListEpisodesResponse* response) override;
  grpc::ServerUnaryReactor* GetEpisode(grpc::CallbackServerContext* context,
                                       const v1::GetEpisodeRequest* request,
                                       v1::GetEpisodeResponse* response) override;
  grpc::ServerWriteReactor<v1::Step>* ReadSteps(grpc::CallbackServerContext* context,
                                                const v1::ReadStepsRequest* request) override;
  grpc::ServerUnaryReactor* DeleteEpisode(grpc::CallbackServerContext* context,
                                          const v1::DeleteEpisodeRequest* request,
                                          v1::DeleteEpisodeResponse* response) override;
  grpc::ServerUnaryReactor* GetServerInfo(grpc::CallbackServerContext* context,
                                          const v1::GetServerInfoRequest* request,
                                          v1::ServerInfo* response) override;
  grpc::ServerUnaryReactor* GetStats(grpc::CallbackServerContext* context,
                                     const v1::GetStatsRequest* request,
                                     v1::GetStatsResponse* response) override;

  // Ends every open Record stream with UNAVAILABLE once its queued writes are
  // committed and acked, refuses new ones, and waits (up to `timeout`) for
  // them to finish.
  void BeginShutdown(absl::Duration timeout) ABSL_LOCKS_EXCLUDED(mu_);

 private:
  friend class RecordReactor;
  void Unregister(RecordReactor* reactor) ABSL_LOCKS_EXCLUDED(mu_);

  storage::Store* const store_;
  const DemonstrationServiceOptions options_;
  EpisodeRegistry registry_;
  // Prevalidation of Record requests (image decoding): off the gRPC threads.
  std::unique_ptr<ThreadPool> ingest_pool_;

  absl::Mutex mu_;  // guards streams_ and shutting_down_
  absl::flat_hash_set<RecordReactor*> streams_ ABSL_GUARDED_BY(mu_);
  bool shutting_down_ ABSL_GUARDED_BY(mu_) = false;
};

}  // namespace metaadapt::service

#endif  // METAADAPT_SERVER_SERVICE_DEMONSTRATION_SERVICE_H_
