#include "server/service/model_service.h"

#include <algorithm>
#include <optional>

#include "absl/strings/str_cat.h"
#include "common/status.h"
#include "server/jobs/state_cache.h"
#include "server/jobs/weights_report.h"
#include "server/jobs/world_model_store.h"
#include "server/service/access.h"
#include "server/service/reactors.h"

namespace metaadapt::service {

grpc::ServerUnaryReactor* ModelServiceImpl::GetPolicy(grpc::CallbackServerContext* context,
                                                      const v1::GetPolicyRequest* request,
                                                      v1::Policy* response) {
  absl::StatusOr<security::Caller> caller = access_->Check(context, "/metaadapt.v1.ModelService/GetPolicy", *request);
  if (!caller.ok()) return FinishNow(context, caller.status());
  if (request->version() < 0) return FinishNow(context, absl::InvalidArgumentError("version: negative"));
  if (!request->task().empty() && !deps_.store->FindTask(request->task()).ok()) {
    return FinishNow(context, absl::NotFoundError(absl::StrCat("task '", request->task(), "' not found")));
  }
  absl::StatusOr<v1::Policy> policy =
      deps_.policies->Get(request->task(), request->version(), !request->metadata_only());
  if (policy.ok()) {
    *response = *std::move(policy);
    Access::Redact(*caller, response);
  }
  return FinishNow(context, policy.status());
}

grpc::ServerUnaryReactor* ModelServiceImpl::ListPolicies(grpc::CallbackServerContext* context,
                                                         const v1::ListPoliciesRequest* request,
                                                         v1::ListPoliciesResponse* response) {
  absl::StatusOr<security::Caller> caller = access_->Check(context, "/metaadapt.v1.ModelService/ListPolicies", *request);
  if (!caller.ok()) return FinishNow(context, caller.status());
  absl::StatusOr<std::vector<v1::Policy>> policies =
      deps_.policies->List(request->task(), request->all_tasks());
  if (policies.ok()) {
    for (v1::Policy& p : *policies) {
      Access::Redact(*caller, &p);
      *response->add_policies() = std::move(p);
    }
  }
  return FinishNow(context, policies.status());
}

grpc::ServerWriteReactor<v1::Policy>* ModelServiceImpl::WatchPolicy(grpc::CallbackServerContext* context,
                                                                    const v1::WatchPolicyRequest* request) {
  absl::StatusOr<security::Caller> caller = access_->Check(context, "/metaadapt.v1.ModelService/WatchPolicy", *request);
  if (!caller.ok()) return Refuse<v1::Policy>(caller.status());
  if (!request->task().empty() && !deps_.store->FindTask(request->task()).ok()) {
    return Refuse<v1::Policy>(absl::NotFoundError(absl::StrCat("task '", request->task(), "' not found")));
  }
  auto* writer = new PushWriter<v1::Policy>();
  jobs::PolicyStore* policies = deps_.policies;
  const security::Caller watcher = *caller;
  const int64_t token = policies->Watch(request->task(), [writer, watcher](const v1::Policy& policy) {
    if (watcher.tasks.empty()) return writer->Push(policy, /*final=*/false);
    v1::Policy redacted = policy;
    Access::Redact(watcher, &redacted);
    writer->Push(redacted, /*final=*/false);
  });
  writer->set_on_done([policies, token] { policies->Unwatch(token); });
  if (request->include_current()) {
    absl::StatusOr<v1::Policy> current = policies->Get(request->task(), 0, true);
    if (current.ok()) {
      Access::Redact(watcher, &*current);
      writer->Push(*current, false);
    }
  }
  return writer;
}

grpc::ServerWriteReactor<v1::ImportanceWeightsChunk>* ModelServiceImpl::GetImportanceWeights(
    grpc::CallbackServerContext* context, const v1::GetImportanceWeightsRequest* request) {
  absl::StatusOr<security::Caller> caller = access_->Check(context, "/metaadapt.v1.ModelService/GetImportanceWeights", *request);
  if (!caller.ok()) return Refuse<v1::ImportanceWeightsChunk>(caller.status());
  if (request->limit() < 0) {
    return Refuse<v1::ImportanceWeightsChunk>(absl::InvalidArgumentError("limit: negative"));
  }
  if (request->audit_size() < 0 || request->audit_size() > 10000) {
    return Refuse<v1::ImportanceWeightsChunk>(
        absl::InvalidArgumentError("audit_size: outside 0..10000"));
  }
  if (!deps_.store->FindTask(request->test_task()).ok()) {
    return Refuse<v1::ImportanceWeightsChunk>(
        absl::NotFoundError(absl::StrCat("task '", request->test_task(), "' not found")));
  }
  absl::StatusOr<jobs::WeightsReport> report =
      jobs::BuildWeightsReport(*deps_.store, *deps_.policies, request->test_task(), request->limit(),
                               request->audit_size() > 0 ? request->audit_size() : 10);
  if (!report.ok()) return Refuse<v1::ImportanceWeightsChunk>(report.status());
  // The weights are over the training samples of the Adapt that made them:
  // a bound token sees them only if it reaches every one of those tasks.
  for (const auto& [task, mass] : report->mass_per_task) {
    if (!Access::Reaches(*caller, task)) {
      return Refuse<v1::ImportanceWeightsChunk>(absl::PermissionDeniedError(absl::StrCat(
          "GetImportanceWeights: the weights of test task '", request->test_task(),
          "' cover training tasks token '", caller->token_id, "' is not bound to")));
    }
  }
  auto to_proto = [](const jobs::WeightsRow& row, v1::ImportanceWeight* w) {
    w->set_episode_id(row.episode_id);
    w->set_task(row.task);
    w->set_step_index(row.step_index);
    w->set_p(row.p);
    w->set_weight(row.weight);
  };
  std::vector<v1::ImportanceWeightsChunk> chunks;
  chunks.reserve(report->rows.size() + 1);
  for (const jobs::WeightsRow& row : report->rows) to_proto(row, chunks.emplace_back().mutable_weight());
  v1::WeightsSummary* summary = chunks.emplace_back().mutable_summary();
  summary->set_samples(report->samples);
  summary->set_policy_version(report->policy_version);
  summary->set_job_id(report->job_id);
  summary->set_effective_sample_size(report->effective_sample_size);
  for (const auto& [task, mass] : report->mass_per_task) (*summary->mutable_mass_per_task())[task] = mass;
  for (const jobs::WeightsRow& row : report->lowest) to_proto(row, summary->add_lowest());
  for (const jobs::WeightsRow& row : report->highest) to_proto(row, summary->add_highest());
  return new QueueWriter<v1::ImportanceWeightsChunk>(std::move(chunks));
}

namespace {

// GetWorldModel's data chunks: well under gRPC's default 4 MB message limit.
constexpr size_t kWorldModelChunkBytes = 1 << 20;
// ReadStates' states per message.
constexpr int kStatesPerChunk = 256;

}  // namespace

grpc::ServerWriteReactor<v1::WorldModelChunk>* ModelServiceImpl::GetWorldModel(
    grpc::CallbackServerContext* context, const v1::GetWorldModelRequest* request) {
  absl::StatusOr<security::Caller> caller = access_->Check(context, "/metaadapt.v1.ModelService/GetWorldModel", *request);
  if (!caller.ok()) return Refuse<v1::WorldModelChunk>(caller.status());
  if (request->version() < 0) {
    return Refuse<v1::WorldModelChunk>(absl::InvalidArgumentError("version: negative"));
  }
  std::vector<v1::WorldModelChunk> chunks;
  if (request->metadata_only()) {
    absl::StatusOr<v1::WorldModel> header = deps_.world_models->GetHeader(request->version());
    if (!header.ok()) return Refuse<v1::WorldModelChunk>(header.status());
    Access::Redact(*caller, &*header);
    *chunks.emplace_back().mutable_header() = *std::move(header);
    return new QueueWriter<v1::WorldModelChunk>(std::move(chunks));
  }
  absl::StatusOr<jobs::SerializedWorldModel> model = deps_.world_models->GetSerialized(request->version());
  if (!model.ok()) return Refuse<v1::WorldModelChunk>(model.status());
  // The sheet shows frames of the training episodes: of every task the
  // model was trained on.
  if (request->include_reconstruction_sheet()) {
    for (const std::string& task : model->header.provenance().tasks()) {
      if (!Access::Reaches(*caller, task)) {
        return Refuse<v1::WorldModelChunk>(absl::PermissionDeniedError(absl::StrCat(
            "GetWorldModel: include_reconstruction_sheet: the sheet shows frames of training tasks token '",
            caller->token_id, "' is not bound to")));
      }
    }
  }
  v1::WorldModelChunk& first = chunks.emplace_back();
  *first.mutable_header() = model->header;
  Access::Redact(*caller, first.mutable_header());
  first.set_serialized_bytes(static_cast<int64_t>(model->bytes.size()));
  first.set_serialized_xxh64(model->xxh64);
  for (size_t at = 0; at < model->bytes.size(); at += kWorldModelChunkBytes) {
    v1::WorldModelChunk& chunk = at == 0 ? first : chunks.emplace_back();
    chunk.set_data(model->bytes.substr(at, kWorldModelChunkBytes));
  }
  if (request->include_reconstruction_sheet()) {
    absl::StatusOr<std::string> sheet = deps_.world_models->GetSheet(model->header.version());
    if (!sheet.ok()) return Refuse<v1::WorldModelChunk>(sheet.status());
    chunks.emplace_back().set_reconstruction_sheet_png(*std::move(sheet));
  }
  return new QueueWriter<v1::WorldModelChunk>(std::move(chunks));
}

grpc::ServerUnaryReactor* ModelServiceImpl::ListWorldModels(grpc::CallbackServerContext* context,
                                                            const v1::ListWorldModelsRequest* request,
                                                            v1::ListWorldModelsResponse* response) {
  absl::StatusOr<security::Caller> caller = access_->Check(context, "/metaadapt.v1.ModelService/ListWorldModels", *request);
  if (!caller.ok()) return FinishNow(context, caller.status());
  absl::StatusOr<std::vector<v1::WorldModel>> models = deps_.world_models->List();
  if (models.ok()) {
    for (v1::WorldModel& m : *models) {
      Access::Redact(*caller, &m);
      *response->add_world_models() = std::move(m);
    }
  }
  return FinishNow(context, models.status());
}

grpc::ServerWriteReactor<v1::StatesChunk>* ModelServiceImpl::ReadStates(
    grpc::CallbackServerContext* context, const v1::ReadStatesRequest* request) {
  absl::StatusOr<security::Caller> caller = access_->Check(context, "/metaadapt.v1.ModelService/ReadStates", *request);
  if (!caller.ok()) return Refuse<v1::StatesChunk>(caller.status());
  if (request->world_model_version() < 0 || request->start_index() < 0 || request->limit() < 0) {
    return Refuse<v1::StatesChunk>(absl::InvalidArgumentError(
        request->world_model_version() < 0 ? "world_model_version: negative"
        : request->start_index() < 0       ? "start_index: negative"
                                           : "limit: negative"));
  }
  absl::StatusOr<jobs::StatesTarget> target = jobs::ResolveStatesTarget(
      *deps_.store, *deps_.world_models, request->episode_id(), request->world_model_version());
  if (!target.ok()) return Refuse<v1::StatesChunk>(target.status());
  const int64_t id = target->episode_id;
  // Missing states are computed on the cache's worker, not here.
  auto* writer = new QueueWriter<v1::StatesChunk>();
  jobs::StateCache* cache = deps_.state_cache;
  const int64_t version = target->version;
  const int64_t from = request->start_index();
  const int64_t limit = request->limit();
  cache->EnsureAsync(version, {id}, [writer, cache, version, id, from, limit](
                                        absl::StatusOr<jobs::EnsureReport> report) {
    if (!report.ok()) return writer->Start({}, report.status());
    absl::StatusOr<std::vector<jobs::StateCache::Row>> rows = cache->Read(version, id, from, limit);
    if (!rows.ok()) return writer->Start({}, rows.status());
    std::vector<v1::StatesChunk> chunks;
    for (size_t i = 0; i < rows->size(); ++i) {
      if (i % kStatesPerChunk == 0) chunks.emplace_back().set_world_model_version(version);
      v1::StepState* state = chunks.back().add_states();
      state->set_step_index((*rows)[i].index);
      state->mutable_state()->Add((*rows)[i].state.begin(), (*rows)[i].state.end());
    }
    writer->Start(std::move(chunks), absl::OkStatus());
  });
  return writer;
}

}  // namespace metaadapt::service
