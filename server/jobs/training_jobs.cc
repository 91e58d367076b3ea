#include "server/jobs/training_jobs.h"

#include <chrono>
#include <cmath>
#include <cstring>

#include "absl/container/flat_hash_map.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "common/learning/standardize.h"
#include "common/log.h"
#include "common/status.h"
#include "server/jobs/state_cache.h"
#include "server/jobs/world_model_store.h"

namespace metaadapt::jobs {
namespace {

learning::WeightSharing ToSharing(v1::WeightSharing s) {
  switch (s) {
    case v1::WEIGHT_SHARING_PER_EPISODE: return learning::WeightSharing::kPerEpisode;
    case v1::WEIGHT_SHARING_PER_TASK: return learning::WeightSharing::kPerTask;
    default: return learning::WeightSharing::kPerSample;
  }
}

v1::WeightSharing Normalized(v1::WeightSharing s) {
  return s == v1::WEIGHT_SHARING_UNSPECIFIED ? v1::WEIGHT_SHARING_PER_SAMPLE : s;
}

std::string Names(const std::vector<storage::TaskRecord>& tasks) {
  std::vector<std::string> names;
  for (const auto& t : tasks) names.push_back(absl::StrCat("'", t.task.name(), "'"));
  return absl::StrJoin(names, ", ");
}

absl::StatusOr<int> CommonActionCount(const std::vector<storage::TaskRecord>& tasks) {
  int count = 0;
  for (const auto& t : tasks) {
    if (count != 0 && t.task.action_count() != count) {
      return absl::InvalidArgumentError(absl::StrCat(
          "train_tasks: task '", t.task.name(), "' has ", t.task.action_count(),
          " actions, others ", count, "; one policy needs one action set"));
    }
    count = t.task.action_count();
  }
  return count;
}

// z: the statistics its parameters take states standardised with (empty:
// raw states).
v1::Policy MakePolicy(const std::string& task, const learning::SoftmaxPolicy& policy,
                      const learning::StateStandardization& z) {
  v1::Policy out;
  out.set_task(task);
  out.set_action_count(policy.num_actions());
  out.set_state_dim(policy.state_dim());
  out.mutable_parameters()->Add(policy.parameters().data(),
                                policy.parameters().data() + policy.parameters().size());
  if (!z.empty()) {
    v1::StateStandardization* stored = out.mutable_state_standardization();
    stored->mutable_mean()->Add(z.mean.data(), z.mean.data() + z.mean.size());
    stored->mutable_scale()->Add(z.scale.data(), z.scale.data() + z.scale.size());
  }
  return out;
}

absl::StatusOr<learning::StateStandardization> StandardizationOf(const v1::Policy& p) {
  const v1::StateStandardization& z = p.state_standardization();
  return learning::StandardizationFromValues(z.mean().data(), z.mean_size(), z.scale().data(),
                                             z.scale_size(), p.state_dim());
}

absl::StatusOr<learning::SoftmaxPolicy> FromProto(const v1::Policy& p) {
  learning::VectorF theta(p.parameters_size());
  std::memcpy(theta.data(), p.parameters().data(), p.parameters_size() * sizeof(float));
  return learning::SoftmaxPolicy::FromParameters(p.action_count(), p.state_dim(), std::move(theta));
}

// Makes the stored weights and this D_train agree on what each logit
// means: per sample, rows seen before keep their order and new rows come
// after; shared, each group keeps its logit index. Returns false (start
// fresh) if a row or group the weights knew is gone.
bool AlignWithStoredWeights(const storage::ImportanceWeightsRecord& stored, Dataset& train) {
  const v1::WeightSharing sharing = Normalized(stored.sharing);
  if (sharing == v1::WEIGHT_SHARING_PER_SAMPLE) {
    absl::flat_hash_map<int64_t, int64_t> row_of;
    for (int64_t i = 0; i < train.size(); ++i) row_of[train.row_keys[i]] = i;
    std::vector<int64_t> order;
    std::vector<bool> used(train.size(), false);
    for (int64_t key : stored.logit_keys) {
      auto it = row_of.find(key);
      if (it == row_of.end()) return false;
      order.push_back(it->second);
      used[it->second] = true;
    }
    for (int64_t i = 0; i < train.size(); ++i) {
      if (!used[i]) order.push_back(i);
    }
    train.Permute(order);
    return true;
  }
  const bool by_episode = sharing == v1::WEIGHT_SHARING_PER_EPISODE;
  std::vector<int64_t>& ids = by_episode ? train.episode_ids : train.task_ids;
  std::vector<int32_t>& of = by_episode ? train.episode_of : train.task_of;
  absl::flat_hash_map<int64_t, int32_t> index_of;
  for (size_t i = 0; i < ids.size(); ++i) index_of[ids[i]] = static_cast<int32_t>(i);
  std::vector<int64_t> new_ids;
  std::vector<int32_t> remap(ids.size(), -1);
  for (int64_t key : stored.logit_keys) {
    auto it = index_of.find(key);
    if (it == index_of.end()) return false;
    remap[it->second] = static_cast<int32_t>(new_ids.size());
    new_ids.push_back(key);
  }
  for (size_t i = 0; i < ids.size(); ++i) {
    if (remap[i] < 0) {
      remap[i] = static_cast<int32_t>(new_ids.size());
      new_ids.push_back(ids[i]);
    }
  }
  for (int32_t& g : of) g = remap[g];
  if (!by_episode) {
    std::vector<std::string> names(new_ids.size());
    for (size_t i = 0; i < ids.size(); ++i) names[remap[i]] = train.task_names[i];
    train.task_names = std::move(names);
  }
  ids = std::move(new_ids);
  return true;
}

// The states a job trains on, and which world model made them (0: the
// recorded feature vectors).
struct StateChoice {
  std::shared_ptr<StateSource> source;
  int64_t world_model_version = 0;
  std::string Describe() const {
    return world_model_version == 0
               ? std::string("feature-vector states")
               : absl::StrCat("states of world model version ", world_model_version,
                              " (image steps of its frame size)");
  }
};

absl::StatusOr<StateChoice> WorldModelStates(const TrainingDeps& deps, int64_t version,
                                             absl::string_view field) {
  absl::StatusOr<v1::WorldModel> header = deps.world_models->GetHeader(version);
  if (!header.ok()) {
    if (version == 0 && absl::IsNotFound(header.status())) {
      return absl::FailedPreconditionError("no world model yet: run TrainWorldModel first");
    }
    return Annotate(header.status(), field);
  }
  StateChoice choice;
  choice.world_model_version = header->version();
  choice.source = std::make_shared<WorldModelStateSource>(deps.store, deps.state_cache, *header);
  return choice;
}

StateChoice FeatureStates(const TrainingDeps& deps) {
  StateChoice choice;
  choice.source = std::shared_ptr<StateSource>(deps.states, [](StateSource*) {});  // not owned
  return choice;
}

// TrainPolicy's choice (TrainPolicyRequest.states): AUTO takes the feature
// vectors if the tasks have labelled ones, else the latest world model's
// states if it has any for them.
absl::StatusOr<StateChoice> ChooseStates(const TrainingDeps& deps, const v1::TrainPolicyRequest& request,
                                         const std::vector<storage::TaskRecord>& tasks) {
  switch (request.states()) {
    case v1::STATE_INPUT_FEATURES:
      return FeatureStates(deps);
    case v1::STATE_INPUT_WORLD_MODEL:
      return WorldModelStates(deps, request.world_model_version(), "world_model_version");
    case v1::STATE_INPUT_AUTO: {
      StateChoice features = FeatureStates(deps);
      ASSIGN_OR_RETURN(int64_t rows, features.source->Count(tasks));
      if (rows > 0) return features;
      ASSIGN_OR_RETURN(int64_t latest, deps.world_models->LatestVersion());
      if (latest == 0) return features;
      ASSIGN_OR_RETURN(StateChoice wm, WorldModelStates(deps, latest, "world_model_version"));
      return wm;
    }
    default:
      return absl::InvalidArgumentError(absl::StrCat("states: unknown StateInput ", request.states()));
  }
}

}  // namespace

absl::StatusOr<learning::TrainPolicyOptions> ToOptions(const v1::TrainPolicyParameters& p) {
  learning::TrainPolicyOptions o;
  if (p.steps() < 0 || p.steps() > 10'000'000) {
    return absl::InvalidArgumentError(
        absl::StrCat("parameters.steps: ", p.steps(), " is outside 0..10000000 (0: the default 3000)"));
  }
  if (p.steps() > 0) o.steps = p.steps();
  if (p.alpha() != 0) o.alpha = p.alpha();
  o.batch_size = p.batch_size();
  o.init_stddev = p.init_stddev();
  switch (p.optimizer()) {
    case v1::POLICY_OPTIMIZER_UNSPECIFIED:
    case v1::POLICY_OPTIMIZER_SGD: o.optimizer = learning::PolicyOptimizer::kSgd; break;
    case v1::POLICY_OPTIMIZER_ADAM: o.optimizer = learning::PolicyOptimizer::kAdam; break;
    default:
      return absl::InvalidArgumentError(absl::StrCat("parameters.optimizer: unknown value ",
                                                     static_cast<int>(p.optimizer())));
  }
  o.gradient_tolerance = p.gradient_tolerance();
  if (p.seed() != 0) o.seed = p.seed();
  RETURN_IF_ERROR(Annotate(o.Validate(), "parameters"));
  return o;
}

absl::StatusOr<learning::AdaptOptions> ToOptions(const v1::AdaptParameters& p, v1::AdaptMethod method) {
  learning::AdaptOptions o;
  switch (method) {
    case v1::ADAPT_METHOD_UNSPECIFIED:
    case v1::ADAPT_METHOD_WEIGHTED: o.method = learning::Method::kWeighted; break;
    case v1::ADAPT_METHOD_DAGGER: o.method = learning::Method::kDagger; break;
    case v1::ADAPT_METHOD_FINETUNE: o.method = learning::Method::kFinetune; break;
    default: return absl::InvalidArgumentError("method: unknown adaptation method");
  }
  if (p.iterations() < 0 || p.iterations() > 10'000'000) {
    return absl::InvalidArgumentError(absl::StrCat("parameters.iterations: ", p.iterations(),
                                                   " is outside 0..10000000 (0: the default 4000)"));
  }
  if (p.iterations() > 0) o.iterations = p.iterations();
  if (p.beta() != 0) o.beta = p.beta();
  if (p.gamma() != 0) o.gamma = p.gamma();
  if (p.inner_steps() < 0 || p.inner_steps() > 10000) {
    return absl::InvalidArgumentError(
        absl::StrCat("parameters.inner_steps: ", p.inner_steps(), " is outside 0..10000"));
  }
  if (p.inner_steps() > 0) o.inner_steps = p.inner_steps();
  if (p.inner_steps_zero()) o.inner_steps = 0;
  o.scale_free_gamma = p.scale_free_gamma();
  o.train_batch_size = p.train_batch_size();
  o.test_batch_size = p.test_batch_size();
  if (!(p.test_gradient_weight() >= 0.0f) || !std::isfinite(p.test_gradient_weight())) {
    return absl::InvalidArgumentError(absl::StrCat("parameters.test_gradient_weight: ",
                                                   p.test_gradient_weight(), " must be >= 0 and finite"));
  }
  o.lambda = p.test_gradient_weight();
  o.kl_weight = p.kl_weight();
  o.min_effective_sample_size = p.min_effective_sample_size();
  o.normalize_sample_gradients = p.normalize_sample_gradients();
  o.sharing = ToSharing(p.sharing());
  switch (p.objective()) {
    case v1::MATCH_OBJECTIVE_UNSPECIFIED:
    case v1::MATCH_OBJECTIVE_MAGNITUDE: o.objective = learning::MatchObjective::kMagnitude; break;
    case v1::MATCH_OBJECTIVE_DIRECTION: o.objective = learning::MatchObjective::kDirection; break;
    default:
      return absl::InvalidArgumentError(
          absl::StrCat("parameters.objective: unknown value ", static_cast<int>(p.objective())));
  }
  switch (p.state_precision()) {
    case v1::STATE_PRECISION_UNSPECIFIED:
    case v1::STATE_PRECISION_FLOAT32: o.state_precision = learning::StatePrecision::kFloat32; break;
    case v1::STATE_PRECISION_BFLOAT16: o.state_precision = learning::StatePrecision::kBfloat16; break;
    default:
      return absl::InvalidArgumentError(absl::StrCat("parameters.state_precision: unknown value ",
                                                     static_cast<int>(p.state_precision())));
  }
  if (p.seed() != 0) o.seed = p.seed();
  RETURN_IF_ERROR(Annotate(o.Validate(), "parameters"));
  return o;
}

absl::StatusOr<std::vector<storage::TaskRecord>> ResolveTrainTasks(
    storage::Store& store, const google::protobuf::RepeatedPtrField<std::string>& names) {
  std::vector<storage::TaskRecord> tasks;
  if (names.empty()) {
    for (const v1::Task& t : store.ListTasks(v1::SPLIT_TRAIN)) {
      ASSIGN_OR_RETURN(storage::TaskRecord record, store.FindTask(t.name()));
      tasks.push_back(std::move(record));
    }
    if (tasks.empty()) {
      return absl::FailedPreconditionError(
          "D_train is empty: there are no TRAIN tasks; create them and record demonstrations first");
    }
    return tasks;
  }
  for (const std::string& name : names) {
    absl::StatusOr<storage::TaskRecord> record = store.FindTask(name);
    if (!record.ok()) return Annotate(record.status(), "train_tasks");
    if (record->task.split() != v1::SPLIT_TRAIN) {
      return absl::InvalidArgumentError(
          absl::StrCat("train_tasks: '", name, "' is a TEST task; D_train takes TRAIN tasks only"));
    }
    tasks.push_back(*std::move(record));
  }
  return tasks;
}

absl::StatusOr<JobManager::Run> PrepareTrainPolicy(const TrainingDeps& deps,
                                                   const v1::TrainPolicyRequest& request) {
  ASSIGN_OR_RETURN(learning::TrainPolicyOptions options, ToOptions(request.parameters()));
  ASSIGN_OR_RETURN(std::vector<storage::TaskRecord> tasks,
                   ResolveTrainTasks(*deps.store, request.train_tasks()));
  ASSIGN_OR_RETURN(int actions, CommonActionCount(tasks));
  if (request.world_model_version() < 0) {
    return absl::InvalidArgumentError("world_model_version: negative");
  }
  ASSIGN_OR_RETURN(StateChoice states, ChooseStates(deps, request, tasks));
  ASSIGN_OR_RETURN(int64_t rows, states.source->Count(tasks));
  if (rows == 0) {
    return absl::FailedPreconditionError(absl::StrCat(
        "D_train is empty: no labelled steps with ", states.Describe(), " on ", Names(tasks),
        "; record expert demonstrations first (image episodes need a world model: TrainWorldModel)"));
  }
  std::optional<v1::Policy> initial;
  if (request.initial_version() < 0) {
    return absl::InvalidArgumentError("initial_version: negative");
  }
  if (request.initial_version() > 0) {
    absl::StatusOr<v1::Policy> p = deps.policies->Get("", request.initial_version(), true);
    if (!p.ok()) return Annotate(p.status(), "initial_version");
    initial = *std::move(p);
    // Continuing a policy keeps the states it takes.
    if (request.parameters().standardize_states() &&
        initial->state_standardization().mean_size() == 0) {
      return absl::InvalidArgumentError(absl::StrCat(
          "parameters.standardize_states: initial_version ", request.initial_version(),
          " takes raw states; continue it without standardize_states, or train afresh"));
    }
  }
  return JobManager::Run([deps, request, options, tasks, actions, initial,
                          states](JobContext& context) -> absl::StatusOr<int64_t> {
    ASSIGN_OR_RETURN(Dataset train, states.source->Load(tasks));
    if (train.size() == 0) return absl::FailedPreconditionError("D_train is empty");
    // The states the policy takes: the initial policy's statistics, or
    // D_train's own when asked (learning/standardize.h).
    learning::StateStandardization z;
    if (initial.has_value()) {
      ASSIGN_OR_RETURN(z, StandardizationOf(*initial));
    } else if (request.parameters().standardize_states()) {
      z = learning::ComputeStandardization(train.S);
    }
    std::optional<learning::SoftmaxPolicy> start;
    if (initial.has_value()) {
      ASSIGN_OR_RETURN(start, FromProto(*initial));
      if (start->state_dim() != train.state_dim) {
        return absl::InvalidArgumentError(absl::StrCat(
            "initial_version: policy states have ", start->state_dim(), " values, D_train's ",
            train.state_dim));
      }
    }
    learning::Standardize(z, &train.S);
    learning::RunContext run;
    run.pool = context.compute();
    run.cancel = context.cancel();
    run.progress = [&context](const learning::Progress& p) { return context.Report(p); };
    ASSIGN_OR_RETURN(learning::TrainPolicyResult result,
                     learning::TrainPolicy(train.View(), actions, start ? &*start : nullptr, options, run));
    if (context.cancel()->load()) return absl::CancelledError("cancel requested");
    v1::Policy policy = MakePolicy("", result.policy, z);
    v1::PolicyProvenance* p = policy.mutable_provenance();
    p->set_job_id(context.job_id());
    p->set_kind(v1::JOB_KIND_TRAIN_POLICY);
    p->set_base_version(request.initial_version());
    for (const std::string& name : train.task_names) p->add_train_tasks(name);
    p->set_train_samples(train.size());
    *p->mutable_train_parameters() = request.parameters();
    p->set_final_train_loss(result.train.mean_loss);
    p->set_world_model_version(states.world_model_version);
    p->set_train_steps_taken(result.steps_taken);
    p->set_final_gradient_norm(result.final_gradient_norm);
    return deps.policies->Publish(std::move(policy), nullptr);
  });
}

namespace {

// What an Adapt request resolves to before it is queued: its options, the
// test task, D_train's tasks, the base policy and where states come from.
struct AdaptInputs {
  learning::AdaptOptions options;
  storage::TaskRecord test_task;
  std::vector<storage::TaskRecord> train_tasks;
  bool needs_train = true;  // FINETUNE reads no D_train
  v1::Policy base_policy;   // with parameters
  StateChoice states;
};

// The checks Adapt makes on the RPC thread: every refusal names its field.
absl::StatusOr<AdaptInputs> ResolveAdaptInputs(const TrainingDeps& deps, const v1::AdaptRequest& request) {
  AdaptInputs in;
  ASSIGN_OR_RETURN(in.options, ToOptions(request.parameters(), request.method()));
  absl::StatusOr<storage::TaskRecord> test_task = deps.store->FindTask(request.test_task());
  if (!test_task.ok()) return Annotate(test_task.status(), "test_task");
  if (test_task->task.split() != v1::SPLIT_TEST) {
    return absl::InvalidArgumentError(absl::StrCat("test_task: '", request.test_task(),
                                                   "' is a TRAIN task; adapt to a TEST task"));
  }
  if (request.base_version() < 0) return absl::InvalidArgumentError("base_version: negative");
  absl::StatusOr<v1::Policy> base = deps.policies->Get("", request.base_version(), true);
  if (!base.ok()) {
    if (request.base_version() == 0 && absl::IsNotFound(base.status())) {
      return absl::FailedPreconditionError(
          "there is no global policy (theta*) yet: run TrainPolicy first");
    }
    return Annotate(base.status(), "base_version");
  }
  if (base->action_count() != test_task->task.action_count()) {
    return absl::InvalidArgumentError(absl::StrCat(
        "test_task: '", request.test_task(), "' has ", test_task->task.action_count(),
        " actions, the base policy ", base->action_count()));
  }
  in.needs_train = in.options.method != learning::Method::kFinetune;
  if (in.needs_train || !request.train_tasks().empty()) {
    ASSIGN_OR_RETURN(in.train_tasks, ResolveTrainTasks(*deps.store, request.train_tasks()));
  }
  // The base policy's states: those of the world model it was trained on.
  in.states = FeatureStates(deps);
  if (const int64_t wm = base->provenance().world_model_version(); wm > 0) {
    ASSIGN_OR_RETURN(in.states, WorldModelStates(deps, wm, "base_version's world model"));
  }
  ASSIGN_OR_RETURN(int64_t test_rows, in.states.source->Count({*test_task}));
  if (test_rows == 0) {
    return absl::FailedPreconditionError(absl::StrCat(
        "D_test is empty: no labelled steps with ", in.states.Describe(), " (what base policy version ",
        base->version(), " takes) on '", request.test_task(), "'; record a trial on it first"));
  }
  if (in.needs_train) {
    ASSIGN_OR_RETURN(int64_t train_rows, in.states.source->Count(in.train_tasks));
    if (train_rows == 0) {
      return absl::FailedPreconditionError(absl::StrCat(
          "D_train is empty: no labelled steps with ", in.states.Describe(), " on ", Names(in.train_tasks),
          "; record expert demonstrations first"));
    }
  }
  in.test_task = *std::move(test_task);
  in.base_policy = *std::move(base);
  return in;
}

// The test task's importance weights after a WEIGHTED run, as stored with
// its policy: the logits, and per D_train row its key, its logit and P.
std::shared_ptr<storage::ImportanceWeightsRecord> WeightsRecord(
    const std::string& task, const std::string& job_id, v1::WeightSharing sharing,
    const learning::ImportanceWeights& weights, const learning::AdaptResult& result, const Dataset& train) {
  auto stored = std::make_shared<storage::ImportanceWeightsRecord>();
  stored->task = task;
  stored->job_id = job_id;
  stored->sharing = sharing;
  stored->logits.assign(weights.p.data(), weights.p.data() + weights.p.size());
  stored->row_keys = train.row_keys;
  stored->row_weights.assign(result.P.data(), result.P.data() + result.P.size());
  stored->row_logits.resize(train.size());
  for (int64_t i = 0; i < train.size(); ++i) {
    int64_t logit = i;
    if (stored->sharing == v1::WEIGHT_SHARING_PER_EPISODE) logit = train.episode_of[i];
    if (stored->sharing == v1::WEIGHT_SHARING_PER_TASK) logit = train.task_of[i];
    stored->row_logits[i] = logit < weights.p.size() ? weights.p[logit] : 0.0f;
  }
  stored->logit_keys = stored->sharing == v1::WEIGHT_SHARING_PER_SAMPLE ? train.row_keys
                       : stored->sharing == v1::WEIGHT_SHARING_PER_EPISODE ? train.episode_ids
                                                                            : train.task_ids;
  return stored;
}

// The job: load D_test and D_train, adapt (PAPER.md section 4), publish the
// policy with its weights (WEIGHTED) in one transaction.
absl::StatusOr<int64_t> RunAdapt(const TrainingDeps& deps, const v1::AdaptRequest& request,
                                 const AdaptInputs& in, JobContext& context) {
  ASSIGN_OR_RETURN(learning::SoftmaxPolicy phi0, FromProto(in.base_policy));
  ASSIGN_OR_RETURN(Dataset test, in.states.source->Load({in.test_task}));
  Dataset train;
  if (in.needs_train) {
    ASSIGN_OR_RETURN(train, in.states.source->Load(in.train_tasks));
  }
  for (const Dataset* d : {&test, &train}) {
    if (d->size() > 0 && d->state_dim != phi0.state_dim()) {
      return absl::InvalidArgumentError(absl::StrCat(
          "states whose dimensions disagree: the base policy takes ", phi0.state_dim(),
          " values, ", d == &test ? "D_test has " : "D_train has ", d->state_dim));
    }
  }
  // The adapted policy takes the states its base takes.
  ASSIGN_OR_RETURN(const learning::StateStandardization z, StandardizationOf(in.base_policy));
  learning::Standardize(z, &test.S);
  learning::Standardize(z, &train.S);
  // The task's importance weights persist across iterations and trials.
  learning::ImportanceWeights weights;
  weights.sharing = in.options.sharing;
  const bool weighted = in.options.method == learning::Method::kWeighted;
  if (weighted && !request.parameters().reset_weights()) {
    absl::StatusOr<storage::ImportanceWeightsRecord> stored =
        deps.policies->GetWeights(in.test_task.task.name());
    if (stored.ok() && Normalized(stored->sharing) == Normalized(request.parameters().sharing())) {
      if (AlignWithStoredWeights(*stored, train)) {
        weights.p = Eigen::Map<const learning::VectorF>(stored->logits.data(),
                                                        static_cast<int64_t>(stored->logits.size()));
      } else {
        METAADAPT_LOG(INFO) << "weights of '" << in.test_task.task.name()
                            << "' refer to training steps that are gone: starting from p = 0";
      }
    }
  }
  learning::RunContext run;
  run.pool = context.compute();
  run.cancel = context.cancel();
  run.progress = [&context](const learning::Progress& p) { return context.Report(p); };
  ASSIGN_OR_RETURN(learning::AdaptResult result,
                   learning::Adapt(phi0, train.View(), test.View(), in.options,
                                   weighted ? &weights : nullptr, run));
  if (context.cancel()->load()) return absl::CancelledError("cancel requested");

  v1::Policy policy = MakePolicy(in.test_task.task.name(), result.policy, z);
  v1::PolicyProvenance* p = policy.mutable_provenance();
  p->set_job_id(context.job_id());
  p->set_kind(v1::JOB_KIND_ADAPT);
  p->set_method(request.method() == v1::ADAPT_METHOD_UNSPECIFIED ? v1::ADAPT_METHOD_WEIGHTED
                                                                 : request.method());
  p->set_base_version(in.base_policy.version());
  for (const std::string& name : train.task_names) p->add_train_tasks(name);
  p->set_train_samples(train.size());
  p->set_test_samples(test.size());
  *p->mutable_adapt_parameters() = request.parameters();
  p->set_final_train_loss(result.final_progress.weighted_train_loss);
  p->set_final_test_loss(result.final_progress.test_loss);
  p->set_final_test_accuracy(result.final_progress.test_accuracy);
  p->set_effective_sample_size(result.final_progress.effective_sample_size);
  p->set_world_model_version(in.states.world_model_version);

  std::shared_ptr<storage::ImportanceWeightsRecord> stored;
  if (weighted) {
    stored = WeightsRecord(in.test_task.task.name(), context.job_id(),
                           Normalized(request.parameters().sharing()), weights, result, train);
  }
  return deps.policies->Publish(std::move(policy), std::move(stored));
}

}  // namespace

absl::StatusOr<JobManager::Run> PrepareAdapt(const TrainingDeps& deps, const v1::AdaptRequest& request) {
  ASSIGN_OR_RETURN(AdaptInputs inputs, ResolveAdaptInputs(deps, request));
  auto in = std::make_shared<const AdaptInputs>(std::move(inputs));
  return JobManager::Run([deps, request, in](JobContext& context) -> absl::StatusOr<int64_t> {
    return RunAdapt(deps, request, *in, context);
  });
}

}  // namespace metaadapt::jobs
