#include "client/lib/dataset_folder.h"

#include <algorithm>
#include <cerrno>
#include <chrono>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <map>
#include <memory>
#include <string>
#include <system_error>
#include <vector>

#include <grpcpp/grpcpp.h>
#include <nlohmann/json.hpp>

#include "absl/strings/ascii.h"
#include "absl/strings/match.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_join.h"
#include "absl/strings/str_split.h"
#include "absl/strings/string_view.h"
#include "client/lib/recorder.h"
#include "common/grpc_status.h"
#include "common/status.h"
#include "metaadapt/v1/demonstration.grpc.pb.h"

namespace metaadapt::client {
namespace {

namespace fs = std::filesystem;
using Json = nlohmann::json;

constexpr char kStepsHeader[] = "index,timestamp_ns,expert_action,agent_action,expert_in_control";

std::chrono::system_clock::time_point In(std::chrono::seconds seconds) {
  return std::chrono::system_clock::now() + seconds;
}

// ---- Names of enums in the folder (lower case, stable across versions of
// the proto's numbering).

std::string SplitName(v1::Split split) { return split == v1::SPLIT_TEST ? "test" : "train"; }
std::string SourceName(v1::Source source) {
  switch (source) {
    case v1::SOURCE_AGENT: return "agent";
    case v1::SOURCE_HUMAN: return "human";
    default: return "expert";
  }
}
std::string OverrideKindName(v1::OverrideEvent::Kind kind) {
  return kind == v1::OverrideEvent::KIND_END ? "end" : "start";
}
const char* Extension(v1::ImageEncoding encoding) {
  switch (encoding) {
    case v1::IMAGE_ENCODING_JPEG: return "jpg";
    case v1::IMAGE_ENCODING_RAW_RGB8: return "rgb";
    default: return "png";
  }
}

// ---- Files.

absl::Status WriteFile(const fs::path& path, absl::string_view bytes) {
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  out.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
  out.close();
  if (!out) return absl::InternalError(absl::StrCat(path.string(), ": cannot write: ", std::strerror(errno)));
  return absl::OkStatus();
}

absl::StatusOr<std::string> ReadFile(const fs::path& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return absl::InvalidArgumentError(absl::StrCat(path.string(), ": cannot read: ", std::strerror(errno)));
  std::string bytes((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  if (in.bad()) return absl::InvalidArgumentError(absl::StrCat(path.string(), ": read error"));
  return bytes;
}

std::string Dump(const Json& json) { return json.dump(2) + "\n"; }

Json Labels(const google::protobuf::Map<std::string, std::string>& labels) {
  Json out = Json::object();
  for (const auto& [k, v] : labels) out[k] = v;
  return out;
}

// ---- Export.

struct ExportedEpisode {
  std::string folder;
  v1::Episode episode;
  int64_t overrides = 0;
};

absl::StatusOr<ExportedEpisode> ExportEpisode(v1::DemonstrationService::Stub& demos, const v1::Episode& listed,
                                              const fs::path& dir, const std::string& folder,
                                              DatasetSummary& summary) {
  v1::GetEpisodeResponse got;
  {
    grpc::ClientContext context;
    context.set_deadline(In(std::chrono::seconds(60)));
    v1::GetEpisodeRequest request;
    request.set_episode_id(listed.episode_id());
    request.set_include_overrides(true);
    RETURN_IF_ERROR(FromGrpcStatus(demos.GetEpisode(&context, request, &got)));
  }
  const v1::Episode& e = got.episode();
  const fs::path episode_dir = dir / folder;
  std::error_code ec;
  fs::create_directories(episode_dir / "frames", ec);
  if (ec) return absl::InternalError(absl::StrCat(episode_dir.string(), ": ", ec.message()));

  Json json;
  json["episode_id"] = e.episode_id();
  json["task"] = e.task();
  json["trial"] = e.trial();
  json["source"] = SourceName(e.source());
  json["policy_version"] = e.policy_version();
  json["labels"] = Labels(e.labels());
  json["ended"] = e.ended();
  json["step_count"] = e.step_count();
  Json observation;
  if (e.observation_kind() == "image") {
    observation = {{"kind", "image"}, {"width", e.width()}, {"height", e.height()}, {"channels", e.channels()}};
  } else if (e.observation_kind() == "features") {
    observation = {{"kind", "features"}, {"dim", e.feature_dim()}};
  } else {
    observation = {{"kind", "none"}};
  }
  json["observation"] = observation;
  Json overrides = Json::array();
  for (const v1::OverrideEvent& o : got.overrides()) {
    overrides.push_back({{"step_index", o.step_index()}, {"kind", OverrideKindName(o.kind())}, {"reason", o.reason()}});
  }
  json["overrides"] = overrides;

  // steps.csv, and the frames as the server stored them.
  std::string csv = kStepsHeader;
  const bool features = e.observation_kind() == "features";
  if (features) {
    for (int i = 0; i < e.feature_dim(); ++i) absl::StrAppend(&csv, ",feature_", i);
  } else {
    csv += ",observation";
  }
  csv += "\n";
  int64_t read = 0;
  // A long episode may outlast the server's --max_read_seconds (or this
  // call's own deadline): DEADLINE_EXCEEDED after some progress reads on
  // from the next step.
  while (read < e.step_count()) {
    const int64_t before = read;
    grpc::ClientContext context;
    context.set_deadline(In(std::chrono::seconds(1800)));
    v1::ReadStepsRequest request;
    request.set_episode_id(e.episode_id());
    request.set_start_index(read);
    request.set_limit(e.step_count() - read);
    std::unique_ptr<grpc::ClientReader<v1::Step>> reader = demos.ReadSteps(&context, request);
    v1::Step step;
    while (reader->Read(&step)) {
      if (step.index() != read) {
        context.TryCancel();
        (void)reader->Finish();
        return absl::InternalError(
            absl::StrCat("episode ", e.episode_id(), ": step ", step.index(), " read where ", read, " was due"));
      }
      absl::StrAppend(&csv, step.index(), ",", step.timestamp_ns(), ",",
                      step.has_expert_action() ? absl::StrCat(step.expert_action()) : "", ",",
                      step.has_agent_action() ? absl::StrCat(step.agent_action()) : "", ",",
                      step.expert_in_control() ? 1 : 0);
      if (step.observation().has_features()) {
        for (float v : step.observation().features().values()) absl::StrAppend(&csv, ",", absl::StrFormat("%.9g", v));
      } else {
        const v1::EncodedImage& image = step.observation().image();
        const std::string name = absl::StrFormat("frames/%06d.%s", step.index(), Extension(image.encoding()));
        RETURN_IF_ERROR(WriteFile(episode_dir / name, image.data()));
        summary.frame_bytes += static_cast<int64_t>(image.data().size());
        absl::StrAppend(&csv, ",", name);
      }
      csv += "\n";
      ++read;
    }
    const grpc::Status status = reader->Finish();
    if (status.error_code() == grpc::StatusCode::DEADLINE_EXCEEDED && read > before) continue;
    RETURN_IF_ERROR(FromGrpcStatus(status));
    if (read == before) break;  // no more steps than these
  }
  if (read != e.step_count()) {
    return absl::InternalError(
        absl::StrCat("episode ", e.episode_id(), ": read ", read, " steps of the ", e.step_count(), " committed"));
  }
  RETURN_IF_ERROR(WriteFile(episode_dir / "steps.csv", csv));
  RETURN_IF_ERROR(WriteFile(episode_dir / "episode.json", Dump(json)));
  if (features || read == 0) fs::remove(episode_dir / "frames", ec);
  summary.episodes += 1;
  summary.steps += read;
  summary.overrides += got.overrides_size();
  return ExportedEpisode{folder, e, got.overrides_size()};
}

// ---- Import: the folder, parsed and checked.

struct FolderStep {
  int64_t index = 0;
  int64_t timestamp_ns = 0;
  int expert_action = -1;  // -1: unset
  int agent_action = -1;
  bool expert_in_control = false;
  std::string frame;           // relative path (images)
  std::vector<float> values;   // features
};

struct FolderOverride {
  int64_t step_index = 0;
  v1::OverrideEvent::Kind kind = v1::OverrideEvent::KIND_START;
  std::string reason;
};

struct FolderEpisode {
  std::string folder;
  v1::EpisodeStart start;
  bool ended = false;
  std::string observation_kind;
  int width = 0;
  int height = 0;
  int feature_dim = 0;
  std::vector<FolderStep> steps;
  std::vector<FolderOverride> overrides;
};

struct Folder {
  v1::Task task;
  std::vector<FolderEpisode> episodes;
};

// Typed members of a JSON object; errors name "<file>: <key>".
class JsonFields {
 public:
  JsonFields(const Json& object, std::string where) : object_(object), where_(std::move(where)) {}

  absl::StatusOr<const Json*> Get(const char* key, Json::value_t type) const {
    if (!object_.is_object()) return absl::InvalidArgumentError(absl::StrCat(where_, ": not a JSON object"));
    auto it = object_.find(key);
    if (it == object_.end()) return absl::InvalidArgumentError(absl::StrCat(where_, ": '", key, "' is missing"));
    const bool ok = type == Json::value_t::number_integer ? it->is_number_integer()
                    : type == Json::value_t::string       ? it->is_string()
                    : type == Json::value_t::boolean      ? it->is_boolean()
                    : type == Json::value_t::array        ? it->is_array()
                                                          : it->is_object();
    if (!ok) return absl::InvalidArgumentError(absl::StrCat(where_, ": '", key, "' is a ", it->type_name()));
    return &*it;
  }
  absl::StatusOr<std::string> String(const char* key) const {
    ASSIGN_OR_RETURN(const Json* v, Get(key, Json::value_t::string));
    return v->get<std::string>();
  }
  absl::StatusOr<int64_t> Int(const char* key, int64_t lo, int64_t hi) const {
    ASSIGN_OR_RETURN(const Json* v, Get(key, Json::value_t::number_integer));
    const int64_t n = v->get<int64_t>();
    if (n < lo || n > hi) {
      return absl::InvalidArgumentError(absl::StrCat(where_, ": '", key, "' is ", n, ", outside [", lo, ", ", hi, "]"));
    }
    return n;
  }
  absl::StatusOr<bool> Bool(const char* key) const {
    ASSIGN_OR_RETURN(const Json* v, Get(key, Json::value_t::boolean));
    return v->get<bool>();
  }
  absl::Status Labels(const char* key, google::protobuf::Map<std::string, std::string>* out) const {
    ASSIGN_OR_RETURN(const Json* v, Get(key, Json::value_t::object));
    for (const auto& [k, value] : v->items()) {
      if (!value.is_string()) {
        return absl::InvalidArgumentError(absl::StrCat(where_, ": '", key, "'.'", k, "' is not a string"));
      }
      (*out)[k] = value.get<std::string>();
    }
    return absl::OkStatus();
  }
  const std::string& where() const { return where_; }

 private:
  const Json& object_;
  std::string where_;
};

absl::StatusOr<Json> ParseJsonFile(const fs::path& path) {
  ASSIGN_OR_RETURN(const std::string text, ReadFile(path));
  try {
    return Json::parse(text);
  } catch (const Json::parse_error& e) {
    return absl::InvalidArgumentError(absl::StrCat(path.string(), ": not JSON: ", e.what()));
  }
}

// A plain name: one path component, no "." or ".." and no separator, so
// that nothing in a folder can point outside it.
bool PlainName(absl::string_view name) {
  return !name.empty() && name != "." && name != ".." && name.find('/') == absl::string_view::npos &&
         name.find('\\') == absl::string_view::npos;
}

// An episode id as the server takes it (EpisodeStart.episode_id).
bool ValidEpisodeId(absl::string_view id) {
  if (id.empty() || id.size() > 128) return false;
  for (char c : id) {
    if (!absl::ascii_isalnum(static_cast<unsigned char>(c)) && c != '.' && c != '_' && c != ':' && c != '-') {
      return false;
    }
  }
  return true;
}

absl::StatusOr<int> ParseAction(absl::string_view cell, int action_count, const std::string& where,
                                const char* column) {
  if (cell.empty()) return -1;
  int a = 0;
  if (!absl::SimpleAtoi(cell, &a) || a < 0 || a >= action_count) {
    return absl::InvalidArgumentError(
        absl::StrCat(where, ": ", column, " '", cell, "' is not an action in [0, ", action_count, ") or empty"));
  }
  return a;
}

absl::Status ParseSteps(const fs::path& dir, int action_count, FolderEpisode& episode, int64_t step_count) {
  const fs::path path = dir / "steps.csv";
  ASSIGN_OR_RETURN(const std::string text, ReadFile(path));
  std::vector<absl::string_view> lines = absl::StrSplit(text, '\n');
  if (!lines.empty() && lines.back().empty()) lines.pop_back();
  std::string header = kStepsHeader;
  const bool features = episode.observation_kind == "features";
  if (features) {
    for (int i = 0; i < episode.feature_dim; ++i) absl::StrAppend(&header, ",feature_", i);
  } else {
    header += ",observation";
  }
  if (lines.empty() || lines[0] != header) {
    return absl::InvalidArgumentError(absl::StrCat(path.string(), ":1: the header is not '", header, "'"));
  }
  if (static_cast<int64_t>(lines.size()) - 1 != step_count) {
    return absl::InvalidArgumentError(absl::StrCat(path.string(), ": ", lines.size() - 1,
                                                   " step rows, and episode.json's step_count is ", step_count));
  }
  const size_t columns = features ? 5 + episode.feature_dim : 6;
  episode.steps.reserve(lines.size() - 1);
  for (size_t l = 1; l < lines.size(); ++l) {
    const std::string where = absl::StrCat(path.string(), ":", l + 1);
    std::vector<absl::string_view> cells = absl::StrSplit(lines[l], ',');
    if (cells.size() != columns) {
      return absl::InvalidArgumentError(absl::StrCat(where, ": ", cells.size(), " cells, ", columns, " expected"));
    }
    FolderStep step;
    if (!absl::SimpleAtoi(cells[0], &step.index) || step.index != static_cast<int64_t>(l - 1)) {
      return absl::InvalidArgumentError(absl::StrCat(where, ": index '", cells[0], "', ", l - 1, " expected"));
    }
    if (!absl::SimpleAtoi(cells[1], &step.timestamp_ns)) {
      return absl::InvalidArgumentError(absl::StrCat(where, ": timestamp_ns '", cells[1], "' is not an integer"));
    }
    ASSIGN_OR_RETURN(step.expert_action, ParseAction(cells[2], action_count, where, "expert_action"));
    ASSIGN_OR_RETURN(step.agent_action, ParseAction(cells[3], action_count, where, "agent_action"));
    if (cells[4] != "0" && cells[4] != "1") {
      return absl::InvalidArgumentError(absl::StrCat(where, ": expert_in_control '", cells[4], "' is not 0 or 1"));
    }
    step.expert_in_control = cells[4] == "1";
    if (features) {
      step.values.resize(episode.feature_dim);
      for (int i = 0; i < episode.feature_dim; ++i) {
        float v = 0;
        if (!absl::SimpleAtof(cells[5 + i], &v) || !std::isfinite(v)) {
          return absl::InvalidArgumentError(
              absl::StrCat(where, ": feature_", i, " '", cells[5 + i], "' is not a finite number"));
        }
        step.values[i] = v;
      }
    } else {
      const absl::string_view frame = cells[5];
      std::vector<absl::string_view> parts = absl::StrSplit(frame, '/');
      if (parts.size() != 2 || parts[0] != "frames" || !PlainName(parts[1])) {
        return absl::InvalidArgumentError(
            absl::StrCat(where, ": observation '", frame, "' is not frames/<file> inside the episode folder"));
      }
      const absl::string_view ext = parts[1].substr(std::min(parts[1].size(), parts[1].rfind('.') + 1));
      if (ext != "png" && ext != "jpg" && ext != "jpeg" && ext != "rgb") {
        return absl::InvalidArgumentError(
            absl::StrCat(where, ": observation '", frame, "' is not .png, .jpg or .rgb"));
      }
      std::error_code ec;
      if (!fs::is_regular_file(dir / std::string(frame), ec)) {
        return absl::InvalidArgumentError(absl::StrCat(where, ": observation '", frame, "' does not exist"));
      }
      step.frame = std::string(frame);
    }
    episode.steps.push_back(std::move(step));
  }
  return absl::OkStatus();
}

absl::StatusOr<FolderEpisode> ParseEpisode(const fs::path& dir, const std::string& folder, const v1::Task& task) {
  const fs::path path = dir / folder / "episode.json";
  ASSIGN_OR_RETURN(const Json json, ParseJsonFile(path));
  const JsonFields f(json, path.string());
  FolderEpisode episode;
  episode.folder = folder;
  v1::EpisodeStart& start = episode.start;
  ASSIGN_OR_RETURN(*start.mutable_episode_id(), f.String("episode_id"));
  start.set_task(task.name());
  ASSIGN_OR_RETURN(const int64_t trial, f.Int("trial", 0, INT32_MAX));
  start.set_trial(static_cast<int32_t>(trial));
  ASSIGN_OR_RETURN(const std::string source, f.String("source"));
  if (source == "expert") {
    start.set_source(v1::SOURCE_EXPERT);
  } else if (source == "agent") {
    start.set_source(v1::SOURCE_AGENT);
  } else if (source == "human") {
    start.set_source(v1::SOURCE_HUMAN);
  } else {
    return absl::InvalidArgumentError(absl::StrCat(path.string(), ": source '", source, "' is not expert, agent or human"));
  }
  ASSIGN_OR_RETURN(const int64_t policy_version, f.Int("policy_version", 0, INT64_MAX));
  start.set_policy_version(policy_version);
  RETURN_IF_ERROR(f.Labels("labels", start.mutable_labels()));
  ASSIGN_OR_RETURN(episode.ended, f.Bool("ended"));
  ASSIGN_OR_RETURN(const int64_t step_count, f.Int("step_count", 0, INT64_MAX));

  ASSIGN_OR_RETURN(const Json* observation, f.Get("observation", Json::value_t::object));
  const JsonFields o(*observation, path.string() + ": observation");
  ASSIGN_OR_RETURN(episode.observation_kind, o.String("kind"));
  if (episode.observation_kind == "image") {
    ASSIGN_OR_RETURN(const int64_t w, o.Int("width", 1, 1 << 16));
    ASSIGN_OR_RETURN(const int64_t h, o.Int("height", 1, 1 << 16));
    episode.width = static_cast<int>(w);
    episode.height = static_cast<int>(h);
  } else if (episode.observation_kind == "features") {
    ASSIGN_OR_RETURN(const int64_t dim, o.Int("dim", 1, 1 << 20));
    episode.feature_dim = static_cast<int>(dim);
  } else if (episode.observation_kind != "none" || step_count != 0) {
    return absl::InvalidArgumentError(absl::StrCat(path.string(), ": observation.kind '", episode.observation_kind,
                                                   "' is not image or features (none only with no steps)"));
  }

  ASSIGN_OR_RETURN(const Json* overrides, f.Get("overrides", Json::value_t::array));
  for (size_t i = 0; i < overrides->size(); ++i) {
    const JsonFields e((*overrides)[i], absl::StrCat(path.string(), ": overrides[", i, "]"));
    FolderOverride event;
    ASSIGN_OR_RETURN(event.step_index, e.Int("step_index", 0, step_count));
    ASSIGN_OR_RETURN(const std::string kind, e.String("kind"));
    if (kind != "start" && kind != "end") {
      return absl::InvalidArgumentError(absl::StrCat(e.where(), ": kind '", kind, "' is not start or end"));
    }
    event.kind = kind == "end" ? v1::OverrideEvent::KIND_END : v1::OverrideEvent::KIND_START;
    ASSIGN_OR_RETURN(event.reason, e.String("reason"));
    episode.overrides.push_back(std::move(event));
  }
  RETURN_IF_ERROR(ParseSteps(dir / folder, task.action_count(), episode, step_count));
  return episode;
}

absl::StatusOr<Folder> ParseFolder(const ImportOptions& options) {
  const fs::path dir(options.in_dir);
  const fs::path path = dir / "manifest.json";
  std::error_code ec;
  if (!fs::exists(path, ec)) {
    return absl::InvalidArgumentError(absl::StrCat(
        "--in: ", path.string(), " does not exist (not an export, or an export that did not finish)"));
  }
  ASSIGN_OR_RETURN(const Json json, ParseJsonFile(path));
  const JsonFields f(json, path.string());
  ASSIGN_OR_RETURN(const std::string format, f.String("format"));
  if (format != kDatasetFormat) {
    return absl::InvalidArgumentError(absl::StrCat(path.string(), ": format '", format, "', not ", kDatasetFormat));
  }
  ASSIGN_OR_RETURN(const int64_t version, f.Int("format_version", 1, INT32_MAX));
  if (version != kDatasetFormatVersion) {
    return absl::InvalidArgumentError(absl::StrCat(path.string(), ": format_version ", version,
                                                   "; this client reads version ", kDatasetFormatVersion));
  }
  Folder folder;
  ASSIGN_OR_RETURN(const Json* task, f.Get("task", Json::value_t::object));
  const JsonFields t(*task, path.string() + ": task");
  ASSIGN_OR_RETURN(*folder.task.mutable_name(), t.String("name"));
  if (!options.as_task.empty()) folder.task.set_name(options.as_task);
  ASSIGN_OR_RETURN(const std::string split, t.String("split"));
  if (split != "train" && split != "test") {
    return absl::InvalidArgumentError(absl::StrCat(path.string(), ": task.split '", split, "' is not train or test"));
  }
  folder.task.set_split(split == "test" ? v1::SPLIT_TEST : v1::SPLIT_TRAIN);
  ASSIGN_OR_RETURN(const int64_t actions, t.Int("action_count", 2, 256));
  folder.task.set_action_count(static_cast<int32_t>(actions));
  RETURN_IF_ERROR(t.Labels("labels", folder.task.mutable_labels()));

  ASSIGN_OR_RETURN(const Json* episodes, f.Get("episodes", Json::value_t::array));
  for (size_t i = 0; i < episodes->size(); ++i) {
    const JsonFields e((*episodes)[i], absl::StrCat(path.string(), ": episodes[", i, "]"));
    ASSIGN_OR_RETURN(const std::string name, e.String("folder"));
    if (!PlainName(name)) {
      return absl::InvalidArgumentError(absl::StrCat(e.where(), ": folder '", name, "' is not a plain folder name"));
    }
    ASSIGN_OR_RETURN(const std::string id, e.String("episode_id"));
    ASSIGN_OR_RETURN(FolderEpisode episode, ParseEpisode(dir, name, folder.task));
    if (episode.start.episode_id() != id) {
      return absl::InvalidArgumentError(absl::StrCat(e.where(), ": episode_id '", id, "' but ", name,
                                                     "/episode.json has '", episode.start.episode_id(), "'"));
    }
    episode.start.set_episode_id(options.episode_prefix + id);
    if (!ValidEpisodeId(episode.start.episode_id())) {
      return absl::InvalidArgumentError(absl::StrCat(
          options.episode_prefix.empty() ? e.where() + ": episode_id" : std::string("--episode_prefix"), ": '",
          episode.start.episode_id(), "' is not an episode id (1 to 128 characters of [A-Za-z0-9._:-])"));
    }
    folder.episodes.push_back(std::move(episode));
  }
  return folder;
}

// The task exists with the folder's split and action count, or is created.
absl::Status EnsureTask(v1::DemonstrationService::Stub& demos, const v1::Task& task) {
  grpc::ClientContext context;
  context.set_deadline(In(std::chrono::seconds(60)));
  v1::CreateTaskRequest request;
  *request.mutable_task() = task;
  v1::Task created;
  const grpc::Status status = demos.CreateTask(&context, request, &created);
  if (status.error_code() != grpc::StatusCode::ALREADY_EXISTS) return FromGrpcStatus(status);
  grpc::ClientContext get_context;
  get_context.set_deadline(In(std::chrono::seconds(60)));
  v1::GetTaskRequest get;
  get.set_name(task.name());
  v1::Task existing;
  RETURN_IF_ERROR(FromGrpcStatus(demos.GetTask(&get_context, get, &existing)));
  if (existing.split() != task.split() || existing.action_count() != task.action_count()) {
    return absl::FailedPreconditionError(absl::StrCat(
        "task '", task.name(), "' exists with split ", SplitName(existing.split()), " and ", existing.action_count(),
        " actions; the folder's has split ", SplitName(task.split()), " and ", task.action_count(),
        " (--as_task imports under another name)"));
  }
  return absl::OkStatus();
}

// Whether the server holds the episode whole (ended, with every step and
// override): a rerun after an interrupted import skips it. An id stored
// with another task, trial, source, policy version or labels is
// ALREADY_EXISTS naming both, found before anything is written.
absl::StatusOr<bool> StoredWhole(v1::DemonstrationService::Stub& demos, const FolderEpisode& episode) {
  grpc::ClientContext context;
  context.set_deadline(In(std::chrono::seconds(60)));
  v1::GetEpisodeRequest request;
  request.set_episode_id(episode.start.episode_id());
  v1::GetEpisodeResponse got;
  const grpc::Status status = demos.GetEpisode(&context, request, &got);
  // A token bound to tasks is told PERMISSION_DENIED both for an id that is
  // not stored and for one of another task (it cannot tell them apart): not
  // stored by its tasks. If the id is another task's, the import's start is
  // refused with ALREADY_EXISTS.
  if (status.error_code() == grpc::StatusCode::NOT_FOUND ||
      status.error_code() == grpc::StatusCode::PERMISSION_DENIED) {
    return false;
  }
  RETURN_IF_ERROR(FromGrpcStatus(status));
  const v1::Episode& e = got.episode();
  const v1::EpisodeStart& s = episode.start;
  const std::map<std::string, std::string> stored_labels(e.labels().begin(), e.labels().end());
  const std::map<std::string, std::string> folder_labels(s.labels().begin(), s.labels().end());
  if (e.task() != s.task() || e.trial() != s.trial() || e.source() != s.source() ||
      e.policy_version() != s.policy_version() || stored_labels != folder_labels) {
    return absl::AlreadyExistsError(absl::StrCat(
        "episode '", s.episode_id(), "' is stored on task '", e.task(), "' (trial ", e.trial(), ", source ",
        SourceName(e.source()), ", policy version ", e.policy_version(), ") unlike ", episode.folder,
        "/episode.json (task '", s.task(), "', trial ", s.trial(), ", source ", SourceName(s.source()),
        ", policy version ", s.policy_version(), ", or other labels); --episode_prefix imports a second copy"));
  }
  return e.ended() && episode.ended && e.step_count() == static_cast<int64_t>(episode.steps.size()) &&
         e.override_count() == static_cast<int64_t>(episode.overrides.size());
}

absl::StatusOr<v1::Step> ToStep(const fs::path& dir, const FolderEpisode& episode, const FolderStep& s,
                                DatasetSummary& summary) {
  v1::Step step;
  step.set_episode_id(episode.start.episode_id());
  step.set_index(s.index);
  step.set_timestamp_ns(s.timestamp_ns);
  if (s.expert_action >= 0) step.set_expert_action(s.expert_action);
  if (s.agent_action >= 0) step.set_agent_action(s.agent_action);
  step.set_expert_in_control(s.expert_in_control);
  if (episode.observation_kind == "features") {
    step.mutable_observation()->mutable_features()->mutable_values()->Assign(s.values.begin(), s.values.end());
    return step;
  }
  v1::EncodedImage* image = step.mutable_observation()->mutable_image();
  ASSIGN_OR_RETURN(*image->mutable_data(), ReadFile(dir / episode.folder / s.frame));
  summary.frame_bytes += static_cast<int64_t>(image->data().size());
  if (absl::EndsWith(s.frame, ".rgb")) {
    image->set_encoding(v1::IMAGE_ENCODING_RAW_RGB8);
    image->set_width(episode.width);
    image->set_height(episode.height);
  } else if (absl::EndsWith(s.frame, ".png")) {
    image->set_encoding(v1::IMAGE_ENCODING_PNG);
  } else {
    image->set_encoding(v1::IMAGE_ENCODING_JPEG);
  }
  return step;
}

}  // namespace

absl::StatusOr<DatasetSummary> ExportTask(const ExportOptions& options) {
  if (options.task.empty()) return absl::InvalidArgumentError("--task: empty; name the task to export");
  if (options.out_dir.empty()) return absl::InvalidArgumentError("--out: empty; name the folder to write");
  const fs::path dir(options.out_dir);
  std::error_code ec;
  fs::create_directories(dir, ec);
  if (ec) return absl::InvalidArgumentError(absl::StrCat("--out: ", dir.string(), ": ", ec.message()));
  if (!fs::is_empty(dir, ec)) {
    return absl::InvalidArgumentError(
        absl::StrCat("--out: ", dir.string(), " is not empty; export into a new or empty folder"));
  }
  ASSIGN_OR_RETURN(std::shared_ptr<grpc::Channel> channel, ConnectToServer(options.target, options.channel));
  std::unique_ptr<v1::DemonstrationService::Stub> demos = v1::DemonstrationService::NewStub(channel);

  v1::Task task;
  {
    grpc::ClientContext context;
    context.set_deadline(In(std::chrono::seconds(60)));
    v1::GetTaskRequest request;
    request.set_name(options.task);
    RETURN_IF_ERROR(FromGrpcStatus(demos->GetTask(&context, request, &task)));
  }
  v1::ListEpisodesResponse listed;
  {
    grpc::ClientContext context;
    context.set_deadline(In(std::chrono::seconds(60)));
    v1::ListEpisodesRequest request;
    request.set_task(options.task);
    RETURN_IF_ERROR(FromGrpcStatus(demos->ListEpisodes(&context, request, &listed)));
  }
  std::vector<v1::Episode> episodes(listed.episodes().begin(), listed.episodes().end());
  std::sort(episodes.begin(), episodes.end(), [](const v1::Episode& a, const v1::Episode& b) {
    if (a.trial() != b.trial()) return a.trial() < b.trial();
    return a.episode_id() < b.episode_id();
  });

  DatasetSummary summary;
  Json manifest_episodes = Json::array();
  for (size_t i = 0; i < episodes.size(); ++i) {
    const std::string folder = absl::StrFormat("episode_%06d", i);
    ASSIGN_OR_RETURN(const ExportedEpisode exported, ExportEpisode(*demos, episodes[i], dir, folder, summary));
    const v1::Episode& e = exported.episode;
    manifest_episodes.push_back({{"folder", folder},
                                 {"episode_id", e.episode_id()},
                                 {"trial", e.trial()},
                                 {"steps", e.step_count()},
                                 {"overrides", exported.overrides},
                                 {"ended", e.ended()}});
    if (options.progress) {
      options.progress(absl::StrCat(folder, ": ", e.episode_id(), ", trial ", e.trial(), ", ", e.step_count(),
                                    " steps, ", exported.overrides, " overrides", e.ended() ? "" : ", not ended"));
    }
  }
  Json manifest;
  manifest["format"] = kDatasetFormat;
  manifest["format_version"] = kDatasetFormatVersion;
  manifest["task"] = {{"name", task.name()},
                      {"split", SplitName(task.split())},
                      {"action_count", task.action_count()},
                      {"labels", Labels(task.labels())}};
  manifest["episodes"] = manifest_episodes;
  manifest["steps"] = summary.steps;
  RETURN_IF_ERROR(WriteFile(dir / "manifest.json", Dump(manifest)));
  return summary;
}

absl::StatusOr<DatasetSummary> ImportFolder(const ImportOptions& options) {
  if (options.in_dir.empty()) return absl::InvalidArgumentError("--in: empty; name the exported folder");
  ASSIGN_OR_RETURN(const Folder folder, ParseFolder(options));
  ASSIGN_OR_RETURN(std::shared_ptr<grpc::Channel> channel, ConnectToServer(options.target, options.channel));
  std::unique_ptr<v1::DemonstrationService::Stub> demos = v1::DemonstrationService::NewStub(channel);
  std::vector<bool> whole(folder.episodes.size());
  for (size_t i = 0; i < folder.episodes.size(); ++i) {
    ASSIGN_OR_RETURN(const bool stored, StoredWhole(*demos, folder.episodes[i]));
    whole[i] = stored;
  }
  RETURN_IF_ERROR(EnsureTask(*demos, folder.task));

  RecorderOptions recorder_options;
  recorder_options.target = options.target;
  recorder_options.credentials = options.channel.credentials;
  recorder_options.token = options.channel.token;
  ASSIGN_OR_RETURN(std::unique_ptr<Recorder> recorder, Recorder::Create(recorder_options));
  const fs::path dir(options.in_dir);
  DatasetSummary summary;
  for (size_t i = 0; i < folder.episodes.size(); ++i) {
    const FolderEpisode& episode = folder.episodes[i];
    const std::string& id = episode.start.episode_id();
    if (whole[i]) {
      summary.episodes_present += 1;
      if (options.progress) options.progress(absl::StrCat(episode.folder, ": ", id, " already stored whole"));
      continue;
    }
    RETURN_IF_ERROR(recorder->StartEpisode(episode.start));
    // Each override goes in as soon as the step it names has been sent (or
    // is the next), in the order stored, as the protocol asks.
    size_t next_override = 0;
    auto add_overrides_up_to = [&](int64_t sent) -> absl::Status {
      for (; next_override < episode.overrides.size() && episode.overrides[next_override].step_index <= sent;
           ++next_override) {
        const FolderOverride& o = episode.overrides[next_override];
        v1::OverrideEvent event;
        event.set_episode_id(id);
        event.set_step_index(o.step_index);
        event.set_kind(o.kind);
        event.set_reason(o.reason);
        RETURN_IF_ERROR(recorder->AddOverride(std::move(event)));
      }
      return absl::OkStatus();
    };
    for (const FolderStep& s : episode.steps) {
      RETURN_IF_ERROR(add_overrides_up_to(s.index));
      ASSIGN_OR_RETURN(v1::Step step, ToStep(dir, episode, s, summary));
      RETURN_IF_ERROR(recorder->AddStep(std::move(step)));
    }
    RETURN_IF_ERROR(add_overrides_up_to(static_cast<int64_t>(episode.steps.size())));
    if (episode.ended) RETURN_IF_ERROR(recorder->EndEpisode(id));
    summary.episodes += 1;
    summary.steps += static_cast<int64_t>(episode.steps.size());
    summary.overrides += static_cast<int64_t>(episode.overrides.size());
    if (options.progress) {
      options.progress(absl::StrCat(episode.folder, ": ", id, ", ", episode.steps.size(), " steps, ",
                                    episode.overrides.size(), " overrides queued"));
    }
  }
  RETURN_IF_ERROR(recorder->Close(absl::Minutes(10)));
  return summary;
}

}  // namespace metaadapt::client
