#include "server/jobs/world_model_jobs.h"

#include <algorithm>
#include <chrono>
#include <memory>
#include <optional>
#include <random>
#include <set>
#include <utility>

#include <opencv2/imgproc.hpp>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "common/log.h"
#include "common/observation.h"
#include "common/status.h"
#include "common/world_model/losses.h"
#include "server/jobs/state_cache.h"
#include "server/jobs/world_model_store.h"

namespace metaadapt::jobs {
namespace {

using world_model::FrameSet;
using world_model::LatentSequence;

constexpr int64_t kDefaultMaxFrames = 50000;

struct Plan {
  world_model::VaeArchitecture vae;
  std::optional<world_model::MdnRnnArchitecture> mdn;
  world_model::VaeTrainOptions vae_options;
  world_model::MdnRnnTrainOptions mdn_options;
  int64_t max_frames = kDefaultMaxFrames;
  uint64_t seed = 1;
};

absl::Status Range(const char* field, int64_t value, int64_t lo, int64_t hi) {
  if (value < lo || value > hi) {
    return absl::InvalidArgumentError(
        absl::StrCat("parameters.", field, ": ", value, " is outside ", lo, "..", hi));
  }
  return absl::OkStatus();
}

absl::StatusOr<Plan> ToPlan(const v1::WorldModelParameters& p, int actions) {
  Plan plan;
  RETURN_IF_ERROR(Range("latent", p.latent(), 0, 1024));
  RETURN_IF_ERROR(Range("decoder_dense", p.decoder_dense(), 0, 16384));
  RETURN_IF_ERROR(Range("hidden", p.hidden(), 0, 4096));
  RETURN_IF_ERROR(Range("components", p.components(), 0, world_model::kMaxMixtureComponents));
  RETURN_IF_ERROR(Range("vae_epochs", p.vae_epochs(), 0, 10000));
  RETURN_IF_ERROR(Range("vae_batch_size", p.vae_batch_size(), 0, 4096));
  RETURN_IF_ERROR(Range("mdn_epochs", p.mdn_epochs(), 0, 10000));
  RETURN_IF_ERROR(Range("mdn_batch_size", p.mdn_batch_size(), 0, 4096));
  RETURN_IF_ERROR(Range("bptt_steps", p.bptt_steps(), 0, 100000));
  RETURN_IF_ERROR(Range("max_frames", p.max_frames(), 0, 10'000'000));
  for (int c : p.encoder_channels()) RETURN_IF_ERROR(Range("encoder_channels", c, 1, 4096));
  for (int c : p.decoder_channels()) RETURN_IF_ERROR(Range("decoder_channels", c, 1, 4096));
  if (p.latent() > 0) plan.vae.latent = p.latent();
  if (!p.encoder_channels().empty()) {
    plan.vae.encoder_channels.assign(p.encoder_channels().begin(), p.encoder_channels().end());
  }
  if (p.decoder_dense() > 0) plan.vae.decoder_dense = p.decoder_dense();
  if (!p.decoder_channels().empty()) {
    if (p.decoder_channels_size() != static_cast<int>(plan.vae.decoder_kernels.size())) {
      return absl::InvalidArgumentError(absl::StrCat(
          "parameters.decoder_channels: ", p.decoder_channels_size(), " given, the decoder has ",
          plan.vae.decoder_kernels.size(), " layers (kernels 5, 5, 6, 6)"));
    }
    plan.vae.decoder_channels.assign(p.decoder_channels().begin(), p.decoder_channels().end());
  }
  if (absl::Status s = world_model::ComputeVaeShapes(plan.vae).status(); !s.ok()) {
    return Annotate(s, "parameters");
  }
  if (p.state_kind() != v1::STATE_KIND_Z) {
    world_model::MdnRnnArchitecture m;
    m.latent = plan.vae.latent;
    m.actions = actions;
    if (p.hidden() > 0) m.hidden = p.hidden();
    if (p.components() > 0) m.components = p.components();
    plan.mdn = m;
  }
  if (p.vae_epochs() > 0) plan.vae_options.epochs = p.vae_epochs();
  if (p.vae_batch_size() > 0) plan.vae_options.batch_size = p.vae_batch_size();
  if (p.vae_learning_rate() != 0) plan.vae_options.adam.learning_rate = p.vae_learning_rate();
  if (p.free_bits() < 0) return absl::InvalidArgumentError("parameters.free_bits: must be >= 0");
  plan.vae_options.free_bits = p.free_bits_zero() ? 0.0f : (p.free_bits() > 0 ? p.free_bits() : -1.0f);
  if (p.mdn_epochs() > 0) plan.mdn_options.epochs = p.mdn_epochs();
  if (p.mdn_batch_size() > 0) plan.mdn_options.batch_size = p.mdn_batch_size();
  if (p.bptt_steps() > 0) plan.mdn_options.bptt_steps = p.bptt_steps();
  if (p.mdn_learning_rate() != 0) plan.mdn_options.adam.learning_rate = p.mdn_learning_rate();
  if (p.gradient_clip() < 0) return absl::InvalidArgumentError("parameters.gradient_clip: must be >= 0");
  if (p.gradient_clip() > 0) plan.mdn_options.gradient_clip = p.gradient_clip();
  if (p.max_frames() > 0) plan.max_frames = p.max_frames();
  if (p.seed() != 0) plan.seed = p.seed();
  plan.vae_options.seed = static_cast<uint32_t>(plan.seed);
  plan.mdn_options.seed = static_cast<uint32_t>(plan.seed + 1);
  RETURN_IF_ERROR(Annotate(plan.vae_options.Validate(), "parameters"));
  RETURN_IF_ERROR(Annotate(plan.mdn_options.Validate(), "parameters"));
  return plan;
}

absl::StatusOr<std::vector<storage::TaskRecord>> ResolveTasks(
    storage::Store& store, const google::protobuf::RepeatedPtrField<std::string>& names) {
  if (names.empty()) return ResolveTrainTasks(store, names);
  std::vector<storage::TaskRecord> tasks;
  for (const std::string& name : names) {
    absl::StatusOr<storage::TaskRecord> record = store.FindTask(name);
    if (!record.ok()) return Annotate(record.status(), "tasks");
    tasks.push_back(*std::move(record));
  }
  return tasks;
}

// The image episodes of the tasks from the sources (or those chosen by
// id); all must share one frame size (returned in *width, *height).
absl::StatusOr<std::vector<storage::ImageEpisode>> FindEpisodes(
    storage::Store& store, const std::vector<storage::TaskRecord>& tasks, const std::vector<int>& sources,
    const std::vector<int64_t>& episode_ids, int* width, int* height) {
  storage::ImageEpisodeFilter filter;
  filter.episode_ids = episode_ids;
  filter.task_ids = TaskIds(tasks);
  filter.sources.assign(sources.begin(), sources.end());
  ASSIGN_OR_RETURN(std::vector<storage::ImageEpisode> episodes, store.ListImageEpisodes(filter));
  *width = *height = 0;
  if (episodes.empty()) return episodes;
  *width = episodes[0].width;
  *height = episodes[0].height;
  for (const storage::ImageEpisode& e : episodes) {
    if (e.width != *width || e.height != *height) {
      return absl::InvalidArgumentError(absl::StrCat(
          "tasks: frames of more than one size: episode '", episodes[0].key, "' has ", *width, "x",
          *height, ", episode '", e.key, "' ", e.width, "x", e.height,
          "; one world model takes one frame size (choose tasks or sources that agree)"));
    }
  }
  return episodes;
}

}  // namespace

absl::StatusOr<std::string> ReconstructionSheet(world_model::WorldModel& model, const FrameSet& frames,
                                                int count, int scale) {
  const world_model::Shape3 shape = model.input();
  count = static_cast<int>(std::min<int64_t>(count, frames.count()));
  if (count < 1) return absl::FailedPreconditionError("reconstruction sheet: no frames");
  std::vector<int64_t> picks(count);
  for (int i = 0; i < count; ++i) picks[i] = frames.count() * i / count;
  learning::MatrixRM x(count, shape.size());
  world_model::FramesToBatch(frames, picks.data(), count, x);
  model.vae().Encode(x);
  const learning::MatrixRM mu = model.vae().mu();
  const learning::MatrixRM& x_hat = model.vae().Decode(mu);
  const int w = shape.width, h = shape.height;
  cv::Mat sheet(2 * h, count * w, CV_8UC3, cv::Scalar(0, 0, 0));
  for (int i = 0; i < count; ++i) {
    for (int row = 0; row < 2; ++row) {
      const float* src = row == 0 ? x.row(i).data() : x_hat.row(i).data();
      for (int y = 0; y < h; ++y) {
        for (int xx = 0; xx < w; ++xx) {
          cv::Vec3b& p = sheet.at<cv::Vec3b>(row * h + y, i * w + xx);
          for (int c = 0; c < 3; ++c) {
            const float v = src[(int64_t{c} * h + y) * w + xx];
            p[c] = static_cast<uint8_t>(std::clamp(v * 255.0f + 0.5f, 0.0f, 255.0f));
          }
        }
      }
    }
  }
  cv::Mat big;
  cv::resize(sheet, big, cv::Size(), scale, scale, cv::INTER_NEAREST);
  return EncodePngRgb(big);
}

namespace {

// What a TrainWorldModel request resolves to before it is queued.
struct WorldModelJob {
  Plan plan;
  std::vector<storage::ImageEpisode> episodes;
  int width = 0;  // their frames' size
  int height = 0;
  std::vector<std::string> task_names;
};

// The checks TrainWorldModel makes on the RPC thread: the episodes (chosen,
// or of the tasks and sources), one action set and one frame size, and the
// parameters; every refusal names its field.
absl::StatusOr<WorldModelJob> ValidateTrainWorldModel(const TrainingDeps& deps,
                                                      const v1::TrainWorldModelRequest& request) {
  // Chosen episodes: their ids, and their tasks (for the action count).
  std::vector<int64_t> episode_ids;
  std::vector<storage::TaskRecord> tasks;
  if (!request.episode_ids().empty()) {
    if (!request.tasks().empty() || !request.sources().empty()) {
      return absl::InvalidArgumentError(
          "episode_ids: give episodes or tasks and sources, not both");
    }
    std::set<std::string> seen_tasks;
    for (const std::string& key : request.episode_ids()) {
      ASSIGN_OR_RETURN(std::optional<storage::EpisodeSnapshot> episode, deps.store->LoadEpisode(key));
      if (!episode.has_value()) {
        return absl::NotFoundError(absl::StrCat("episode_ids: episode '", key, "' not found"));
      }
      if (!episode->shape.has_value() || episode->shape->kind == storage::ObsKind::kFeatures) {
        return absl::FailedPreconditionError(
            absl::StrCat("episode_ids: episode '", key, "' has no frames (feature vectors or no steps)"));
      }
      episode_ids.push_back(episode->id);
      if (seen_tasks.insert(episode->task.task.name()).second) tasks.push_back(episode->task);
    }
  } else {
    ASSIGN_OR_RETURN(tasks, ResolveTasks(*deps.store, request.tasks()));
  }
  int actions = 0;
  for (const auto& t : tasks) {
    if (actions != 0 && t.task.action_count() != actions) {
      return absl::InvalidArgumentError(absl::StrCat("tasks: '", t.task.name(), "' has ",
                                                     t.task.action_count(), " actions, others ",
                                                     actions, "; M takes one action set"));
    }
    actions = t.task.action_count();
  }
  std::vector<int> sources;
  for (int s : request.sources()) {
    if (!v1::Source_IsValid(s) || s == v1::SOURCE_UNSPECIFIED) {
      return absl::InvalidArgumentError(absl::StrCat("sources: ", s, " is not a Source"));
    }
    sources.push_back(s);
  }
  if (sources.empty()) sources.push_back(v1::SOURCE_EXPERT);
  ASSIGN_OR_RETURN(Plan plan, ToPlan(request.parameters(), actions));
  WorldModelJob job;
  job.plan = plan;
  ASSIGN_OR_RETURN(job.episodes, FindEpisodes(*deps.store, tasks, sources, episode_ids, &job.width, &job.height));
  if (job.episodes.empty()) {
    std::vector<std::string> names;
    for (const auto& t : tasks) names.push_back(absl::StrCat("'", t.task.name(), "'"));
    return absl::FailedPreconditionError(absl::StrCat(
        "no image episodes to train on: tasks ", absl::StrJoin(names, ", "),
        " have no recorded frames from the chosen sources (default: expert rollouts); record some "
        "first (metaadapt-sim record-expert)"));
  }
  for (const auto& t : tasks) job.task_names.push_back(t.task.name());
  return job;
}

// Progress of a TrainWorldModel job: epochs across V then M, the phase's
// own figures in WorldModelProgress.
class WorldModelReporter {
 public:
  WorldModelReporter(JobContext& context, int total_epochs)
      : context_(context), total_epochs_(total_epochs), start_(std::chrono::steady_clock::now()) {}

  double elapsed() const {
    return std::chrono::duration<double>(std::chrono::steady_clock::now() - start_).count();
  }
  // Returns false once cancellation was requested.
  bool Epoch(const std::string& phase, int epoch_offset, const world_model::TrainProgress* p,
             double items_per_second) {
    learning::Progress progress;
    progress.iteration = epoch_offset + (p ? p->epoch - (p->epoch_end ? 0 : 1) : 0);
    progress.iterations = total_epochs_;
    progress.elapsed_seconds = elapsed();
    v1::WorldModelProgress wm;
    wm.set_phase(phase);
    if (p != nullptr) {
      wm.set_epoch(p->epoch);
      wm.set_epochs(p->epochs);
      wm.set_loss(p->loss);
      wm.set_reconstruction_loss(p->reconstruction);
      wm.set_kl_loss(p->kl);
    }
    wm.set_items_per_second(items_per_second);
    return context_.Report(progress, wm);
  }
  bool States(int64_t done, int64_t of, double frames_per_second) {
    learning::Progress progress;
    progress.iteration = total_epochs_;
    progress.iterations = total_epochs_;
    progress.elapsed_seconds = elapsed();
    v1::WorldModelProgress wm;
    wm.set_phase("states");
    wm.set_episodes_done(done);
    wm.set_episodes(of);
    wm.set_items_per_second(frames_per_second);
    return context_.Report(progress, wm);
  }

 private:
  JobContext& context_;
  const int total_epochs_;
  const std::chrono::steady_clock::time_point start_;
};

// Every episode's frames (preprocessed, CHW uint8) in one buffer sized
// once from the step counts, the actions executed at each step, and where
// each episode starts (first[e]; first[episodes] = frames).
struct EpisodeFrames {
  FrameSet all;
  std::vector<std::vector<int32_t>> actions;
  std::vector<int64_t> first;
  int64_t frames() const { return first.empty() ? 0 : first.back(); }
};

absl::StatusOr<EpisodeFrames> LoadFrames(storage::Store& store, const std::vector<storage::ImageEpisode>& episodes,
                                         world_model::WorldModel& model, WorldModelReporter& report) {
  int64_t total = 0;
  for (const storage::ImageEpisode& e : episodes) total += e.steps;
  EpisodeFrames out;
  out.all.shape = model.input();
  out.all.pixels.resize(static_cast<size_t>(total * out.all.shape.size()));
  out.actions.resize(episodes.size());
  out.first.assign(episodes.size() + 1, 0);
  int64_t n = 0;
  for (size_t e = 0; e < episodes.size(); ++e) {
    out.first[e] = n;
    ASSIGN_OR_RETURN(const int64_t read,
                     ReadEpisodeFrames(store, episodes[e].key, episodes[e].steps, model,
                                       out.all.pixels.data() + n * out.all.shape.size(), &out.actions[e]));
    n += read;
    if (!report.Epoch("frames", 0, nullptr, 0.0)) return absl::CancelledError("cancel requested");
  }
  out.first[episodes.size()] = n;
  out.all.pixels.resize(static_cast<size_t>(n * out.all.shape.size()));
  return out;
}

// V (PAPER.md section 1) on at most max_frames of the frames, evenly
// spaced. Returns the final losses; *rate: V's frames per second.
absl::StatusOr<world_model::VaeLosses> TrainV(world_model::WorldModel& model, const FrameSet& all,
                                              const Plan& plan, WorldModelReporter& report, double* rate) {
  const int64_t n = all.count();
  FrameSet subset;
  const FrameSet* frames = &all;
  if (n > plan.max_frames) {
    subset.shape = all.shape;
    subset.pixels.resize(static_cast<size_t>(plan.max_frames * all.shape.size()));
    for (int64_t i = 0; i < plan.max_frames; ++i) {
      const int64_t src = i * n / plan.max_frames;
      std::copy_n(all.pixels.data() + src * all.shape.size(), all.shape.size(),
                  subset.pixels.data() + i * all.shape.size());
    }
    frames = &subset;
  }
  return world_model::TrainVae(model.vae(), *frames, plan.vae_options,
                               [&](const world_model::TrainProgress& p) {
                                 *rate = p.items_per_second;
                                 return report.Epoch("vae", 0, &p, p.items_per_second);
                               });
}

// M on each episode's latent means with its executed actions (its
// training sequences, returned in *sequences: the episodes' states are
// computed from them). Returns M's final NLL (0 without M).
absl::StatusOr<double> TrainM(world_model::WorldModel& model, const EpisodeFrames& frames, const Plan& plan,
                              WorldModelReporter& report, std::vector<LatentSequence>* sequences) {
  sequences->assign(frames.actions.size(), LatentSequence());
  for (size_t e = 0; e < frames.actions.size(); ++e) {
    model.EncodeFrames(frames.all, frames.first[e], frames.first[e + 1] - frames.first[e], &(*sequences)[e].z);
    (*sequences)[e].actions = frames.actions[e];
  }
  world_model::MdnRnn* rnn = model.rnn();
  if (rnn == nullptr) return 0.0;
  return world_model::TrainMdnRnn(*rnn, *sequences, plan.mdn_options, [&](const world_model::TrainProgress& p) {
    return report.Epoch("mdn_rnn", plan.vae_options.epochs, &p, p.items_per_second);
  });
}

// The states of every stored image step under the new version: the
// training episodes' from their means (the cache's own computation, without
// encoding the frames again), then everyone else's. The version is
// published already: a failure or cancel here only stops the
// precomputation (the states are then computed when first needed).
void PrecomputeStates(const TrainingDeps& deps, world_model::WorldModel& model, int64_t version,
                      const std::vector<storage::ImageEpisode>& episodes,
                      const std::vector<LatentSequence>& sequences, WorldModelReporter& report) {
  for (size_t e = 0; e < episodes.size(); ++e) {
    learning::MatrixRM states;
    absl::Status status = model.LatentStates(sequences[e].z, sequences[e].actions, &states);
    if (status.ok()) status = deps.state_cache->Insert(version, episodes[e].id, std::move(states));
    if (!status.ok()) {
      METAADAPT_LOG(WARNING) << "world model " << version << ": states of episode '" << episodes[e].key
                             << "' not precomputed: " << status;
    }
  }
  absl::StatusOr<EnsureReport> cached = deps.state_cache->EnsureAll(
      version, [&](int64_t done, int64_t of, double fps) { return report.States(done, of, fps); });
  if (!cached.ok()) {
    METAADAPT_LOG(WARNING) << "world model " << version << ": states not precomputed: " << cached.status();
  } else {
    METAADAPT_LOG(INFO) << "world model " << version << ": " << cached->computed_steps
                        << " states computed, " << cached->skipped.size() << " episodes skipped";
  }
}

// The job: create and initialise the model, load the frames, train V then
// M, publish the version with its reconstruction sheet, precompute states.
absl::StatusOr<int64_t> RunTrainWorldModel(const TrainingDeps& deps, const v1::TrainWorldModelRequest& request,
                                           const WorldModelJob& job, JobContext& context) {
  const Plan& plan = job.plan;
  WorldModelReporter report(context, plan.vae_options.epochs + (plan.mdn ? plan.mdn_options.epochs : 0));
  ASSIGN_OR_RETURN(world_model::WorldModel model,
                   world_model::WorldModel::Create(plan.vae, plan.mdn,
                                                   world_model::DefaultPreprocessing(job.width, job.height),
                                                   context.compute()));
  std::mt19937 rng(static_cast<uint32_t>(plan.seed));
  model.Initialize(rng);
  ASSIGN_OR_RETURN(const EpisodeFrames frames, LoadFrames(*deps.store, job.episodes, model, report));
  double vae_rate = 0.0;
  ASSIGN_OR_RETURN(const world_model::VaeLosses vae_losses, TrainV(model, frames.all, plan, report, &vae_rate));
  std::vector<LatentSequence> sequences;
  ASSIGN_OR_RETURN(const double mdn_nll, TrainM(model, frames, plan, report, &sequences));
  if (context.cancel()->load()) return absl::CancelledError("cancel requested");

  ASSIGN_OR_RETURN(std::string sheet, ReconstructionSheet(model, frames.all, 8));
  v1::WorldModel message;
  model.ToProto(&message);
  v1::WorldModelProvenance* p = message.mutable_provenance();
  p->set_job_id(context.job_id());
  for (const std::string& t : job.task_names) p->add_tasks(t);
  p->set_episodes(static_cast<int64_t>(job.episodes.size()));
  p->set_frames(frames.frames());
  *p->mutable_parameters() = request.parameters();
  p->set_final_reconstruction_loss(vae_losses.reconstruction);
  p->set_final_kl_loss(vae_losses.kl);
  p->set_final_mdn_nll(mdn_nll);
  p->set_vae_images_per_second(vae_rate);
  ASSIGN_OR_RETURN(int64_t version, deps.world_models->Publish(std::move(message), std::move(sheet)));
  PrecomputeStates(deps, model, version, job.episodes, sequences, report);
  return version;
}

}  // namespace

absl::StatusOr<JobManager::Run> PrepareTrainWorldModel(const TrainingDeps& deps,
                                                       const v1::TrainWorldModelRequest& request) {
  ASSIGN_OR_RETURN(WorldModelJob validated, ValidateTrainWorldModel(deps, request));
  auto job = std::make_shared<const WorldModelJob>(std::move(validated));
  return JobManager::Run([deps, request, job](JobContext& context) -> absl::StatusOr<int64_t> {
    return RunTrainWorldModel(deps, request, *job, context);
  });
}

}  // namespace metaadapt::jobs
