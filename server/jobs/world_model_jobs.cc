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

struct EpisodeRef {
  int64_t id = 0;
  std::string key;
  int64_t steps = 0;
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

// The image episodes of the tasks from the sources; all must share one
// frame size (returned in *width, *height).
absl::StatusOr<std::vector<EpisodeRef>> FindEpisodes(storage::Store& store,
                                                     const std::vector<storage::TaskRecord>& tasks,
                                                     const std::vector<int>& sources,
                                                     const std::vector<int64_t>& episode_ids,
                                                     int* width, int* height) {
  std::vector<EpisodeRef> episodes;
  std::string first_key;
  *width = *height = 0;
  std::vector<std::string> source_list;
  for (int s : sources) source_list.push_back(absl::StrCat(s));
  absl::Status mismatch;
  RETURN_IF_ERROR(store.Read([&](storage::Database& db) -> absl::Status {
    const std::string which =
        episode_ids.empty()
            ? absl::StrCat("e.task_id IN (", TaskIdList(tasks), ") AND e.source IN (",
                           absl::StrJoin(source_list, ","), ")")
            : absl::StrCat("e.id IN (", absl::StrJoin(episode_ids, ","), ")");
    ASSIGN_OR_RETURN(storage::StatementLease q, db.Prepare(absl::StrCat(
        "SELECT e.id, e.episode_key, e.obs_width, e.obs_height, "
        "(SELECT COUNT(*) FROM steps s WHERE s.episode_id = e.id) FROM episodes e WHERE ", which,
        " AND e.obs_kind IS NOT NULL AND e.obs_kind <> 4 ORDER BY e.id")));
    while (true) {
      ASSIGN_OR_RETURN(bool row, q->Step());
      if (!row) break;
      EpisodeRef ref{q->ColumnInt(0), std::string(q->ColumnText(1)), q->ColumnInt(4)};
      const int w = static_cast<int>(q->ColumnInt(2));
      const int h = static_cast<int>(q->ColumnInt(3));
      if (ref.steps == 0) continue;
      if (episodes.empty()) {
        *width = w;
        *height = h;
        first_key = ref.key;
      } else if ((w != *width || h != *height) && mismatch.ok()) {
        mismatch = absl::InvalidArgumentError(absl::StrCat(
            "tasks: frames of more than one size: episode '", first_key, "' has ", *width, "x",
            *height, ", episode '", ref.key, "' ", w, "x", h,
            "; one world model takes one frame size (choose tasks or sources that agree)"));
      }
      episodes.push_back(std::move(ref));
    }
    return absl::OkStatus();
  }));
  RETURN_IF_ERROR(mismatch);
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

absl::StatusOr<JobManager::Run> PrepareTrainWorldModel(const TrainingDeps& deps,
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
  int width = 0, height = 0;
  ASSIGN_OR_RETURN(std::vector<EpisodeRef> episodes,
                   FindEpisodes(*deps.store, tasks, sources, episode_ids, &width, &height));
  if (episodes.empty()) {
    std::vector<std::string> names;
    for (const auto& t : tasks) names.push_back(absl::StrCat("'", t.task.name(), "'"));
    return absl::FailedPreconditionError(absl::StrCat(
        "no image episodes to train on: tasks ", absl::StrJoin(names, ", "),
        " have no recorded frames from the chosen sources (default: expert rollouts); record some "
        "first (metaadapt-sim record-expert)"));
  }
  std::vector<std::string> task_names;
  for (const auto& t : tasks) task_names.push_back(t.task.name());

  return JobManager::Run([deps, request, plan, episodes, width, height,
                          task_names](JobContext& context) -> absl::StatusOr<int64_t> {
    const auto start = std::chrono::steady_clock::now();
    auto elapsed = [&] {
      return std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
    };
    const int total_epochs = plan.vae_options.epochs + (plan.mdn ? plan.mdn_options.epochs : 0);
    auto report = [&](const std::string& phase, int epoch_offset, const world_model::TrainProgress* p,
                      double items_per_second) {
      learning::Progress progress;
      progress.iteration = epoch_offset + (p ? p->epoch - (p->epoch_end ? 0 : 1) : 0);
      progress.iterations = total_epochs;
      progress.elapsed_seconds = elapsed();
      v1::WorldModelProgress wm;
      wm.set_phase(phase);
      if (p != nullptr) {
        wm.set_epoch(p->epoch);
        wm.set_epochs(p->epochs);
        wm.set_loss(p->loss);
        wm.set_reconstruction_loss(p->reconstruction);
        wm.set_kl_loss(p->kl);
        progress.weighted_train_loss = p->loss;
      }
      wm.set_items_per_second(items_per_second);
      return context.Report(progress, wm);
    };

    ASSIGN_OR_RETURN(world_model::WorldModel model,
                     world_model::WorldModel::Create(plan.vae, plan.mdn,
                                                     world_model::DefaultPreprocessing(width, height),
                                                     context.compute()));
    std::mt19937 rng(static_cast<uint32_t>(plan.seed));
    model.Initialize(rng);

    // Frames of every episode (preprocessed, CHW uint8) and the actions
    // executed at each step. Preallocated from the step counts.
    int64_t total = 0;
    for (const EpisodeRef& e : episodes) total += e.steps;
    FrameSet all;
    all.shape = model.input();
    all.pixels.resize(static_cast<size_t>(total * all.shape.size()));
    std::vector<std::vector<int32_t>> actions(episodes.size());
    std::vector<int64_t> first(episodes.size() + 1, 0);
    int64_t n = 0;
    for (size_t e = 0; e < episodes.size(); ++e) {
      first[e] = n;
      ASSIGN_OR_RETURN(const int64_t read,
                       ReadEpisodeFrames(*deps.store, episodes[e].key, episodes[e].steps, model,
                                         all.pixels.data() + n * all.shape.size(), &actions[e]));
      n += read;
      if (!report("frames", 0, nullptr, 0.0)) return absl::CancelledError("cancel requested");
    }
    first[episodes.size()] = n;
    all.pixels.resize(static_cast<size_t>(n * all.shape.size()));

    // V on at most max_frames of them, evenly spaced.
    FrameSet train_frames;
    const FrameSet* vae_frames = &all;
    if (n > plan.max_frames) {
      train_frames.shape = all.shape;
      train_frames.pixels.resize(static_cast<size_t>(plan.max_frames * all.shape.size()));
      for (int64_t i = 0; i < plan.max_frames; ++i) {
        const int64_t src = i * n / plan.max_frames;
        std::copy_n(all.pixels.data() + src * all.shape.size(), all.shape.size(),
                    train_frames.pixels.data() + i * all.shape.size());
      }
      vae_frames = &train_frames;
    }
    double vae_rate = 0.0;
    ASSIGN_OR_RETURN(world_model::VaeLosses vae_losses,
                     world_model::TrainVae(model.vae(), *vae_frames, plan.vae_options,
                                           [&](const world_model::TrainProgress& p) {
                                             vae_rate = p.items_per_second;
                                             return report("vae", 0, &p, p.items_per_second);
                                           }));
    // The latent means of each episode with its executed actions: M's
    // training sequences, and (with M) the episodes' states.
    std::vector<LatentSequence> sequences(episodes.size());
    for (size_t e = 0; e < episodes.size(); ++e) {
      model.EncodeFrames(all, first[e], first[e + 1] - first[e], &sequences[e].z);
      sequences[e].actions = actions[e];
    }
    double mdn_nll = 0.0;
    if (world_model::MdnRnn* rnn = model.rnn()) {
      ASSIGN_OR_RETURN(mdn_nll, world_model::TrainMdnRnn(*rnn, sequences, plan.mdn_options,
                                                         [&](const world_model::TrainProgress& p) {
                                                           return report("mdn_rnn", plan.vae_options.epochs,
                                                                         &p, p.items_per_second);
                                                         }));
    }
    if (context.cancel()->load()) return absl::CancelledError("cancel requested");

    ASSIGN_OR_RETURN(std::string sheet, ReconstructionSheet(model, all, 8));
    v1::WorldModel message;
    model.ToProto(&message);
    v1::WorldModelProvenance* p = message.mutable_provenance();
    p->set_job_id(context.job_id());
    for (const std::string& t : task_names) p->add_tasks(t);
    p->set_episodes(static_cast<int64_t>(episodes.size()));
    p->set_frames(n);
    *p->mutable_parameters() = request.parameters();
    p->set_final_reconstruction_loss(vae_losses.reconstruction);
    p->set_final_kl_loss(vae_losses.kl);
    p->set_final_mdn_nll(mdn_nll);
    p->set_vae_images_per_second(vae_rate);
    ASSIGN_OR_RETURN(int64_t version, deps.world_models->Publish(std::move(message), std::move(sheet)));

    // The states of every stored image step under the new model: the
    // training episodes' from their means (the cache's own computation,
    // without encoding the frames again), then everyone else's. Published
    // already: a cancel here only stops the precomputation (the states are
    // then computed when first needed).
    for (size_t e = 0; e < episodes.size(); ++e) {
      learning::MatrixRM states;
      RETURN_IF_ERROR(model.LatentStates(sequences[e].z, sequences[e].actions, &states));
      RETURN_IF_ERROR(deps.state_cache->Insert(version, episodes[e].id, std::move(states)));
    }
    absl::StatusOr<EnsureReport> cached = deps.state_cache->EnsureAll(
        version, [&](int64_t done, int64_t of, double fps) {
          learning::Progress progress;
          progress.iteration = total_epochs;
          progress.iterations = total_epochs;
          progress.elapsed_seconds = elapsed();
          v1::WorldModelProgress wm;
          wm.set_phase("states");
          wm.set_epoch(static_cast<int32_t>(done));
          wm.set_epochs(static_cast<int32_t>(of));
          wm.set_items_per_second(fps);
          return context.Report(progress, wm);
        });
    if (!cached.ok()) {
      METAADAPT_LOG(WARNING) << "world model " << version << ": states not precomputed: " << cached.status();
    } else {
      METAADAPT_LOG(INFO) << "world model " << version << ": " << cached->computed_steps
                          << " states computed, " << cached->skipped.size() << " episodes skipped";
    }
    return version;
  });
}

}  // namespace metaadapt::jobs
