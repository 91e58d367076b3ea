#include "client/sim/experiment.h"

#include <google/protobuf/io/tokenizer.h>
#include <google/protobuf/text_format.h>
#include <google/protobuf/util/message_differencer.h>
#include <grpcpp/grpcpp.h>

#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <functional>
#include <map>
#include <numeric>
#include <random>
#include <set>
#include <tuple>
#include <sstream>
#include <vector>

#include "absl/strings/match.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_split.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_join.h"
#include "absl/time/clock.h"
#include "client/lib/agent.h"
#include "client/lib/models.h"
#include "client/lib/channel.h"
#include "common/grpc_status.h"
#include "common/status.h"
#include "metaadapt/v1/demonstration.grpc.pb.h"
#include "metaadapt/v1/model.grpc.pb.h"
#include "metaadapt/v1/training.grpc.pb.h"

namespace metaadapt::sim {
namespace {

namespace fs = std::filesystem;

// config.textproto's first line: the run id the run's server task names use.
constexpr const char* kRunIdPrefix = "# run_id: ";

constexpr uint64_t kSeedStride = 100000;
uint64_t ExpertSeed(uint64_t s, int e) { return kSeedStride * s + static_cast<uint64_t>(e); }
uint64_t DaggerSeed(uint64_t s, int r) { return kSeedStride * s + 10000 + static_cast<uint64_t>(r); }
uint64_t TrialSeed(uint64_t s, int t) { return kSeedStride * s + 20000 + static_cast<uint64_t>(t); }
uint64_t EvaluationSeed(uint64_t s, int i) { return kSeedStride * s + 30000 + static_cast<uint64_t>(i); }
uint64_t TrainCheckSeed(uint64_t s, int i) { return kSeedStride * s + 40000 + static_cast<uint64_t>(i); }
uint64_t FrameSeed(uint64_t s, int e) { return kSeedStride * s + 50000 + static_cast<uint64_t>(e); }

bool ValidName(const std::string& s, bool upper_ok) {
  if (s.empty()) return false;
  for (char c : s) {
    const bool ok = (c >= 'a' && c <= 'z') || (c >= '0' && c <= '9') || c == '-' ||
                    (upper_ok && c >= 'A' && c <= 'Z');
    if (!ok) return false;
  }
  return true;
}

const char* MethodName(v1::AdaptMethod m) {
  switch (m) {
    case v1::ADAPT_METHOD_DAGGER: return "DAgger";
    case v1::ADAPT_METHOD_FINETUNE: return "Fine-tune";
    default: return "Weighted";
  }
}

// The paper's Table I (PAPER.md section 5), by method and trials.
std::string PaperCell(v1::AdaptMethod m, int trials) {
  static const std::map<std::pair<int, int>, const char*> kTable = {
      {{v1::ADAPT_METHOD_DAGGER, 1}, "5.1 ± 0.8"},    {{v1::ADAPT_METHOD_DAGGER, 2}, "6.2 ± 1.3"},
      {{v1::ADAPT_METHOD_DAGGER, 5}, "8.5 ± 1.1"},    {{v1::ADAPT_METHOD_FINETUNE, 1}, "9.2 ± 0.9"},
      {{v1::ADAPT_METHOD_FINETUNE, 2}, "12.6 ± 1.5"}, {{v1::ADAPT_METHOD_FINETUNE, 5}, "17.9 ± 2.8"},
      {{v1::ADAPT_METHOD_WEIGHTED, 1}, "21.5 ± 5.1"}, {{v1::ADAPT_METHOD_WEIGHTED, 2}, "39.7 ± 7.2"},
      {{v1::ADAPT_METHOD_WEIGHTED, 5}, "53.2 ± 3.3"},
  };
  const auto it = kTable.find({m == v1::ADAPT_METHOD_UNSPECIFIED ? v1::ADAPT_METHOD_WEIGHTED : m, trials});
  return it == kTable.end() ? "" : it->second;
}

std::string Csv(const std::string& s) {
  if (s.find_first_of(",\"\n") == std::string::npos) return s;
  std::string out = "\"";
  for (char c : s) out += c == '"' ? std::string("\"\"") : std::string(1, c);
  return out + "\"";
}

// One line of a CSV written by Csv(): fields, quotes undone.
std::vector<std::string> SplitCsv(const std::string& line) {
  std::vector<std::string> fields(1);
  bool quoted = false;
  for (size_t i = 0; i < line.size(); ++i) {
    const char c = line[i];
    if (quoted) {
      if (c == '"' && i + 1 < line.size() && line[i + 1] == '"') {
        fields.back() += '"';
        ++i;
      } else if (c == '"') {
        quoted = false;
      } else {
        fields.back() += c;
      }
    } else if (c == '"') {
      quoted = true;
    } else if (c == ',') {
      fields.emplace_back();
    } else {
      fields.back() += c;
    }
  }
  return fields;
}

struct MeanStd {
  double mean = 0.0, std = 0.0;
  int n = 0;
};
MeanStd Summarize(const std::vector<double>& v) {
  MeanStd m;
  m.n = static_cast<int>(v.size());
  if (v.empty()) return m;
  for (double x : v) m.mean += x;
  m.mean /= m.n;
  if (m.n > 1) {
    double ss = 0.0;
    for (double x : v) ss += (x - m.mean) * (x - m.mean);
    m.std = std::sqrt(ss / (m.n - 1));  // sample standard deviation over seeds
  }
  return m;
}

// Every aggregated number of a run, in results.csv's long form.
struct Row {
  std::string table;
  uint64_t seed;
  std::string task, arm;
  int trials;
  std::string metric;
  double value;
};

class Outputs {
 public:
  // Resuming a run: whether a line of an existing CSV (its file name and
  // fields) stays. Null: every CSV starts empty.
  using Keep = std::function<bool(const std::string& file, const std::vector<std::string>& fields)>;

  absl::Status Open(const std::string& dir, const Keep& keep = nullptr) {
    dir_ = dir;
    keep_ = keep;
    std::error_code ec;
    fs::create_directories(dir, ec);
    if (ec) return absl::UnavailableError(absl::StrCat("out_dir: cannot create '", dir, "': ", ec.message()));
    RETURN_IF_ERROR(OpenCsv("episodes.csv", &episodes_, kEpisodesHeader));
    RETURN_IF_ERROR(OpenCsv("overrides.csv", &overrides_, "seed,task,arm,trial,episode_id,step,time_step"));
    RETURN_IF_ERROR(OpenCsv("adapt_progress.csv", &adapt_,
                            "seed,task,arm,trial,iteration,j,weighted_train_loss,test_loss,"
                            "test_accuracy,ess,gradient_cosine"));
    RETURN_IF_ERROR(OpenCsv("weights.csv", &weights_, "seed,task,arm,trial,episode_id,step,train_task,P,logit"));
    RETURN_IF_ERROR(OpenCsv("positions.csv", &positions_, "seed,train_task,episode_id,step,x,y"));
    return absl::OkStatus();
  }
  std::string Path(const std::string& name) const { return (fs::path(dir_) / name).string(); }

  void Add(Row row) { rows_.push_back(std::move(row)); }

  // The values of one cell across seeds.
  std::vector<double> Values(const std::string& table, const std::string& task, const std::string& arm,
                             int trials, const std::string& metric) const {
    std::vector<double> out;
    for (const auto& [seed, value] : BySeed(table, task, arm, trials, metric)) out.push_back(value);
    return out;
  }
  // The same keyed by seed (the last row of a seed counts).
  std::map<uint64_t, double> BySeed(const std::string& table, const std::string& task, const std::string& arm,
                                    int trials, const std::string& metric) const {
    std::map<uint64_t, double> out;
    for (const Row& r : rows_) {
      if (r.table == table && r.task == task && r.arm == arm && r.trials == trials && r.metric == metric) {
        out[r.seed] = r.value;
      }
    }
    return out;
  }
  const std::vector<Row>& rows() const { return rows_; }

  absl::Status WriteResultsCsv() const {
    std::ofstream out(Path("results.csv"));
    out << kResultsHeader << '\n';
    for (const Row& r : rows_) {
      out << Csv(r.table) << ',' << r.seed << ',' << Csv(r.task) << ',' << Csv(r.arm) << ',' << r.trials
          << ',' << Csv(r.metric) << ',' << absl::StrFormat("%.9g", r.value) << '\n';
    }
    out.flush();
    if (!out) return absl::UnavailableError(absl::StrCat("cannot write ", Path("results.csv")));
    return absl::OkStatus();
  }

  std::ofstream episodes_, overrides_, adapt_, weights_, positions_;

 private:
  absl::Status OpenCsv(const std::string& name, std::ofstream* out, const char* header) {
    if (keep_) {
      // The lines kept go to a new file that replaces the old one in one
      // rename, then that is appended to: a resumed run stopped at any
      // point leaves either file whole, never a cut one (the runner may
      // write nothing more to a CSV, such as positions.csv, for hours).
      ASSIGN_OR_RETURN(std::vector<std::vector<std::string>> lines, ReadCsv(name, header));
      const std::string rewritten = Path(name + ".resume");
      {
        std::ofstream tmp(rewritten, std::ios::trunc);
        tmp << header << '\n';
        for (const std::vector<std::string>& fields : lines) {
          if (!keep_(name, fields)) continue;
          for (size_t i = 0; i < fields.size(); ++i) tmp << (i > 0 ? "," : "") << Csv(fields[i]);
          tmp << '\n';
        }
        tmp.flush();
        if (!tmp) return absl::UnavailableError(absl::StrCat("cannot write ", rewritten));
      }
      std::error_code ec;
      fs::rename(rewritten, Path(name), ec);
      if (ec) return absl::UnavailableError(absl::StrCat("cannot replace ", Path(name), ": ", ec.message()));
      out->open(Path(name), std::ios::app);
    } else {
      out->open(Path(name), std::ios::trunc);
      *out << header << '\n';
    }
    if (!*out) return absl::UnavailableError(absl::StrCat("cannot write ", Path(name)));
    return absl::OkStatus();
  }

 public:
  // The data lines of an existing CSV of this run (FAILED_PRECONDITION if
  // missing or of another header: not a run this runner can resume).
  absl::StatusOr<std::vector<std::vector<std::string>>> ReadCsv(const std::string& name,
                                                                const std::string& header) const {
    std::ifstream in(Path(name));
    std::string line;
    // A CSV rewritten by another tool may end its lines with \r\n.
    auto next = [&in, &line] {
      if (!std::getline(in, line)) return false;
      if (!line.empty() && line.back() == '\r') line.pop_back();
      return true;
    };
    if (!in || !next() || line != header) {
      return absl::FailedPreconditionError(absl::StrCat(
          "--resume: ", Path(name), " is missing or not this runner's (header '", header, "' expected)"));
    }
    std::vector<std::vector<std::string>> lines;
    while (next()) {
      if (!line.empty()) lines.push_back(SplitCsv(line));
    }
    return lines;
  }

  // results.csv's rows that `keep` keeps, into this (resuming).
  absl::Status LoadRows() {
    ASSIGN_OR_RETURN(std::vector<std::vector<std::string>> lines,
                     ReadCsv("results.csv", kResultsHeader));
    for (const std::vector<std::string>& f : lines) {
      Row row;
      if (f.size() != 7 || !absl::SimpleAtoi(f[1], &row.seed) || !absl::SimpleAtoi(f[4], &row.trials) ||
          !absl::SimpleAtod(f[6], &row.value)) {
        return absl::FailedPreconditionError(
            absl::StrCat("--resume: ", Path("results.csv"), ": cannot read the line '", absl::StrJoin(f, ","), "'"));
      }
      row.table = f[0];
      row.task = f[2];
      row.arm = f[3];
      row.metric = f[5];
      if (!keep_ || keep_("results.csv", f)) rows_.push_back(std::move(row));
    }
    return absl::OkStatus();
  }
  static constexpr const char* kResultsHeader = "table,seed,task,arm,trials,metric,value";
  static constexpr const char* kEpisodesHeader =
      "seed,phase,task,arm,trial,episode_id,env_seed,steps,accuracy,agent_steps,agent_accuracy,overrides,progress,"
      "reward,labels";
  void SetDir(const std::string& dir) { dir_ = dir; }

 private:
  Keep keep_;

  std::string dir_;
  std::vector<Row> rows_;
};

// A job's progress stream drained to its last report; its failure as a
// status (the server's code and message).
absl::StatusOr<v1::JobProgress> Drain(grpc::ClientReader<v1::JobProgress>& reader,
                                      const std::function<void(const v1::JobProgress&)>& each) {
  v1::JobProgress progress, last;
  bool any = false;
  while (reader.Read(&progress)) {
    if (each) each(progress);
    last = progress;
    any = true;
  }
  RETURN_IF_ERROR(FromGrpcStatus(reader.Finish()));
  if (!any) return absl::InternalError("the job's progress stream ended without a report");
  if (last.state() != v1::JOB_STATE_SUCCEEDED) {
    return absl::Status(last.error_code() != 0 ? static_cast<absl::StatusCode>(last.error_code())
                                               : absl::StatusCode::kUnknown,
                        absl::StrCat("job ", last.job_id(), " ended ", v1::JobState_Name(last.state()),
                                     ": ", last.error()));
  }
  return last;
}

}  // namespace

double Auroc(const std::vector<double>& high, const std::vector<double>& low) {
  std::vector<std::pair<double, int>> all;
  all.reserve(high.size() + low.size());
  for (double x : high) all.emplace_back(x, 1);
  for (double y : low) all.emplace_back(y, 0);
  std::sort(all.begin(), all.end());
  double rank_sum = 0.0;  // ranks of `high`, 1-based, ties at their mean rank
  for (size_t i = 0; i < all.size();) {
    size_t j = i;
    while (j < all.size() && all[j].first == all[i].first) ++j;
    const double mean_rank = 0.5 * static_cast<double>(i + 1 + j);
    for (size_t k = i; k < j; ++k) {
      if (all[k].second == 1) rank_sum += mean_rank;
    }
    i = j;
  }
  const double n = static_cast<double>(high.size()), m = static_cast<double>(low.size());
  return (rank_sum - n * (n + 1) / 2) / (n * m);
}

namespace {

struct Aggregate {
  int64_t steps = 0, agreements = 0, agent_steps = 0, agent_agreements = 0, overrides = 0;
  double progress = 0.0, reward = 0.0;
  int episodes = 0;
  std::vector<int64_t> action_counts;
  void Add(const EpisodeOutcome& o) {
    if (action_counts.size() < o.action_counts.size()) action_counts.resize(o.action_counts.size(), 0);
    for (size_t a = 0; a < o.action_counts.size(); ++a) action_counts[a] += o.action_counts[a];
    steps += o.steps;
    agreements += o.agreements;
    agent_steps += o.agent_steps;
    agent_agreements += o.agent_step_agreements;
    overrides += o.overrides;
    progress += o.progress;
    reward += o.reward;
    ++episodes;
  }
  double accuracy() const { return steps > 0 ? static_cast<double>(agreements) / steps : 0.0; }
};

class Runner {
 public:
  // config: the run as a whole (what results.md reports); plan: what this
  // invocation runs (the same, except when resuming a run with more seeds,
  // test tasks or arms than it asks for).
  Runner(const ExperimentConfig& config, const ExperimentConfig& plan, Simulator& sim,
         const ExperimentOptions& options, std::ostream& progress, std::ostream& log)
      : config_(config),
        plan_(plan),
        sim_(sim),
        options_(options),
        progress_(progress),
        log_(log),
        run_(options.run_id.empty() ? config.name() : absl::StrCat(config.name(), "-", options.run_id)) {}

  absl::Status Run() {
    start_ = absl::Now();
    for (const SimulatorTask& t : sim_.tasks()) {
      if (t.split == v1::SPLIT_TRAIN && (config_.train_tasks().empty() || Contains(config_.train_tasks(), t.name))) {
        train_tasks_.push_back(t.name);
      }
      if (t.split == v1::SPLIT_TEST && (config_.test_tasks().empty() || Contains(config_.test_tasks(), t.name))) {
        test_tasks_.push_back(t.name);
      }
      if (t.split == v1::SPLIT_TEST && (plan_.test_tasks().empty() || Contains(plan_.test_tasks(), t.name))) {
        plan_test_tasks_.push_back(t.name);
      }
    }
    out_.SetDir(options_.out_dir);
    if (options_.resume) {
      RETURN_IF_ERROR(PrepareResume());
      RETURN_IF_ERROR(out_.Open(options_.out_dir, [this](const std::string& file, const std::vector<std::string>& f) {
        return KeepLine(file, f);
      }));
      RETURN_IF_ERROR(out_.LoadRows());
    } else {
      RETURN_IF_ERROR(out_.Open(options_.out_dir));
    }
    {
      std::string text;
      google::protobuf::TextFormat::PrintToString(config_, &text);
      // The run id line lets --resume find the run's server tasks.
      std::ofstream(out_.Path("config.textproto")) << kRunIdPrefix << options_.run_id << "\n" << text;
    }
    ASSIGN_OR_RETURN(std::shared_ptr<grpc::Channel> channel, client::ConnectToServer(options_.server, options_.channel));
    training_ = v1::TrainingService::NewStub(channel);
    models_ = v1::ModelService::NewStub(channel);
    demos_ = v1::DemonstrationService::NewStub(channel);
    Say(absl::StrFormat("experiment %s (server tasks %s.s<seed>.*) on %s: %d train tasks, %d test tasks, %d arms, %d seed(s), %d trials, "
                        "tau^ = %d; outputs in %s",
                        config_.name(), run_, sim_.name(), train_tasks_.size(), test_tasks_.size(),
                        config_.arms_size(), config_.seeds_size(), config_.trials(),
                        config_.adapt_iterations(), options_.out_dir));
    for (const uint64_t seed : plan_.seeds()) {
      const int index = static_cast<int>(std::find(config_.seeds().begin(), config_.seeds().end(), seed) -
                                         config_.seeds().begin());
      RETURN_IF_ERROR(RunSeed(seed, index < config_.weight_dump_seeds()));
      RETURN_IF_ERROR(out_.WriteResultsCsv());
    }
    RETURN_IF_ERROR(out_.WriteResultsCsv());
    for (std::ofstream* f : {&out_.episodes_, &out_.overrides_, &out_.adapt_, &out_.weights_, &out_.positions_}) {
      f->close();
    }
    const std::string plots = config_.plots() ? DrawPlots() : "not asked for (config.plots false)";
    RETURN_IF_ERROR(WriteMarkdown(plots));
    progress_ << TableText("accuracy", 100.0, "accuracy on held-out seeds, %");
    Say(absl::StrFormat("done in %.0f s: %s", Seconds(start_), out_.Path("results.md")));
    return absl::OkStatus();
  }

 private:
  static bool Contains(const google::protobuf::RepeatedPtrField<std::string>& list, const std::string& s) {
    return std::find(list.begin(), list.end(), s) != list.end();
  }
  static double Seconds(absl::Time since) { return absl::ToDoubleSeconds(absl::Now() - since); }
  void Say(const std::string& line) {
    progress_ << absl::StrFormat("[%6.0f s] ", Seconds(start_)) << line << std::endl;
    log_ << line << "\n";
  }
  std::string TrainName(uint64_t seed, const std::string& task) const {
    return absl::StrCat(run_, ".s", seed, ".", task);
  }
  std::string ArmName(uint64_t seed, const std::string& task, const ExperimentArm& arm) const {
    return absl::StrCat(run_, ".s", seed, ".", task, ".", arm.name());
  }
  std::string StripPrefix(uint64_t seed, const std::string& server_task) const {
    const std::string prefix = absl::StrCat(run_, ".s", seed, ".");
    return absl::StartsWith(server_task, prefix) ? server_task.substr(prefix.size()) : server_task;
  }
  void Time(const std::string& phase, absl::Time since) { phase_seconds_[phase] += Seconds(since); }

  void LogEpisodes(uint64_t seed, const std::string& phase, const std::string& task, const std::string& arm,
                   int trial, const std::vector<EpisodeOutcome>& outcomes) {
    for (const EpisodeOutcome& o : outcomes) {
      out_.episodes_ << seed << ',' << phase << ',' << Csv(task) << ',' << Csv(arm) << ',' << trial << ','
                     << Csv(o.episode_id) << ',' << o.seed << ',' << o.steps << ','
                     << absl::StrFormat("%.6f", o.accuracy()) << ',' << o.agent_steps << ','
                     << absl::StrFormat("%.6f", o.agent_steps > 0 ? static_cast<double>(o.agent_step_agreements) /
                                                                       o.agent_steps
                                                                 : 0.0)
                     << ',' << o.overrides << ',' << absl::StrFormat("%.6f", o.progress) << ','
                     << absl::StrFormat("%.4f", o.reward) << ',' << (o.corrupted ? "corrupted" : "clean") << '\n';
    }
    out_.episodes_.flush();
  }

  void WritePositions(uint64_t seed, const std::string& task, const std::vector<EpisodeOutcome>& outcomes) {
    for (const EpisodeOutcome& o : outcomes) {
      for (size_t k = 0; 2 * k + 1 < o.xy.size(); ++k) {
        out_.positions_ << seed << ',' << task << ',' << Csv(o.episode_id) << ',' << k << ','
                        << absl::StrFormat("%.2f,%.2f", o.xy[2 * k], o.xy[2 * k + 1]) << '\n';
      }
    }
    out_.positions_.flush();
  }

  // The evaluation rows of one aggregate.
  void AddEvaluation(const std::string& table, uint64_t seed, const std::string& task, const std::string& arm,
                     int trials, const Aggregate& a) {
    auto add = [&](const std::string& metric, double v) { out_.Add({table, seed, task, arm, trials, metric, v}); };
    add("accuracy", a.accuracy());
    add("agent_accuracy", a.agent_steps > 0 ? static_cast<double>(a.agent_agreements) / a.agent_steps : 0.0);
    add("overrides_per_1000_steps", a.steps > 0 ? 1000.0 * a.overrides / a.steps : 0.0);
    add("progress", a.episodes > 0 ? a.progress / a.episodes : 0.0);
    add("reward", a.episodes > 0 ? a.reward / a.episodes : 0.0);
    add("steps", static_cast<double>(a.steps));
    int64_t total = 0, most = 0;
    for (int64_t c : a.action_counts) {
      total += c;
      most = std::max(most, c);
    }
    // 1: the policy proposed one action throughout (it ignores its input).
    if (total > 0) add("dominant_action_share", static_cast<double>(most) / total);
  }

  // The world model `version`, fetched once (one seed's at a time is kept).
  absl::StatusOr<const v1::WorldModel*> WorldModel(int64_t version) {
    auto it = world_models_.find(version);
    if (it != world_models_.end()) return &it->second;
    ASSIGN_OR_RETURN(v1::WorldModel wm, client::FetchWorldModel(*models_, version));
    world_models_.clear();
    return &world_models_.emplace(version, std::move(wm)).first->second;
  }

  absl::StatusOr<std::vector<EpisodeOutcome>> Drive(EpisodePlan plan, const v1::Policy* policy) {
    if (policy != nullptr) {
      ASSIGN_OR_RETURN(plan.world_model, WorldModel(policy->provenance().world_model_version()));
      plan.policy = policy;
    }
    return sim_.Run(plan, log_);
  }

  absl::StatusOr<v1::Policy> TrainPolicy(const std::vector<std::string>& tasks, int64_t world_model,
                                         int64_t initial_version) {
    grpc::ClientContext context;
    v1::TrainPolicyRequest request;
    for (const std::string& t : tasks) request.add_train_tasks(t);
    *request.mutable_parameters() = config_.policy();
    request.set_states(v1::STATE_INPUT_WORLD_MODEL);
    request.set_world_model_version(world_model);
    request.set_initial_version(initial_version);
    auto reader = training_->TrainPolicy(&context, request);
    ASSIGN_OR_RETURN(v1::JobProgress last, Drain(*reader, nullptr));
    return client::FetchPolicy(*models_, "", last.policy_version());
  }

  absl::Status RunSeed(uint64_t seed, bool dump) {
    std::vector<std::string> train_names;
    for (const std::string& t : train_tasks_) train_names.push_back(TrainName(seed, t));
    v1::Policy theta;
    if (const auto it = resumed_setups_.find(seed); it != resumed_setups_.end()) {
      // Steps 1 to 3 finished in the run being resumed: its theta* (and so
      // its world model) and its corrupted demonstrations.
      ASSIGN_OR_RETURN(theta, client::FetchPolicy(*models_, "", it->second.theta_version));
      corrupted_episodes_ = it->second.corrupted;
      Say(absl::StrFormat("seed %d: resumed: theta* version %d on world model version %d, from the run in %s", seed,
                          theta.version(), theta.provenance().world_model_version(), options_.out_dir));
    } else {
      ASSIGN_OR_RETURN(const std::vector<std::string> wm_tasks, RecordDemonstrations(seed, train_names, dump));
      ASSIGN_OR_RETURN(const int64_t wm_version, TrainWorld(seed, wm_tasks));
      ASSIGN_OR_RETURN(theta, TrainTheta(seed, train_names, wm_version, dump));
    }
    if (config_.self_adaptation()) RETURN_IF_ERROR(AdaptToTrainTasks(seed, theta, train_names));
    for (const std::string& task : plan_test_tasks_) {
      RETURN_IF_ERROR(RunTestTask(seed, task, theta, train_names, dump));
    }
    return absl::OkStatus();
  }

  // --resume: which of this invocation's units the run being resumed
  // finished. A seed's setup (steps 1 to 3) is reused if it finished, and
  // refused if it started and did not (its demonstrations are on the
  // server; recording them again would double them). An arm on a test
  // task, or a self-adaptation to a train task, counts as finished once its
  // last Adapt and evaluation are in results.csv; an unfinished one runs
  // again from its first trial, after its server task's episodes are
  // deleted and with fresh importance weights. theta*'s evaluation on a
  // test task is always run again (it is deterministic and not recorded).
  absl::Status PrepareResume() {
    ASSIGN_OR_RETURN(const std::vector<std::vector<std::string>> episodes,
                     out_.ReadCsv("episodes.csv", Outputs::kEpisodesHeader));
    Outputs previous;
    previous.SetDir(options_.out_dir);
    RETURN_IF_ERROR(previous.LoadRows());
    for (const uint64_t seed : plan_.seeds()) {
      const std::map<uint64_t, double> all = previous.BySeed("theta_train", "(all)", "theta*", 0, "accuracy");
      const std::map<uint64_t, double> theta =
          previous.BySeed("theta", "", "", config_.dagger_rounds(), "version");
      bool started = false;
      ResumedSetup setup;
      for (const std::vector<std::string>& f : episodes) {
        if (f.size() < 15 || f[0] != absl::StrCat(seed)) continue;
        started = true;
        if (f[1] == "expert" && f[14] == "corrupted") setup.corrupted.insert(f[5]);
      }
      if (all.count(seed) > 0 && theta.count(seed) > 0) {
        setup.theta_version = static_cast<int64_t>(theta.at(seed));
        resumed_setups_.emplace(seed, std::move(setup));
      } else if (started) {
        return absl::FailedPreconditionError(absl::StrCat(
            "--resume: seed ", seed, ": its demonstrations, world model and theta* did not finish in the run in ",
            options_.out_dir, "; its episodes are on the server, so it cannot run again in this run: start a new "
            "run (another --run_id or --results) or resume without it (--only_seeds)"));
      }
      for (const std::string& task : plan_test_tasks_) {
        for (const ExperimentArm& arm : plan_.arms()) {
          const int last_evaluation = config_.evaluate_after(config_.evaluate_after_size() - 1);
          if (previous.BySeed("adapt", task, arm.name(), config_.trials(), "seconds").count(seed) > 0 &&
              previous.BySeed("evaluation", task, arm.name(), last_evaluation, "accuracy").count(seed) > 0) {
            finished_.insert({seed, task, arm.name()});
          } else {
            rerun_.insert({seed, task, arm.name()});
          }
        }
      }
      if (const ExperimentArm* arm = SelfAdaptationArm(); arm != nullptr && config_.self_adaptation()) {
        for (const std::string& task : train_tasks_) {
          if (previous.BySeed("self_adaptation", task, arm->name(), 1, "accuracy").count(seed) > 0) {
            finished_.insert({seed, task, arm->name()});
          } else {
            rerun_.insert({seed, task, arm->name()});
          }
        }
      }
    }
    return absl::OkStatus();
  }

  // --resume: whether a line of the run's CSVs stays: everything but the
  // lines of the units that run again (rerun_) and of theta*'s evaluations
  // on the test tasks this invocation runs.
  bool KeepLine(const std::string& file, const std::vector<std::string>& f) const {
    uint64_t seed = 0;
    // results.csv's seed is its second field, every other file's its first.
    if (f.size() < 2 || !absl::SimpleAtoi(f[file == "results.csv" ? 1 : 0], &seed)) return true;
    auto planned_task = [&](const std::string& task) {
      return std::find(plan_.seeds().begin(), plan_.seeds().end(), seed) != plan_.seeds().end() &&
             std::find(plan_test_tasks_.begin(), plan_test_tasks_.end(), task) != plan_test_tasks_.end();
    };
    auto rerun = [&](const std::string& task, const std::string& arm) {
      return rerun_.count({seed, task, arm}) > 0;
    };
    if (file == "results.csv") {  // table,seed,task,arm,trials,...: the table is first
      int trials = 0;
      if (f.size() < 5 || !absl::SimpleAtoi(f[4], &trials)) return true;
      const std::string& table = f[0];
      if (table == "evaluation" && trials == 0) return !planned_task(f[2]);
      if (table == "trial" || table == "adapt" || table == "evaluation" || table == "label_noise" ||
          table == "self_adaptation") {
        return !rerun(f[2], f[3]);
      }
      return true;
    }
    if (file == "episodes.csv") {  // seed,phase,task,arm,trial,...
      if (f.size() < 5) return true;
      const std::string& phase = f[1];
      if (phase == "evaluation" && f[4] == "0") return !planned_task(f[2]);
      if (phase == "trial" || phase == "evaluation" || phase == "self_trial" || phase == "self_evaluation") {
        return !rerun(f[2], f[3]);
      }
      return true;
    }
    if (file == "positions.csv") return true;
    // overrides.csv, adapt_progress.csv, weights.csv: seed,task,arm,...
    return f.size() < 3 || !rerun(f[1], f[2]);
  }

  // A unit running again after an interrupted run: its server task's
  // episodes go, so that its D_test holds only this run's trials.
  absl::Status ClearServerTask(const std::string& server_task) {
    grpc::ClientContext context;
    v1::ListEpisodesRequest request;
    request.set_task(server_task);
    v1::ListEpisodesResponse response;
    const absl::Status listed = FromGrpcStatus(demos_->ListEpisodes(&context, request, &response));
    if (absl::IsNotFound(listed)) return absl::OkStatus();
    RETURN_IF_ERROR(listed);
    for (const v1::Episode& episode : response.episodes()) {
      grpc::ClientContext delete_context;
      v1::DeleteEpisodeRequest del;
      del.set_episode_id(episode.episode_id());
      v1::DeleteEpisodeResponse deleted;
      RETURN_IF_ERROR(FromGrpcStatus(demos_->DeleteEpisode(&delete_context, del, &deleted)));
    }
    if (response.episodes_size() > 0) {
      Say(absl::StrFormat("resume: %d episode(s) of the interrupted %s deleted; it runs again from trial 1",
                          response.episodes_size(), server_task));
    }
    return absl::OkStatus();
  }

  // Whether this unit finished in the run being resumed (then it is
  // skipped); an unfinished one is cleared on the server first.
  absl::StatusOr<bool> SkipOrClear(uint64_t seed, const std::string& task, const std::string& arm,
                                   const std::string& server_task) {
    if (!options_.resume) return false;
    if (finished_.count({seed, task, arm}) > 0) {
      Say(absl::StrFormat("seed %d %s %s: finished in the run being resumed", seed, task, arm));
      return true;
    }
    RETURN_IF_ERROR(ClearServerTask(server_task));
    return false;
  }

  // The arm self-adaptation uses: the first WEIGHTED one of the run.
  const ExperimentArm* SelfAdaptationArm() const {
    for (const ExperimentArm& a : config_.arms()) {
      if (a.method() == v1::ADAPT_METHOD_WEIGHTED) return &a;
    }
    return nullptr;
  }

  // 1. The expert's demonstrations on the train tasks (some corrupted, with
  // label_noise_fraction), then the test tasks' frames for the world model
  // (test_frame_episodes); returns the server tasks the world model trains on.
  absl::StatusOr<std::vector<std::string>> RecordDemonstrations(uint64_t seed,
                                                                const std::vector<std::string>& train_names,
                                                                bool dump) {
    const absl::Time t0 = absl::Now();
    int64_t expert_steps = 0;
    // Corrupted demonstrations: round(fraction x count) of them, drawn per seed.
    const int per_task = config_.expert_episodes_per_task();
    const int demos = static_cast<int>(train_tasks_.size()) * per_task;
    std::vector<bool> corrupt(static_cast<size_t>(demos), false);
    {
      const int count = static_cast<int>(std::lround(config_.label_noise_fraction() * demos));
      std::vector<int> order(static_cast<size_t>(demos));
      std::iota(order.begin(), order.end(), 0);
      std::mt19937_64 rng(ExpertSeed(seed, 9999));
      std::shuffle(order.begin(), order.end(), rng);
      for (int k = 0; k < count; ++k) corrupt[static_cast<size_t>(order[static_cast<size_t>(k)])] = true;
    }
    corrupted_episodes_.clear();
    for (size_t i = 0; i < train_tasks_.size(); ++i) {
      for (int e = 0; e < per_task; ++e) {
        EpisodePlan plan;
        plan.task = train_tasks_[i];
        plan.server_task = train_names[i];
        plan.seeds = {ExpertSeed(seed, e)};
        plan.episode_prefix = "expert-";
        plan.keep_positions = dump;
        plan.corrupt_labels = corrupt[i * static_cast<size_t>(per_task) + static_cast<size_t>(e)];
        plan.corruption_seed = ExpertSeed(seed, 5000 + static_cast<int>(i) * per_task + e);
        ASSIGN_OR_RETURN(std::vector<EpisodeOutcome> outcomes, Drive(plan, nullptr));
        LogEpisodes(seed, "expert", train_tasks_[i], "expert", 0, outcomes);
        WritePositions(seed, train_tasks_[i], outcomes);
        for (const EpisodeOutcome& o : outcomes) {
          expert_steps += o.steps;
          if (o.corrupted) corrupted_episodes_.insert(o.episode_id);
        }
      }
    }
    Say(absl::StrFormat("seed %d: %d expert steps on %d train tasks (%d of %d demonstrations with corrupted labels)",
                        seed, expert_steps, train_names.size(), corrupted_episodes_.size(), demos));

    // Frames of the test tasks for the world model, if asked for.
    std::vector<std::string> frame_tasks;
    for (const std::string& task : test_tasks_) {
      if (config_.test_frame_episodes() == 0) break;
      EpisodePlan plan;
      plan.task = task;
      plan.server_task = absl::StrCat(run_, ".s", seed, ".", task, ".frames");
      for (int e = 0; e < config_.test_frame_episodes(); ++e) plan.seeds.push_back(FrameSeed(seed, e));
      plan.episode_prefix = "frames-";
      ASSIGN_OR_RETURN(std::vector<EpisodeOutcome> outcomes, Drive(plan, nullptr));
      LogEpisodes(seed, "test_frames", task, "expert", 0, outcomes);
      frame_tasks.push_back(plan.server_task);
    }
    if (!frame_tasks.empty()) {
      Say(absl::StrFormat("seed %d: %d episode(s) of frames of each test task for the world model (labels unused)",
                          seed, config_.test_frame_episodes()));
    }
    Time("1 expert demonstrations", t0);
    std::vector<std::string> wm_tasks = train_names;
    wm_tasks.insert(wm_tasks.end(), frame_tasks.begin(), frame_tasks.end());
    return wm_tasks;

  }

  // 2. TrainWorldModel on `tasks`; returns its version.
  absl::StatusOr<int64_t> TrainWorld(uint64_t seed, const std::vector<std::string>& tasks) {
    const absl::Time t0 = absl::Now();
    int64_t wm_version = 0;
    {
      grpc::ClientContext context;
      v1::TrainWorldModelRequest request;
      for (const std::string& t : tasks) request.add_tasks(t);
      *request.mutable_parameters() = config_.world_model();
      auto reader = training_->TrainWorldModel(&context, request);
      std::string phase;
      ASSIGN_OR_RETURN(v1::JobProgress last, Drain(*reader, [&](const v1::JobProgress& p) {
        if (p.world_model().phase() != phase) {
          phase = p.world_model().phase();
          log_ << "  world model: " << phase << "\n";
        }
      }));
      wm_version = last.world_model_version();
      ASSIGN_OR_RETURN(const v1::WorldModel* wm, WorldModel(wm_version));
      const v1::WorldModelProvenance& p = wm->provenance();
      out_.Add({"world_model", seed, "", "", 0, "version", static_cast<double>(wm_version)});
      out_.Add({"world_model", seed, "", "", 0, "frames", static_cast<double>(p.frames())});
      out_.Add({"world_model", seed, "", "", 0, "reconstruction_loss", p.final_reconstruction_loss()});
      out_.Add({"world_model", seed, "", "", 0, "kl_loss", p.final_kl_loss()});
      out_.Add({"world_model", seed, "", "", 0, "mdn_nll", p.final_mdn_nll()});
      out_.Add({"world_model", seed, "", "", 0, "state_dim", static_cast<double>(wm->state_dim())});
      Say(absl::StrFormat("seed %d: world model version %d on %d frames (reconstruction %.1f, MDN NLL %.3f)",
                          seed, wm_version, p.frames(), p.final_reconstruction_loss(), p.final_mdn_nll()));
    }
    Time("2 world model", t0);
    return wm_version;

  }

  // 3. theta*: TrainPolicy, DAgger rounds on the train tasks, and theta*'s
  // closed-loop check there.
  absl::StatusOr<v1::Policy> TrainTheta(uint64_t seed, const std::vector<std::string>& train_names,
                                        int64_t wm_version, bool dump) {
    absl::Time t0 = absl::Now();
    ASSIGN_OR_RETURN(v1::Policy theta, TrainPolicy(train_names, wm_version, 0));
    auto add_theta = [&](int round, const v1::Policy& p) {
      out_.Add({"theta", seed, "", "", round, "version", static_cast<double>(p.version())});
      out_.Add({"theta", seed, "", "", round, "train_loss", p.provenance().final_train_loss()});
      out_.Add({"theta", seed, "", "", round, "train_samples", static_cast<double>(p.provenance().train_samples())});
      out_.Add({"theta", seed, "", "", round, "gradient_norm", p.provenance().final_gradient_norm()});
    };
    add_theta(0, theta);
    Time("3 theta*", t0);
    for (int r = 1; r <= config_.dagger_rounds(); ++r) {
      t0 = absl::Now();
      Aggregate round;
      for (size_t i = 0; i < train_tasks_.size(); ++i) {
        EpisodePlan plan;
        plan.task = train_tasks_[i];
        plan.server_task = train_names[i];
        plan.seeds = {DaggerSeed(seed, r)};
        plan.trial = r;
        plan.episode_prefix = absl::StrCat("dagger", r, "-v", theta.version(), "-");
        plan.keep_positions = dump;
        ASSIGN_OR_RETURN(std::vector<EpisodeOutcome> outcomes, Drive(plan, &theta));
        LogEpisodes(seed, "dagger", train_tasks_[i], "theta", r, outcomes);
        WritePositions(seed, train_tasks_[i], outcomes);
        for (const EpisodeOutcome& o : outcomes) round.Add(o);
      }
      AddEvaluation("dagger_round", seed, "", "theta", r, round);
      Time("3 DAgger rollouts", t0);
      t0 = absl::Now();
      ASSIGN_OR_RETURN(theta, TrainPolicy(train_names, wm_version, theta.version()));
      add_theta(r, theta);
      Time("3 theta*", t0);
      Say(absl::StrFormat("seed %d: DAgger round %d: theta_%d drove the train tasks with closed-loop accuracy "
                          "%.3f, %.1f overrides / 1000 steps; theta_%d = version %d, train loss %.3f",
                          seed, r, r - 1, round.accuracy(), 1000.0 * round.overrides / std::max<int64_t>(1, round.steps),
                          r, theta.version(), theta.provenance().final_train_loss()));
    }
    // theta*'s closed-loop accuracy on the train tasks, held-out seeds.
    t0 = absl::Now();
    {
      Aggregate all;
      for (const std::string& task : train_tasks_) {
        EpisodePlan plan;
        plan.task = task;
        for (int i = 0; i < std::max(1, config_.evaluation_episodes()); ++i) plan.seeds.push_back(TrainCheckSeed(seed, i));
        ASSIGN_OR_RETURN(std::vector<EpisodeOutcome> outcomes, Drive(plan, &theta));
        LogEpisodes(seed, "theta_check", task, "theta*", 0, outcomes);
        Aggregate a;
        for (const EpisodeOutcome& o : outcomes) {
          a.Add(o);
          all.Add(o);
        }
        AddEvaluation("theta_train", seed, task, "theta*", 0, a);
      }
      AddEvaluation("theta_train", seed, "(all)", "theta*", 0, all);
      Say(absl::StrFormat("seed %d: theta* (version %d) drives the train tasks with closed-loop accuracy %.3f",
                          seed, theta.version(), all.accuracy()));
    }
    Time("5 evaluation", t0);
    return theta;

  }

  // Claim 2: each train task as a test task, one trial and one Adapt of the
  // first WEIGHTED arm, evaluated where theta* was (TrainTheta's check).
  absl::Status AdaptToTrainTasks(uint64_t seed, const v1::Policy& theta, const std::vector<std::string>& train_names) {
    const ExperimentArm* arm = SelfAdaptationArm();
    if (arm == nullptr) return absl::OkStatus();  // validated: never (self_adaptation needs one)
    const absl::Time t0 = absl::Now();
    for (const std::string& task : train_tasks_) {
      const std::string server_task = absl::StrCat(run_, ".s", seed, ".", task, ".self");
      ASSIGN_OR_RETURN(const bool skip, SkipOrClear(seed, task, arm->name(), server_task));
      if (skip) continue;
      EpisodePlan plan;
      plan.task = task;
      plan.server_task = server_task;
      plan.server_split = v1::SPLIT_TEST;
      plan.seeds = {TrialSeed(seed, 1)};
      plan.trial = 1;
      plan.episode_prefix = "self-";
      ASSIGN_OR_RETURN(std::vector<EpisodeOutcome> trial, Drive(plan, &theta));
      LogEpisodes(seed, "self_trial", task, arm->name(), 1, trial);
      ASSIGN_OR_RETURN(v1::JobProgress last, AdaptArm(seed, task, *arm, theta, train_names, server_task, 1));
      ASSIGN_OR_RETURN(const v1::Policy adapted, client::FetchPolicy(*models_, server_task, last.policy_version()));
      EpisodePlan eval;
      eval.task = task;
      for (int i = 0; i < std::max(1, config_.evaluation_episodes()); ++i) eval.seeds.push_back(TrainCheckSeed(seed, i));
      ASSIGN_OR_RETURN(std::vector<EpisodeOutcome> outcomes, Drive(eval, &adapted));
      LogEpisodes(seed, "self_evaluation", task, arm->name(), 1, outcomes);
      Aggregate a;
      for (const EpisodeOutcome& o : outcomes) a.Add(o);
      AddEvaluation("self_adaptation", seed, task, arm->name(), 1, a);
      Say(absl::StrFormat("seed %d: %s adapted to train task %s: accuracy %.3f on held-out seeds (theta* %.3f)", seed,
                          arm->name(), task, a.accuracy(),
                          Summarize(out_.Values("theta_train", task, "theta*", 0, "accuracy")).mean));
    }
    Time("4 self-adaptation", t0);
    return absl::OkStatus();
  }

  // 4. One test task: theta*'s evaluation, then every arm's trials.
  absl::Status RunTestTask(uint64_t seed, const std::string& task, const v1::Policy& theta,
                           const std::vector<std::string>& train_names, bool dump) {
    const absl::Time t0 = absl::Now();
    EpisodePlan eval;
    eval.task = task;
    for (int i = 0; i < config_.evaluation_episodes(); ++i) eval.seeds.push_back(EvaluationSeed(seed, i));
    ASSIGN_OR_RETURN(std::vector<EpisodeOutcome> base_eval, Drive(eval, &theta));
    LogEpisodes(seed, "evaluation", task, "theta*", 0, base_eval);
    Aggregate base;
    for (const EpisodeOutcome& o : base_eval) base.Add(o);
    for (const ExperimentArm& arm : config_.arms()) AddEvaluation("evaluation", seed, task, arm.name(), 0, base);
    AddEvaluation("evaluation", seed, task, "theta*", 0, base);
    Time("5 evaluation", t0);
    for (const ExperimentArm& arm : plan_.arms()) {
      ASSIGN_OR_RETURN(const bool skip, SkipOrClear(seed, task, arm.name(), ArmName(seed, task, arm)));
      if (skip) continue;
      // An arm whose Adapt fails (a diverging setting, say) is reported and
      // the run goes on with the others; a lost server ends it.
      const absl::Status arm_status = RunArm(seed, task, arm, theta, train_names, eval, dump);
      if (!arm_status.ok()) {
        if (absl::IsUnavailable(arm_status) || absl::IsDeadlineExceeded(arm_status)) return arm_status;
        const std::string failure = absl::StrCat("seed ", seed, ", ", task, ", ", arm.name(), ": ",
                                                 arm_status.ToString());
        Say(absl::StrCat("arm failed, the run goes on without it: ", failure));
        failures_.push_back(failure);
      }
      // So that a run stopped early leaves its tables so far.
      RETURN_IF_ERROR(out_.WriteResultsCsv());
      RETURN_IF_ERROR(WriteMarkdown("not drawn yet: the run is in progress, or was stopped"));
    }
    return absl::OkStatus();
  }

  // The arm's Adapt of theta* to `server_task` (its trials so far), with
  // every progress report into adapt_progress.csv; the last report.
  absl::StatusOr<v1::JobProgress> AdaptArm(uint64_t seed, const std::string& task, const ExperimentArm& arm,
                                           const v1::Policy& theta, const std::vector<std::string>& train_names,
                                           const std::string& server_task, int t) {
    grpc::ClientContext context;
    v1::AdaptRequest request;
    request.set_test_task(server_task);
    request.set_method(arm.method());
    request.set_base_version(theta.version());
    for (const std::string& n : train_names) request.add_train_tasks(n);
    *request.mutable_parameters() = arm.parameters();
    request.mutable_parameters()->set_iterations(config_.adapt_iterations());
    // Trial 1 starts from P uniform, also when an interrupted run left
    // weights on the task.
    if (t == 1) request.mutable_parameters()->set_reset_weights(true);
    auto reader = training_->Adapt(&context, request);
    absl::StatusOr<v1::JobProgress> last = Drain(*reader, [&](const v1::JobProgress& p) {
      if (p.state() != v1::JOB_STATE_RUNNING) return;
      out_.adapt_ << seed << ',' << task << ',' << arm.name() << ',' << t << ',' << p.iteration() << ','
                  << absl::StrFormat("%.6g,%.6g,%.6g,%.6g,%.6g,%.6g", p.j(), p.weighted_train_loss(), p.test_loss(),
                                     p.test_accuracy(), p.effective_sample_size(), p.gradient_cosine())
                  << '\n';
    });
    out_.adapt_.flush();
    return last;
  }

  absl::Status RunArm(uint64_t seed, const std::string& task, const ExperimentArm& arm, const v1::Policy& theta,
                      const std::vector<std::string>& train_names, const EpisodePlan& eval, bool dump) {
    const std::string server_task = ArmName(seed, task, arm);
    v1::Policy current = theta;
    int64_t time_step = 0;
    const std::set<int> evaluate(config_.evaluate_after().begin(), config_.evaluate_after().end());
    for (int t = 1; t <= config_.trials(); ++t) {
      absl::Time t0 = absl::Now();
      EpisodePlan plan;
      plan.task = task;
      plan.server_task = server_task;
      plan.seeds = {TrialSeed(seed, t)};
      plan.trial = t;
      plan.episode_prefix = absl::StrCat("trial", t, "-v", current.version(), "-");
      ASSIGN_OR_RETURN(std::vector<EpisodeOutcome> outcomes, Drive(plan, &current));
      LogEpisodes(seed, "trial", task, arm.name(), t, outcomes);
      Aggregate trial;
      for (const EpisodeOutcome& o : outcomes) {
        trial.Add(o);
        for (int64_t step : o.override_steps) {
          out_.overrides_ << seed << ',' << task << ',' << arm.name() << ',' << t << ',' << Csv(o.episode_id)
                          << ',' << step << ',' << time_step + step << '\n';
        }
        time_step += o.steps;
      }
      out_.overrides_.flush();
      AddEvaluation("trial", seed, task, arm.name(), t, trial);
      Time("4 trials", t0);

      t0 = absl::Now();
      ASSIGN_OR_RETURN(v1::JobProgress last, AdaptArm(seed, task, arm, theta, train_names, server_task, t));
      const double adapt_seconds = Seconds(t0);
      Time(absl::StrCat("4 Adapt ", arm.name()), t0);
      auto add = [&](const std::string& metric, double v) { out_.Add({"adapt", seed, task, arm.name(), t, metric, v}); };
      add("seconds", adapt_seconds);
      add("test_samples_accuracy", last.test_accuracy());
      add("test_loss", last.test_loss());
      add("weighted_train_loss", last.weighted_train_loss());
      const bool weighted = arm.method() == v1::ADAPT_METHOD_WEIGHTED;
      // Only the figures the method has: P, J and the cosine are WEIGHTED's;
      // FINETUNE reads no D_train to measure D_test's distance from.
      if (weighted) {
        add("j", last.j());
        add("effective_sample_size", last.effective_sample_size());
        add("gradient_cosine", last.gradient_cosine());
      }
      add("test_gradient_norm", last.test_gradient_norm());
      if (last.train_manifold_distance() > 0) {
        add("test_manifold_distance", last.test_manifold_distance());
        add("train_manifold_distance", last.train_manifold_distance());
      }
      ASSIGN_OR_RETURN(current, client::FetchPolicy(*models_, server_task, last.policy_version()));
      std::string weights_note;
      if (weighted) {
        ASSIGN_OR_RETURN(weights_note, ReadWeights(seed, task, arm, t, server_task, dump));
      }
      Say(absl::StrFormat("seed %d %s %s trial %d: %d steps, accuracy %.3f, %d overrides; Adapt -> v%d in %.1f s "
                          "(D_test accuracy %.3f, ESS %.1f, cos %.3f)%s",
                          seed, task, arm.name(), t, trial.steps, trial.accuracy(), trial.overrides, current.version(),
                          adapt_seconds, last.test_accuracy(), last.effective_sample_size(), last.gradient_cosine(),
                          weights_note));

      if (evaluate.count(t) > 0) {
        t0 = absl::Now();
        ASSIGN_OR_RETURN(std::vector<EpisodeOutcome> evaluated, Drive(eval, &current));
        LogEpisodes(seed, "evaluation", task, arm.name(), t, evaluated);
        Aggregate a;
        for (const EpisodeOutcome& o : evaluated) a.Add(o);
        AddEvaluation("evaluation", seed, task, arm.name(), t, a);
        Time("5 evaluation", t0);
        Say(absl::StrFormat("seed %d %s %s after %d trial(s): accuracy %.3f on %d held-out episodes, "
                            "%.1f overrides / 1000 steps, progress %.2f",
                            seed, task, arm.name(), t, a.accuracy(), a.episodes,
                            1000.0 * a.overrides / std::max<int64_t>(1, a.steps), a.progress / std::max(1, a.episodes)));
      }
    }
    return absl::OkStatus();
  }

  // The task's importance weights after a weighted Adapt: the summary's
  // mass per train task into results, every P into weights.csv when
  // dumping.
  absl::StatusOr<std::string> ReadWeights(uint64_t seed, const std::string& task, const ExperimentArm& arm,
                                          int trial, const std::string& server_task, bool dump) {
    grpc::ClientContext context;
    v1::GetImportanceWeightsRequest request;
    request.set_test_task(server_task);
    request.set_limit(dump ? 0 : 1);
    request.set_audit_size(1);
    const bool noisy = !corrupted_episodes_.empty();
    if (noisy) request.set_limit(0);
    auto reader = models_->GetImportanceWeights(&context, request);
    v1::ImportanceWeightsChunk chunk;
    v1::WeightsSummary summary;
    std::vector<double> clean_p, corrupted_p;
    while (reader->Read(&chunk)) {
      if (chunk.has_summary()) {
        summary = chunk.summary();
        continue;
      }
      if (noisy) {
        (corrupted_episodes_.count(chunk.weight().episode_id()) > 0 ? corrupted_p : clean_p)
            .push_back(chunk.weight().weight());
      }
      if (dump) {
        const v1::ImportanceWeight& w = chunk.weight();
        out_.weights_ << seed << ',' << task << ',' << arm.name() << ',' << trial << ',' << Csv(w.episode_id())
                      << ',' << w.step_index() << ',' << StripPrefix(seed, w.task()) << ','
                      << absl::StrFormat("%.6g,%.6g", w.weight(), w.p()) << '\n';
      }
    }
    RETURN_IF_ERROR(FromGrpcStatus(reader->Finish()));
    out_.weights_.flush();
    if (noisy && !clean_p.empty() && !corrupted_p.empty()) {
      auto add = [&](const std::string& metric, double v) {
        out_.Add({"label_noise", seed, task, arm.name(), trial, metric, v});
      };
      const double clean_mean = std::accumulate(clean_p.begin(), clean_p.end(), 0.0) / clean_p.size();
      const double corrupted_mean = std::accumulate(corrupted_p.begin(), corrupted_p.end(), 0.0) / corrupted_p.size();
      add("mean_p_clean", clean_mean);
      add("mean_p_corrupted", corrupted_mean);
      add("mass_corrupted", corrupted_mean * corrupted_p.size());
      add("sample_share_corrupted", static_cast<double>(corrupted_p.size()) / (clean_p.size() + corrupted_p.size()));
      add("auroc_clean_above_corrupted", Auroc(clean_p, corrupted_p));
    }
    std::string best;
    double best_mass = -1.0;
    for (const auto& [train_task, mass] : summary.mass_per_task()) {
      const std::string name = StripPrefix(seed, train_task);
      out_.Add({"adapt", seed, task, arm.name(), trial, absl::StrCat("mass:", name), mass});
      if (mass > best_mass) {
        best_mass = mass;
        best = name;
      }
    }
    return absl::StrFormat(", most P on %s (%.2f)", best, best_mass);
  }

  std::string DrawPlots() {
    const std::string script = options_.plot_script.empty() ? DefaultPlotScript() : options_.plot_script;
    const std::string command = absl::StrCat("'", options_.python, "' '", script, "' '", options_.out_dir, "' > '",
                                             out_.Path("plots.log"), "' 2>&1");
    const absl::Time t0 = absl::Now();
    const int rc = std::system(command.c_str());
    Time("6 plots", t0);
    if (rc != 0) {
      Say(absl::StrCat("plots failed (exit ", rc, "); see ", out_.Path("plots.log")));
      return absl::StrCat("failed (exit ", rc, ", see plots.log)");
    }
    return "drawn (the PNGs below)";
  }

  // "m ± s" of a cell (scaled), "n/a" if the cell has no values.
  std::string Cell(const std::string& table, const std::string& task, const std::string& arm, int trials,
                   const std::string& metric, double scale, const char* format = "%.1f") const {
    const MeanStd m = Summarize(out_.Values(table, task, arm, trials, metric));
    if (m.n == 0) return "n/a";
    // A cell over fewer seeds than the run has (an arm that failed on some,
    // or a run resumed in parts) says over how many.
    const std::string n = m.n < config_.seeds_size() ? absl::StrCat(" (n = ", m.n, ")") : "";
    return absl::StrCat(absl::StrFormat(format, scale * m.mean), " ± ", absl::StrFormat(format, scale * m.std), n);
  }

  std::vector<int> Columns() const {
    std::vector<int> cols = {0};
    for (int t : config_.evaluate_after()) cols.push_back(t);
    return cols;
  }

  // Table I's layout for one metric: one block per test task, a row per
  // arm (theta* first), a column per trial count; the paper's numbers
  // beside accuracy.
  std::string TableText(const std::string& metric, double scale, const std::string& title) const {
    std::ostringstream md;
    const bool paper = metric == "accuracy";
    for (const std::string& task : test_tasks_) {
      md << "\n**" << task << "**: " << title << " (mean ± std over " << config_.seeds_size() << " seed(s))\n\n";
      md << "| method | arm |";
      for (int t : Columns()) md << " " << t << " trial" << (t == 1 ? "" : "s") << " |";
      if (paper) md << " paper 1 / 2 / 5 |";
      md << "\n|---|---|";
      for (size_t i = 0; i < Columns().size(); ++i) md << "---|";
      if (paper) md << "---|";
      md << "\n| theta* | (no adaptation) |";
      for (int t : Columns()) md << " " << (t == 0 ? Cell("evaluation", task, "theta*", 0, metric, scale) : "") << " |";
      if (paper) md << " |";
      md << "\n";
      for (const ExperimentArm& arm : config_.arms()) {
        md << "| " << MethodName(arm.method()) << " | " << arm.name() << " |";
        for (int t : Columns()) md << " " << Cell("evaluation", task, arm.name(), t, metric, scale) << " |";
        if (paper) {
          md << " " << PaperCell(arm.method(), 1) << " / " << PaperCell(arm.method(), 2) << " / "
             << PaperCell(arm.method(), 5) << " |";
        }
        md << "\n";
      }
    }
    return md.str();
  }

  // Each arm against the FINETUNE and DAGGER arms, per task and trial count:
  // the measured verdict on the paper's ordering.
  std::string Verdicts() const {
    std::ostringstream md;
    const ExperimentArm* finetune = nullptr;
    const ExperimentArm* dagger = nullptr;
    for (const ExperimentArm& a : config_.arms()) {
      if (a.method() == v1::ADAPT_METHOD_FINETUNE && finetune == nullptr) finetune = &a;
      if (a.method() == v1::ADAPT_METHOD_DAGGER && dagger == nullptr) dagger = &a;
    }
    auto mean = [&](const std::string& task, const std::string& arm, int t) {
      return Summarize(out_.Values("evaluation", task, arm, t, "accuracy"));
    };
    // Paired differences over the seeds both arms have (they share trial
    // and evaluation seeds).
    auto diff = [&](const std::string& task, const std::string& a, const std::string& b, int t) {
      const std::map<uint64_t, double> x = out_.BySeed("evaluation", task, a, t, "accuracy");
      const std::map<uint64_t, double> y = out_.BySeed("evaluation", task, b, t, "accuracy");
      std::vector<double> d;
      for (const auto& [seed, value] : x) {
        if (const auto it = y.find(seed); it != y.end()) d.push_back(value - it->second);
      }
      return Summarize(d);
    };
    for (const ExperimentArm& arm : config_.arms()) {
      if (arm.method() != v1::ADAPT_METHOD_WEIGHTED && arm.method() != v1::ADAPT_METHOD_UNSPECIFIED) continue;
      int holds = 0, cells = 0;
      for (const std::string& task : test_tasks_) {
        for (int t : config_.evaluate_after()) {
          if (mean(task, arm.name(), t).n == 0 || (finetune != nullptr && mean(task, finetune->name(), t).n == 0)) {
            md << "- " << task << ", " << t << " trial(s): " << arm.name() << ": no evaluation (an arm failed)\n";
            continue;
          }
          const double w = mean(task, arm.name(), t).mean;
          const double f = finetune != nullptr ? mean(task, finetune->name(), t).mean : -1.0;
          const double g = dagger != nullptr ? mean(task, dagger->name(), t).mean : -1.0;
          ++cells;
          if (w > f && f > g) ++holds;
          md << "- " << task << ", " << t << " trial(s): " << arm.name() << " "
             << absl::StrFormat("%.1f %%", 100 * w);
          if (finetune != nullptr) {
            const MeanStd d = diff(task, arm.name(), finetune->name(), t);
            md << absl::StrFormat(" vs %s %.1f %% (paired difference %+.1f ± %.1f points)", finetune->name(), 100 * f,
                                  100 * d.mean, 100 * d.std);
          }
          if (dagger != nullptr) md << absl::StrFormat(" vs %s %.1f %%", dagger->name(), 100 * g);
          md << ": " << (finetune == nullptr ? "no FINETUNE arm to compare"
                         : w > f          ? "beats fine-tuning"
                                          : "does NOT beat fine-tuning")
             << "\n";
        }
      }
      md << "\n**The paper's ordering (" << arm.name() << " > fine-tune > DAgger) holds in " << holds << " of "
         << cells << " (test task, trials) cells.**\n\n";
    }
    return md.str();
  }

  // Claim 2: does adapting to a train task improve theta* there?
  std::string SelfAdaptationText() const {
    if (!config_.self_adaptation()) {
      return "- Adapting to a train task improves theta* there: not measured in this run (self_adaptation off).\n\n";
    }
    std::ostringstream md;
    md << "- Adapting to a train task improves theta* there (one trial, then one Adapt of the first weighted arm; "
          "accuracy on the held-out seeds of theta*'s check):\n\n| train task | theta* | adapted | verdict |\n"
          "|---|---|---|---|\n";
    int better = 0, tasks = 0;
    for (const std::string& task : train_tasks_) {
      std::string arm_name;
      for (const ExperimentArm& a : config_.arms()) {
        if (a.method() == v1::ADAPT_METHOD_WEIGHTED && arm_name.empty()) arm_name = a.name();
      }
      const MeanStd after = Summarize(out_.Values("self_adaptation", task, arm_name, 1, "accuracy"));
      const MeanStd before = Summarize(out_.Values("theta_train", task, "theta*", 0, "accuracy"));
      if (after.n == 0) continue;
      ++tasks;
      better += after.mean > before.mean;
      md << "| " << task << " | " << Cell("theta_train", task, "theta*", 0, "accuracy", 100.0) << " % | "
         << Cell("self_adaptation", task, arm_name, 1, "accuracy", 100.0) << " % | "
         << (after.mean > before.mean ? "improved" : "NOT improved") << " |\n";
    }
    md << "\nImproved on " << better << " of " << tasks << " train tasks.\n\n";
    return md.str();
  }

  // Claim 1: with corrupted demonstrations, do they get less P?
  std::string LabelNoiseText() const {
    if (config_.label_noise_fraction() <= 0.0f) {
      return "- Robustness to corrupted labels: not measured in this run (label_noise_fraction 0; the "
             "quick-noise and paper configs measure it).\n";
    }
    std::ostringstream md;
    md << "- Robustness to corrupted labels: " << absl::StrFormat("%.0f", 100 * config_.label_noise_fraction())
       << " % of the expert demonstrations were recorded with every label replaced by another action. After the "
          "last trial:\n\n| test task | arm | share of samples corrupted | P mass on them | mean P clean / "
          "corrupted | AUROC (P ranks clean above corrupted) | verdict |\n|---|---|---|---|---|---|---|\n";
    const int t = config_.trials();
    for (const std::string& task : test_tasks_) {
      for (const ExperimentArm& arm : config_.arms()) {
        const std::vector<double> auroc = out_.Values("label_noise", task, arm.name(), t, "auroc_clean_above_corrupted");
        if (auroc.empty()) continue;
        const MeanStd a = Summarize(auroc);
        const MeanStd share = Summarize(out_.Values("label_noise", task, arm.name(), t, "sample_share_corrupted"));
        const MeanStd mass = Summarize(out_.Values("label_noise", task, arm.name(), t, "mass_corrupted"));
        const MeanStd clean = Summarize(out_.Values("label_noise", task, arm.name(), t, "mean_p_clean"));
        const MeanStd bad = Summarize(out_.Values("label_noise", task, arm.name(), t, "mean_p_corrupted"));
        md << "| " << task << " | " << arm.name() << " | " << absl::StrFormat("%.2f", share.mean) << " | "
           << Cell("label_noise", task, arm.name(), t, "mass_corrupted", 1.0, "%.3f") << " | "
           << (bad.mean > 0 ? absl::StrFormat("%.3g", clean.mean / bad.mean) : std::string("inf")) << " | "
           << Cell("label_noise", task, arm.name(), t, "auroc_clean_above_corrupted", 1.0, "%.3f") << " | "
           << (std::abs(a.mean - 0.5) < 0.05 ? "no separation: P does not tell corrupted from clean (AUROC ~ 0.5)"
               : mass.mean < share.mean && a.mean > 0.5 ? "corrupted samples get less P"
                                                        : "corrupted samples do NOT get less P")
           << " |\n";
      }
    }
    md << "\nThe accuracies above are this run's with the corrupted D_train; compare them with a clean run's.\n\n";
    return md.str();
  }

  absl::Status WriteMarkdown(const std::string& plots) {
    std::ostringstream md;
    md << "# Experiment " << config_.name() << "\n\n";
    if (!config_.description().empty()) md << config_.description() << "\n\n";
    md << "Run `" << run_ << "` (server tasks `" << run_ << ".s<seed>.<task>[.<arm>]`); simulator " << sim_.name()
       << "; config `" << options_.config_path << "` (as run: config.textproto); "
       << config_.seeds_size() << " seed(s): " << absl::StrJoin(config_.seeds(), ", ") << "; train tasks "
       << absl::StrJoin(train_tasks_, ", ") << "; test tasks " << absl::StrJoin(test_tasks_, ", ") << "; "
       << config_.expert_episodes_per_task() << " expert episode(s) per train task, " << config_.dagger_rounds()
       << " DAgger round(s), " << config_.trials() << " trials, tau^ = " << config_.adapt_iterations()
       << " for every arm, " << config_.evaluation_episodes()
       << " held-out evaluation episode(s) per point. The world model trained on the train tasks' frames"
       << (config_.test_frame_episodes() > 0
               ? absl::StrCat(" and on ", config_.test_frame_episodes(),
                              " episode(s) of frames of each test task (their labels unused)")
               : std::string(" only, as in the paper"))
       << ". Accuracy is the agreement of the policy's action with the "
          "expert's label over every step of a supervised episode (the expert takes over in vulnerable states). "
          "Every number below comes from this run (results.csv).\n\n";
    md << "## Arms\n\n";
    for (const ExperimentArm& arm : config_.arms()) {
      std::string params;
      google::protobuf::TextFormat::Printer printer;
      printer.SetSingleLineMode(true);
      printer.PrintToString(arm.parameters(), &params);
      md << "- `" << arm.name() << "` (" << v1::AdaptMethod_Name(arm.method()) << (params.empty() ? "" : ", ") << params
         << "): " << arm.description() << "\n";
    }
    if (!failures_.empty()) {
      md << "\n## Arms that failed\n\nTheir cells after the failure are n/a.\n\n";
      for (const std::string& f : failures_) md << "- " << f << "\n";
    }
    md << "\n## Table I: accuracy after n trials\n" << TableText("accuracy", 100.0, "accuracy on held-out seeds, %");
    md << "\n## Overrides per 1,000 steps\n" << TableText("overrides_per_1000_steps", 1.0, "overrides per 1,000 steps");
    md << "\n## Completion\n" << TableText("progress", 100.0, "tiles visited, %");
    md << "\n## Reward\n" << TableText("reward", 1.0, "episode reward");
    md << "\n## Verdicts\n\n" << Verdicts();

    md << "## Why: the adaptation's own figures (after the last trial)\n\n";
    md << "| test task | arm | D_test accuracy | ESS | cos(G^T P, g_test) | D_test to D_train (z-units) | D_train to "
          "other episodes | most frequent action's share (evaluation) | Adapt s |\n|---|---|---|---|---|---|---|---|---|\n";
    for (const std::string& task : test_tasks_) {
      for (const ExperimentArm& arm : config_.arms()) {
        const int t = config_.trials();
        md << "| " << task << " | " << arm.name() << " | "
           << Cell("adapt", task, arm.name(), t, "test_samples_accuracy", 100.0) << " % | "
           << Cell("adapt", task, arm.name(), t, "effective_sample_size", 1.0) << " | "
           << Cell("adapt", task, arm.name(), t, "gradient_cosine", 1.0, "%.3f") << " | "
           << Cell("adapt", task, arm.name(), t, "test_manifold_distance", 1.0) << " | "
           << Cell("adapt", task, arm.name(), t, "train_manifold_distance", 1.0) << " | "
           << Cell("evaluation", task, arm.name(), config_.evaluate_after(config_.evaluate_after_size() - 1),
                   "dominant_action_share", 100.0) << " % | "
           << Cell("adapt", task, arm.name(), t, "seconds", 1.0) << " |\n";
      }
    }
    md << "\ntheta* proposes its most frequent action on "
       << Cell("evaluation", test_tasks_.empty() ? "" : test_tasks_[0], "theta*", 0, "dominant_action_share", 100.0)
       << " % of the steps of " << (test_tasks_.empty() ? "" : test_tasks_[0])
       << "'s evaluation episodes (100 %: one action throughout; its accuracy is then the share of the expert's labels "
          "that happen to be that action), against "
       << Cell("theta_train", "(all)", "theta*", 0, "dominant_action_share", 100.0) << " % on the train tasks.\n";
    md << "\nA test task whose D_test lies many times further from D_train than D_train's episodes lie from each "
          "other is off the world model's manifold: no reweighting of training gradients points there.\n\n";

    md << "## theta*\n\n| DAgger round | closed-loop accuracy of theta_{r-1} on the train tasks | overrides / 1,000 "
          "steps | theta_r train loss |\n|---|---|---|---|\n";
    for (int r = 1; r <= config_.dagger_rounds(); ++r) {
      md << "| " << r << " | " << Cell("dagger_round", "", "theta", r, "accuracy", 100.0) << " % | "
         << Cell("dagger_round", "", "theta", r, "overrides_per_1000_steps", 1.0) << " | "
         << Cell("theta", "", "", r, "train_loss", 1.0, "%.3f") << " |\n";
    }
    md << "\ntheta* drives the train tasks (held-out seeds) with closed-loop accuracy "
       << Cell("theta_train", "(all)", "theta*", 0, "accuracy", 100.0) << " % (target: 60 %); train loss "
       << Cell("theta", "", "", config_.dagger_rounds(), "train_loss", 1.0, "%.3f") << ". World model: "
       << Cell("world_model", "", "", 0, "frames", 1.0, "%.0f") << " frames, reconstruction "
       << Cell("world_model", "", "", 0, "reconstruction_loss", 1.0) << ", MDN NLL "
       << Cell("world_model", "", "", 0, "mdn_nll", 1.0, "%.3f") << ".\n\n";

    md << "## The paper's other claims\n\n"
       << "- P over all training samples: weights.csv (P of every training sample after every trial, "
       << config_.weight_dump_seeds() << " seed(s)), drawn along the trajectories in p_on_track_*.png and across "
          "trials in p_across_trials_*.png; the P mass per train task is in results.csv (metric mass:<task>) and "
          "p_mass_per_task.png.\n"
       << LabelNoiseText()
       << SelfAdaptationText();

    md << "## Plots\n\nPlots: " << plots << ".\n\n";
    if (fs::exists(out_.Path("plots.log"))) {
      std::vector<std::string> pngs;
      for (const auto& e : fs::directory_iterator(options_.out_dir)) {
        if (e.path().extension() == ".png") pngs.push_back(e.path().filename().string());
      }
      std::sort(pngs.begin(), pngs.end());
      for (const std::string& p : pngs) md << "![" << p << "](" << p << ")\n";
    }
    md << "\n## Timings\n\n| phase | seconds |\n|---|---|\n";
    for (const auto& [phase, seconds] : phase_seconds_) md << "| " << phase << " | " << absl::StrFormat("%.0f", seconds) << " |\n";
    md << "| total | " << absl::StrFormat("%.0f", Seconds(start_)) << " |\n";
    std::ofstream out(out_.Path("results.md"));
    out << md.str();
    out.flush();
    if (!out) return absl::UnavailableError(absl::StrCat("cannot write ", out_.Path("results.md")));
    return absl::OkStatus();
  }

  const ExperimentConfig& config_;
  const ExperimentConfig& plan_;
  Simulator& sim_;
  const ExperimentOptions& options_;
  std::ostream& progress_;
  std::ostream& log_;
  absl::Time start_;
  Outputs out_;
  std::unique_ptr<v1::TrainingService::Stub> training_;
  std::unique_ptr<v1::ModelService::Stub> models_;
  // Prefixes every server task name: the config's name and the run id.
  const std::string run_;
  std::vector<std::string> train_tasks_, test_tasks_;  // the run's (results.md)
  std::vector<std::string> plan_test_tasks_;           // this invocation's
  std::unique_ptr<v1::DemonstrationService::Stub> demos_;
  // --resume: seeds whose setup finished before, and the units (seed, task,
  // arm) that finished (skipped) or run again (their lines dropped).
  struct ResumedSetup {
    int64_t theta_version = 0;
    std::set<std::string> corrupted;
  };
  std::map<uint64_t, ResumedSetup> resumed_setups_;
  std::set<std::tuple<uint64_t, std::string, std::string>> finished_, rerun_;
  std::map<int64_t, v1::WorldModel> world_models_;
  // Arms that failed (seed, task, arm: status), for results.md.
  std::vector<std::string> failures_;
  // The current seed's expert episodes recorded with corrupted labels.
  std::set<std::string> corrupted_episodes_;
  std::map<std::string, double> phase_seconds_;
};

}  // namespace

std::string DefaultPlotScript() {
  if (const char* env = std::getenv("METAADAPT_EXPERIMENT_PLOTS"); env != nullptr && *env != '\0') return env;
  if (fs::exists(METAADAPT_EXPERIMENT_PLOTS_INSTALL_PATH)) return METAADAPT_EXPERIMENT_PLOTS_INSTALL_PATH;
  return METAADAPT_EXPERIMENT_PLOTS_SOURCE_PATH;
}

absl::StatusOr<ExperimentConfig> ParseExperimentConfig(const std::string& text) {
  ExperimentConfig config;
  struct Collector : google::protobuf::io::ErrorCollector {
    std::string errors;
    void AddError(int line, int column, const std::string& message) override {
      absl::StrAppend(&errors, errors.empty() ? "" : "; ", "line ", line + 1, ":", column + 1, ": ", message);
    }
  } collector;
  google::protobuf::TextFormat::Parser parser;
  parser.RecordErrorsTo(&collector);
  if (!parser.ParseFromString(text, &config)) {
    return absl::InvalidArgumentError(absl::StrCat("experiment config does not parse: ", collector.errors));
  }
  if (config.seeds().empty()) config.add_seeds(1);
  if (config.simulator().empty()) config.set_simulator("car-racing");
  return config;
}

absl::StatusOr<ExperimentConfig> LoadExperimentConfig(const std::string& path) {
  std::ifstream in(path);
  if (!in) return absl::NotFoundError(absl::StrCat("--config: cannot read '", path, "'"));
  std::stringstream text;
  text << in.rdbuf();
  absl::StatusOr<ExperimentConfig> config = ParseExperimentConfig(text.str());
  if (!config.ok()) return Annotate(config.status(), path);
  return config;
}

absl::Status ValidateExperimentConfig(const ExperimentConfig& config, const Simulator& simulator) {
  auto bad = [](const std::string& field, const std::string& why) {
    return absl::InvalidArgumentError(absl::StrCat(field, ": ", why));
  };
  if (!ValidName(config.name(), true)) return bad("name", "must be non-empty, of [A-Za-z0-9-]");
  if (config.simulator() != simulator.name()) {
    return bad("simulator", absl::StrCat("'", config.simulator(), "', but the runner was given '",
                                         simulator.name(), "'"));
  }
  auto check_tasks = [&](const google::protobuf::RepeatedPtrField<std::string>& names, v1::Split split,
                         const char* field) -> absl::Status {
    for (int i = 0; i < names.size(); ++i) {
      const auto it = std::find_if(simulator.tasks().begin(), simulator.tasks().end(),
                                   [&](const SimulatorTask& t) { return t.name == names[i]; });
      if (it == simulator.tasks().end()) return bad(absl::StrCat(field, "[", i, "]"), absl::StrCat("no task '", names[i], "'"));
      if (it->split != split) {
        return bad(absl::StrCat(field, "[", i, "]"),
                   absl::StrCat("'", names[i], "' is a ", v1::Split_Name(it->split), " task"));
      }
    }
    return absl::OkStatus();
  };
  RETURN_IF_ERROR(check_tasks(config.train_tasks(), v1::SPLIT_TRAIN, "train_tasks"));
  RETURN_IF_ERROR(check_tasks(config.test_tasks(), v1::SPLIT_TEST, "test_tasks"));
  std::set<uint64_t> seeds;
  for (int i = 0; i < config.seeds_size(); ++i) {
    if (config.seeds(i) == 0 || config.seeds(i) > 100000) return bad(absl::StrCat("seeds[", i, "]"), "must be in [1, 100000]");
    if (!seeds.insert(config.seeds(i)).second) return bad(absl::StrCat("seeds[", i, "]"), "repeated");
  }
  if (config.max_steps() < 0) return bad("max_steps", "negative");
  if (config.expert_episodes_per_task() < 1 || config.expert_episodes_per_task() > 10000) {
    return bad("expert_episodes_per_task", "must be in [1, 10000]");
  }
  if (config.dagger_rounds() < 0 || config.dagger_rounds() > 9999) return bad("dagger_rounds", "must be in [0, 9999]");
  if (config.trials() < 1 || config.trials() > 9999) return bad("trials", "must be in [1, 9999]");
  if (config.adapt_iterations() < 1) return bad("adapt_iterations", "must be >= 1 (tau^, the same for every arm)");
  if (config.evaluation_episodes() < 1 || config.evaluation_episodes() > 9999) {
    return bad("evaluation_episodes", "must be in [1, 9999]");
  }
  for (int i = 0; i < config.evaluate_after_size(); ++i) {
    if (config.evaluate_after(i) < 1 || config.evaluate_after(i) > config.trials()) {
      return bad(absl::StrCat("evaluate_after[", i, "]"), absl::StrCat("must be in [1, trials = ", config.trials(), "]"));
    }
    if (i > 0 && config.evaluate_after(i) <= config.evaluate_after(i - 1)) {
      return bad(absl::StrCat("evaluate_after[", i, "]"), "must be increasing");
    }
  }
  if (config.evaluate_after().empty()) return bad("evaluate_after", "empty: nothing would be evaluated");
  if (config.arms().empty()) return bad("arms", "empty");
  std::set<std::string> arm_names;
  for (int i = 0; i < config.arms_size(); ++i) {
    const ExperimentArm& arm = config.arms(i);
    const std::string field = absl::StrCat("arms[", i, "]");
    if (!ValidName(arm.name(), false)) return bad(field + ".name", "must be non-empty, of [a-z0-9-]");
    if (arm.name() == "theta" || arm.name() == "expert") return bad(field + ".name", "reserved");
    if (!arm_names.insert(arm.name()).second) return bad(field + ".name", absl::StrCat("'", arm.name(), "' repeated"));
    if (arm.method() == v1::ADAPT_METHOD_UNSPECIFIED) return bad(field + ".method", "unset");
    if (arm.parameters().iterations() != 0) {
      return bad(field + ".parameters.iterations",
                 "must be 0, the config's adapt_iterations sets tau^ for every arm");
    }
  }
  if (config.weight_dump_seeds() < 0) return bad("weight_dump_seeds", "negative");
  if (config.self_adaptation() &&
      std::none_of(config.arms().begin(), config.arms().end(),
                   [](const ExperimentArm& a) { return a.method() == v1::ADAPT_METHOD_WEIGHTED; })) {
    return bad("self_adaptation", "needs a WEIGHTED arm (the first is used)");
  }
  if (config.test_frame_episodes() < 0 || config.test_frame_episodes() > 1000) {
    return bad("test_frame_episodes", "must be in [0, 1000]");
  }
  if (!(config.label_noise_fraction() >= 0.0f && config.label_noise_fraction() <= 1.0f)) {
    return bad("label_noise_fraction", "must be in [0, 1]");
  }
  return absl::OkStatus();
}

absl::Status RestrictExperiment(const std::string& seeds, const std::string& test_tasks,
                                ExperimentConfig* config) {
  if (!seeds.empty()) {
    std::vector<uint64_t> kept;
    for (absl::string_view part : absl::StrSplit(seeds, ',', absl::SkipEmpty())) {
      uint64_t seed = 0;
      if (!absl::SimpleAtoi(part, &seed) ||
          std::find(config->seeds().begin(), config->seeds().end(), seed) == config->seeds().end()) {
        return absl::InvalidArgumentError(
            absl::StrCat("--only_seeds: '", part, "' is not one of the config's seeds (",
                         absl::StrJoin(config->seeds(), ","), ")"));
      }
      kept.push_back(seed);
    }
    config->clear_seeds();
    for (uint64_t seed : kept) config->add_seeds(seed);
  }
  if (!test_tasks.empty()) {
    std::vector<std::string> kept;
    for (absl::string_view part : absl::StrSplit(test_tasks, ',', absl::SkipEmpty())) {
      if (!config->test_tasks().empty() &&
          std::find(config->test_tasks().begin(), config->test_tasks().end(), part) == config->test_tasks().end()) {
        return absl::InvalidArgumentError(
            absl::StrCat("--only_test_tasks: '", part, "' is not one of the config's test tasks (",
                         absl::StrJoin(config->test_tasks(), ","), ")"));
      }
      kept.emplace_back(part);
    }
    config->clear_test_tasks();
    for (const std::string& t : kept) config->add_test_tasks(t);
  }
  return absl::OkStatus();
}

absl::StatusOr<ExperimentConfig> MergeForResume(const ExperimentConfig& previous, const ExperimentConfig& requested) {
  // Everything but the three lists must be the same run.
  ExperimentConfig a = previous, b = requested;
  for (ExperimentConfig* c : {&a, &b}) {
    c->clear_seeds();
    c->clear_test_tasks();
    c->clear_arms();
    c->clear_description();
  }
  if (!google::protobuf::util::MessageDifferencer::Equals(a, b)) {
    google::protobuf::util::MessageDifferencer differ;
    std::string report;
    differ.ReportDifferencesToString(&report);
    differ.Compare(a, b);
    return absl::InvalidArgumentError(absl::StrCat(
        "--resume: the config differs from the run being resumed beyond its seeds, test tasks and arms "
        "(only those may grow): ",
        report));
  }
  ExperimentConfig merged = previous;
  merged.set_description(requested.description());
  for (const uint64_t seed : requested.seeds()) {
    if (std::find(merged.seeds().begin(), merged.seeds().end(), seed) == merged.seeds().end()) merged.add_seeds(seed);
  }
  if (!previous.test_tasks().empty()) {  // empty: every test task already
    if (requested.test_tasks().empty()) {
      merged.clear_test_tasks();
    } else {
      for (const std::string& task : requested.test_tasks()) {
        if (std::find(merged.test_tasks().begin(), merged.test_tasks().end(), task) == merged.test_tasks().end()) {
          merged.add_test_tasks(task);
        }
      }
    }
  }
  for (const ExperimentArm& arm : requested.arms()) {
    const auto same = std::find_if(merged.arms().begin(), merged.arms().end(),
                                   [&](const ExperimentArm& m) { return m.name() == arm.name(); });
    if (same == merged.arms().end()) {
      *merged.add_arms() = arm;
    } else if (!google::protobuf::util::MessageDifferencer::Equals(*same, arm)) {
      return absl::InvalidArgumentError(absl::StrCat("--resume: arm '", arm.name(),
                                                     "' is defined otherwise in the run being resumed; give the "
                                                     "new definition another name"));
    }
  }
  return merged;
}

absl::Status RunExperiment(const ExperimentConfig& config, Simulator& simulator, const ExperimentOptions& options_in,
                           std::ostream& progress, std::ostream& log) {
  RETURN_IF_ERROR(ValidateExperimentConfig(config, simulator));
  ExperimentOptions options = options_in;
  if (options.server.empty()) return absl::InvalidArgumentError("--server is required");
  if (options.out_dir.empty()) return absl::InvalidArgumentError("--results is required");
  if (!options.run_id.empty() && !ValidName(options.run_id, true)) {
    return absl::InvalidArgumentError(
        absl::StrCat("--run_id: '", options.run_id, "' must be of [A-Za-z0-9-]"));
  }
  if (!options.resume) {
    Runner runner(config, config, simulator, options, progress, log);
    return runner.Run();
  }
  // The run being resumed: its config as run, and its run id.
  const std::string path = (fs::path(options.out_dir) / "config.textproto").string();
  std::ifstream in(path);
  if (!in) {
    return absl::FailedPreconditionError(
        absl::StrCat("--resume: no run in ", options.out_dir, " (", path, " cannot be read)"));
  }
  std::stringstream text;
  text << in.rdbuf();
  const std::string first_line = text.str().substr(0, text.str().find('\n'));
  if (absl::StartsWith(first_line, kRunIdPrefix)) {
    const std::string stored = first_line.substr(std::string(kRunIdPrefix).size());
    if (!options.run_id.empty() && options.run_id != stored) {
      return absl::InvalidArgumentError(absl::StrCat("--run_id: the run in ", options.out_dir, " is run id '", stored,
                                                     "', not '", options.run_id, "' (leave --run_id out to resume it)"));
    }
    options.run_id = stored;
  }
  ASSIGN_OR_RETURN(const ExperimentConfig previous, ParseExperimentConfig(text.str()));
  ASSIGN_OR_RETURN(const ExperimentConfig merged, MergeForResume(previous, config));
  RETURN_IF_ERROR(ValidateExperimentConfig(merged, simulator));
  Runner runner(merged, config, simulator, options, progress, log);
  return runner.Run();
}

}  // namespace metaadapt::sim
