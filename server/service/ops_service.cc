#include "server/service/ops_service.h"

#include <algorithm>
#include <cstdlib>
#include <filesystem>
#include <map>

#include "absl/strings/ascii.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "common/log.h"
#include "server/service/access.h"
#include "server/service/reactors.h"
#include "common/sqlite/backup.h"

namespace metaadapt::service {
namespace {

constexpr char kRecordMethod[] = "/metaadapt.v1.DemonstrationService/Record";

double SecondsBetween(const google::protobuf::Timestamp& a, const google::protobuf::Timestamp& b) {
  return static_cast<double>(b.seconds() - a.seconds()) + static_cast<double>(b.nanos() - a.nanos()) / 1e9;
}

// A label value, escaped as the text format asks (backslash, quote,
// newline).
std::string Escape(const std::string& value) {
  std::string out;
  for (char c : value) {
    if (c == '\\' || c == '"') out += '\\';
    if (c == '\n') {
      out += "\\n";
      continue;
    }
    out += c;
  }
  return out;
}

// The shortest decimal that reads back as v (0.00025, not
// 0.00025000000000000001), as Prometheus' own clients print.
std::string Number(double v) {
  for (int digits = 1; digits < 17; ++digits) {
    std::string text = absl::StrFormat("%.*g", digits, v);
    if (std::strtod(text.c_str(), nullptr) == v) return text;
  }
  return absl::StrFormat("%.17g", v);
}

class Text {
 public:
  void Family(const char* name, const char* type, const char* help) {
    absl::StrAppend(&out_, "# HELP ", name, " ", help, "\n# TYPE ", name, " ", type, "\n");
  }
  void Sample(const std::string& name, const std::string& labels, double value) {
    absl::StrAppend(&out_, name, labels.empty() ? "" : absl::StrCat("{", labels, "}"), " ", Number(value), "\n");
  }
  // A histogram's _bucket (cumulative, le as the text format wants), _sum
  // and _count samples; `scale` converts the stored unit to the exposed one.
  void HistogramSamples(const std::string& name, const std::string& labels, const v1::Histogram& h, double scale) {
    const std::string prefix = labels.empty() ? "" : absl::StrCat(labels, ",");
    int64_t cumulative = 0;
    for (int b = 0; b < h.counts_size(); ++b) {
      cumulative += h.counts(b);
      const std::string le = b < h.upper_bounds_size() ? Number(h.upper_bounds(b) * scale) : "+Inf";
      Sample(name + "_bucket", absl::StrCat(prefix, "le=\"", le, "\""), static_cast<double>(cumulative));
    }
    Sample(name + "_sum", labels, h.sum() * scale);
    Sample(name + "_count", labels, static_cast<double>(h.count()));
  }
  std::string Take() { return std::move(out_); }

 private:
  std::string out_;
};

}  // namespace

v1::GetMetricsResponse BuildMetrics(storage::Store& store, jobs::JobManager& jobs, const RpcMetrics& rpc) {
  v1::GetMetricsResponse out;
  for (v1::MethodMetrics& m : rpc.Snapshot()) *out.add_methods() = std::move(m);
  const storage::WriterStats writer = store.writer_stats();
  out.set_committed_steps(writer.committed_steps);
  out.set_ingest_steps_per_second_10s(writer.steps_per_second_10s);
  out.set_ingest_steps_per_second_60s(writer.steps_per_second_60s);
  out.set_writer_queue_depth(writer.queue_depth);
  *out.mutable_writer_batch_steps() = ToProto(writer.batch_steps);
  *out.mutable_writer_commit_ms() = ToProto(writer.commit_ms);
  out.set_write_transactions(writer.transactions);
  *out.mutable_checkpoint_ms() = ToProto(writer.checkpoint_ms);
  out.set_checkpoint_failures(writer.checkpoint_failures);
  *out.mutable_restart_checkpoint_ms() = ToProto(writer.restart_checkpoint_ms);
  out.set_open_record_streams(rpc.InFlight(kRecordMethod));
  // Jobs by kind: counts by state, and the run times of those that ended.
  std::map<v1::JobKind, std::pair<std::map<std::string, int64_t>, Histogram>> kinds;
  for (const v1::JobKind kind : {v1::JOB_KIND_TRAIN_POLICY, v1::JOB_KIND_ADAPT, v1::JOB_KIND_TRAIN_WORLD_MODEL}) {
    kinds.emplace(kind, std::make_pair(std::map<std::string, int64_t>{},
                                       Histogram({0.1, 0.5, 1, 5, 10, 30, 60, 300, 600, 1800, 3600, 7200, 21600})));
  }
  for (const v1::Job& job : jobs.List("")) {
    auto it = kinds.find(job.kind());
    if (it == kinds.end()) continue;
    ++it->second.first[v1::JobState_Name(job.state())];
    if (jobs::IsFinal(job.state()) && job.has_start_time() && job.has_end_time() &&
        job.end_time().seconds() >= job.start_time().seconds()) {
      it->second.second.Observe(SecondsBetween(job.start_time(), job.end_time()));
    }
  }
  for (const auto& [kind, state] : kinds) {
    v1::JobKindMetrics* k = out.add_jobs();
    k->set_kind(kind);
    for (const auto& [name, n] : state.first) (*k->mutable_by_state())[name] = n;
    *k->mutable_duration_seconds() = ToProto(state.second);
  }
  out.set_database_bytes(store.database_bytes());
  out.mutable_server_start_time()->set_seconds(store.start_time_ns() / 1000000000);
  out.mutable_server_start_time()->set_nanos(static_cast<int32_t>(store.start_time_ns() % 1000000000));
  return out;
}

std::string RenderPrometheus(const v1::GetMetricsResponse& m) {
  Text t;
  t.Family("metaadapt_rpc_requests_total", "counter", "RPCs that ended, by method and status code.");
  for (const v1::MethodMetrics& method : m.methods()) {
    std::map<std::string, int64_t> codes(method.calls_by_code().begin(), method.calls_by_code().end());
    for (const auto& [code, n] : codes) {
      t.Sample("metaadapt_rpc_requests_total",
               absl::StrCat("method=\"", Escape(method.method()), "\",code=\"", code, "\""), static_cast<double>(n));
    }
  }
  t.Family("metaadapt_rpc_duration_seconds", "histogram",
           "RPC handling time, start to status (a stream: its whole life).");
  for (const v1::MethodMetrics& method : m.methods()) {
    t.HistogramSamples("metaadapt_rpc_duration_seconds", absl::StrCat("method=\"", Escape(method.method()), "\""),
                       method.latency_ms(), 1e-3);
  }
  t.Family("metaadapt_rpc_in_flight", "gauge", "RPCs open now (for Record: streams).");
  for (const v1::MethodMetrics& method : m.methods()) {
    t.Sample("metaadapt_rpc_in_flight", absl::StrCat("method=\"", Escape(method.method()), "\""),
             static_cast<double>(method.in_flight()));
  }
  t.Family("metaadapt_ingest_steps_total", "counter", "Steps committed since the server started.");
  t.Sample("metaadapt_ingest_steps_total", "", static_cast<double>(m.committed_steps()));
  t.Family("metaadapt_ingest_steps_per_second", "gauge", "Steps committed per second over a recent window.");
  t.Sample("metaadapt_ingest_steps_per_second", "window=\"10s\"", m.ingest_steps_per_second_10s());
  t.Sample("metaadapt_ingest_steps_per_second", "window=\"60s\"", m.ingest_steps_per_second_60s());
  t.Family("metaadapt_writer_queue_depth", "gauge", "Writes waiting for the database writer.");
  t.Sample("metaadapt_writer_queue_depth", "", static_cast<double>(m.writer_queue_depth()));
  t.Family("metaadapt_writer_batch_steps", "histogram", "Steps per write transaction that wrote steps.");
  t.HistogramSamples("metaadapt_writer_batch_steps", "", m.writer_batch_steps(), 1.0);
  t.Family("metaadapt_writer_commit_seconds", "histogram", "Time per write transaction, begin to commit.");
  t.HistogramSamples("metaadapt_writer_commit_seconds", "", m.writer_commit_ms(), 1e-3);
  t.Family("metaadapt_writer_transactions_total", "counter", "Write transactions since the server started.");
  t.Sample("metaadapt_writer_transactions_total", "", static_cast<double>(m.write_transactions()));
  t.Family("metaadapt_checkpoint_seconds", "histogram", "Time per checkpoint of the write-ahead log.");
  t.HistogramSamples("metaadapt_checkpoint_seconds", "", m.checkpoint_ms(), 1e-3);
  t.Family("metaadapt_checkpoint_restart_seconds", "histogram",
           "Time per checkpoint that restarts the WAL at its cap (ingest waits for these).");
  t.HistogramSamples("metaadapt_checkpoint_restart_seconds", "", m.restart_checkpoint_ms(), 1e-3);
  t.Family("metaadapt_checkpoint_failures_total", "counter", "Checkpoints that failed (each is retried).");
  t.Sample("metaadapt_checkpoint_failures_total", "", static_cast<double>(m.checkpoint_failures()));
  t.Family("metaadapt_record_streams_open", "gauge", "Record streams open now.");
  t.Sample("metaadapt_record_streams_open", "", static_cast<double>(m.open_record_streams()));
  t.Family("metaadapt_jobs", "gauge", "Jobs the server knows, by kind and state.");
  for (const v1::JobKindMetrics& k : m.jobs()) {
    std::map<std::string, int64_t> states(k.by_state().begin(), k.by_state().end());
    for (const auto& [state, n] : states) {
      t.Sample("metaadapt_jobs", absl::StrCat("kind=\"", v1::JobKind_Name(k.kind()), "\",state=\"", state, "\""),
               static_cast<double>(n));
    }
  }
  t.Family("metaadapt_job_duration_seconds", "histogram", "Run time of the jobs that ended, by kind.");
  for (const v1::JobKindMetrics& k : m.jobs()) {
    t.HistogramSamples("metaadapt_job_duration_seconds", absl::StrCat("kind=\"", v1::JobKind_Name(k.kind()), "\""),
                       k.duration_seconds(), 1.0);
  }
  t.Family("metaadapt_database_bytes", "gauge", "The database file plus its write-ahead log.");
  t.Sample("metaadapt_database_bytes", "", static_cast<double>(m.database_bytes()));
  t.Family("metaadapt_start_time_seconds", "gauge", "When the server started, seconds since the epoch.");
  t.Sample("metaadapt_start_time_seconds", "", static_cast<double>(m.server_start_time().seconds()));
  return t.Take();
}

OpsServiceImpl::OpsServiceImpl(storage::Store* store, jobs::JobManager* jobs, const RpcMetrics* rpc,
                               const Access* access, std::string backup_dir)
    : store_(store), jobs_(jobs), rpc_(rpc), access_(access), backup_dir_(std::move(backup_dir)) {}

OpsServiceImpl::~OpsServiceImpl() = default;  // backups_ joins its thread first

grpc::ServerUnaryReactor* OpsServiceImpl::Backup(grpc::CallbackServerContext* context,
                                                 const v1::BackupRequest* request, v1::BackupResponse* response) {
  absl::StatusOr<security::Caller> caller = access_->Check(context, "/metaadapt.v1.OpsService/Backup", *request);
  if (!caller.ok()) return FinishNow(context, caller.status());
  if (backup_dir_.empty()) {
    return FinishNow(context, absl::FailedPreconditionError(
                                  "Backup: the server has no --backup_dir (where backups go)"));
  }
  const std::string& name = request->file_name();
  const bool valid = !name.empty() && name.size() <= 128 && name[0] != '.' &&
                     std::all_of(name.begin(), name.end(), [](char c) {
                       return absl::ascii_isalnum(static_cast<unsigned char>(c)) || c == '.' || c == '_' || c == '-';
                     });
  if (!valid) {
    return FinishNow(context, absl::InvalidArgumentError(absl::StrCat(
                                  "file_name: '", name, "' must be 1 to 128 characters of [A-Za-z0-9._-], "
                                  "not starting with a dot")));
  }
  const std::string dest = absl::StrCat(backup_dir_, "/", name);
  if (std::filesystem::exists(dest)) {
    return FinishNow(context, absl::AlreadyExistsError(absl::StrCat(
                                  "file_name: '", dest, "' exists; a backup never overwrites")));
  }
  if (backing_up_.exchange(true)) {
    return FinishNow(context, absl::AbortedError("Backup: another backup is running; retry when it ends"));
  }
  grpc::ServerUnaryReactor* reactor = context->DefaultReactor();
  backups_.Schedule([this, reactor, response, dest, source = store_->path()] {
    absl::StatusOr<storage::BackupResult> result = storage::BackupDatabase(source, dest);
    if (result.ok()) {
      response->set_path(dest);
      response->set_bytes(result->bytes);
      response->set_pages(result->pages);
      response->set_steps(result->steps);
      response->set_seconds(result->seconds);
      METAADAPT_LOG(INFO) << "backup: " << dest << " (" << result->bytes << " bytes, " << result->steps
                          << " steps, " << result->seconds << " s)";
    }
    backing_up_ = false;
    reactor->Finish(ToGrpcStatus(result.status()));
  });
  return reactor;
}

grpc::ServerUnaryReactor* OpsServiceImpl::GetMetrics(grpc::CallbackServerContext* context,
                                                     const v1::GetMetricsRequest* request,
                                                     v1::GetMetricsResponse* response) {
  absl::StatusOr<security::Caller> caller = access_->Check(context, "/metaadapt.v1.OpsService/GetMetrics", *request);
  if (!caller.ok()) return FinishNow(context, caller.status());
  *response = BuildMetrics(*store_, *jobs_, *rpc_);
  response->set_prometheus_text(RenderPrometheus(*response));
  return FinishNow(context, absl::OkStatus());
}

}  // namespace metaadapt::service
