#include "client/sim/tasks.h"

#include <cstdlib>
#include <fstream>
#include <sstream>
#include <unordered_set>

#include <google/protobuf/io/tokenizer.h>
#include <google/protobuf/text_format.h>

#include "absl/strings/ascii.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_join.h"

#ifndef METAADAPT_SIM_TASKS_SOURCE_PATH
#define METAADAPT_SIM_TASKS_SOURCE_PATH "client/sim/tasks.textproto"
#endif
#ifndef METAADAPT_SIM_TASKS_INSTALL_PATH
#define METAADAPT_SIM_TASKS_INSTALL_PATH "/usr/local/share/metaadapt/sim/tasks.textproto"
#endif

namespace metaadapt::sim {
namespace {

// Collects the first parse error with its position.
class FirstErrorCollector : public google::protobuf::io::ErrorCollector {
 public:
  void AddError(int line, google::protobuf::io::ColumnNumber column,
                const std::string& message) override {
    if (error_.empty()) error_ = absl::StrFormat("line %d, column %d: %s", line + 1, column + 1, message);
  }
  const std::string& error() const { return error_; }

 private:
  std::string error_;
};

bool ValidName(absl::string_view name) {
  if (name.empty() || name.size() > 128) return false;
  for (char c : name) {
    if (!absl::ascii_isalnum(static_cast<unsigned char>(c)) && c != '.' && c != '_' && c != '-') return false;
  }
  return true;
}

bool FileExists(const std::string& path) {
  std::ifstream f(path);
  return f.good();
}

}  // namespace

absl::StatusOr<Rgb> ParseColour(absl::string_view text) {
  absl::string_view hex = text;
  if (!hex.empty() && hex.front() == '#') hex.remove_prefix(1);
  if (hex.size() != 6) {
    return absl::InvalidArgumentError(absl::StrCat("colour \"", text, "\" is not #rrggbb"));
  }
  int v[3];
  for (int k = 0; k < 3; ++k) {
    int byte = 0;
    for (int d = 0; d < 2; ++d) {
      const char c = absl::ascii_tolower(static_cast<unsigned char>(hex[2 * k + d]));
      int digit;
      if (c >= '0' && c <= '9') {
        digit = c - '0';
      } else if (c >= 'a' && c <= 'f') {
        digit = 10 + c - 'a';
      } else {
        return absl::InvalidArgumentError(absl::StrCat("colour \"", text, "\" is not #rrggbb"));
      }
      byte = 16 * byte + digit;
    }
    v[k] = byte;
  }
  return Rgb{static_cast<uint8_t>(v[0]), static_cast<uint8_t>(v[1]), static_cast<uint8_t>(v[2])};
}

const char* SplitName(Split split) {
  switch (split) {
    case SPLIT_TRAIN: return "train";
    case SPLIT_TEST: return "test";
    default: return "unspecified";
  }
}

absl::StatusOr<TaskSpec> ResolveTask(const TaskConfig& config) {
  const std::string& name = config.name();
  auto error = [&](absl::string_view field, absl::string_view what) {
    return absl::InvalidArgumentError(absl::StrCat("task \"", name, "\": ", field, " ", what));
  };
  if (!ValidName(name)) return error("name", "must be 1 to 128 characters of [A-Za-z0-9._-]");
  if (config.split() != SPLIT_TRAIN && config.split() != SPLIT_TEST) {
    return error("split", "must be SPLIT_TRAIN or SPLIT_TEST");
  }
  TaskSpec spec;
  spec.name = name;
  spec.split = config.split();
  spec.description = config.description();
  spec.config = config;

  // Theme: every colour optional, defaults from Theme{}.
  const ThemeConfig& t = config.theme();
  struct ColourField {
    const char* field;
    const std::string& text;
    Rgb* out;
  };
  const ColourField colours[] = {
      {"theme.road", t.road(), &spec.theme.road},
      {"theme.grass", t.grass(), &spec.theme.grass},
      {"theme.grass_patch", t.grass_patch(), &spec.theme.grass_patch},
      {"theme.background", t.background(), &spec.theme.background},
      {"theme.kerb", t.kerb(), &spec.theme.kerb},
      {"theme.kerb_alt", t.kerb_alt(), &spec.theme.kerb_alt},
      {"theme.edge_line", t.edge_line(), &spec.theme.edge_line},
      {"theme.car", t.car(), &spec.theme.car},
  };
  for (const ColourField& c : colours) {
    if (c.text.empty()) continue;
    absl::StatusOr<Rgb> rgb = ParseColour(c.text);
    if (!rgb.ok()) return error(c.field, rgb.status().message());
    *c.out = *rgb;
  }
  spec.theme.has_edge_line = !t.edge_line().empty();
  if (!(t.texture_noise() >= 0.0 && t.texture_noise() <= 0.3)) {
    return error("theme.texture_noise", "must be in [0, 0.3]");
  }
  spec.theme.texture_noise = t.texture_noise();
  if (t.has_brightness()) {
    if (!(t.brightness() >= 0.05 && t.brightness() <= 2.0)) {
      return error("theme.brightness", "must be in [0.05, 2]");
    }
    spec.theme.brightness = t.brightness();
  }
  spec.theme.headlights = t.headlights();

  // Physics.
  const PhysicsConfig& ph = config.physics();
  CarParams& car = spec.car;
  if (ph.has_grip()) {
    if (!(ph.grip() >= 0.2 && ph.grip() <= 3.0)) return error("physics.grip", "must be in [0.2, 3]");
    car.grip = ph.grip();
  }
  if (ph.has_grass_friction()) {
    if (!(ph.grass_friction() >= 0.05 && ph.grass_friction() <= 1.0)) {
      return error("physics.grass_friction", "must be in [0.05, 1]");
    }
    car.grass_friction = ph.grass_friction();
  }
  if (ph.has_grass_rolling_resistance()) {
    if (!(ph.grass_rolling_resistance() >= 0.0 && ph.grass_rolling_resistance() <= 1.0)) {
      return error("physics.grass_rolling_resistance", "must be in [0, 1]");
    }
    car.grass_rolling_resistance = ph.grass_rolling_resistance();
  }
  if (ph.has_engine_power_kw()) {
    if (!(ph.engine_power_kw() >= 10.0 && ph.engine_power_kw() <= 2000.0)) {
      return error("physics.engine_power_kw", "must be in [10, 2000]");
    }
    car.engine_power_w = 1e3 * ph.engine_power_kw();
  }
  if (ph.has_top_speed_mps()) {
    if (!(ph.top_speed_mps() >= 5.0 && ph.top_speed_mps() <= 150.0)) {
      return error("physics.top_speed_mps", "must be in [5, 150]");
    }
    car.top_speed_mps = ph.top_speed_mps();
  }

  // Track family.
  const TrackFamily& tf = config.track();
  TrackParams& tp = spec.track;
  if (tf.has_checkpoints()) tp.checkpoints = tf.checkpoints();
  if (tf.has_radius_m()) tp.radius_m = tf.radius_m();
  if (tf.has_radius_min_fraction()) tp.radius_min_fraction = tf.radius_min_fraction();
  if (tf.has_angle_jitter()) tp.angle_jitter = tf.angle_jitter();
  if (tf.has_turn_sharpness()) tp.turn_sharpness = tf.turn_sharpness();
  if (tf.has_min_turn_radius_m()) tp.min_turn_radius_m = tf.min_turn_radius_m();
  if (tf.has_road_half_width_m()) tp.road_half_width_m = tf.road_half_width_m();
  if (absl::Status st = ValidateTrackParams(tp); !st.ok()) return error("track:", st.message());

  if (!(config.observation_noise_sigma() >= 0.0 && config.observation_noise_sigma() <= 0.5)) {
    return error("observation_noise_sigma", "must be in [0, 0.5]");
  }
  spec.observation_noise_sigma = config.observation_noise_sigma();
  spec.seed_salt = config.seeds().salt();
  spec.demonstration_seeds.assign(config.seeds().demonstration().begin(),
                                  config.seeds().demonstration().end());
  spec.trial_seeds.assign(config.seeds().trial().begin(), config.seeds().trial().end());
  return spec;
}

absl::StatusOr<std::vector<TaskSpec>> ParseTaskSet(absl::string_view text) {
  TaskSet set;
  google::protobuf::TextFormat::Parser parser;
  FirstErrorCollector errors;
  parser.RecordErrorsTo(&errors);
  if (!parser.ParseFromString(std::string(text), &set)) {
    return absl::InvalidArgumentError(absl::StrCat("task file: ", errors.error()));
  }
  std::vector<TaskSpec> tasks;
  std::unordered_set<std::string> names;
  for (const TaskConfig& config : set.task()) {
    absl::StatusOr<TaskSpec> spec = ResolveTask(config);
    if (!spec.ok()) return spec.status();
    if (!names.insert(spec->name).second) {
      return absl::InvalidArgumentError(absl::StrCat("task \"", spec->name, "\" is defined twice"));
    }
    tasks.push_back(*std::move(spec));
  }
  if (tasks.empty()) return absl::InvalidArgumentError("task file defines no tasks");
  return tasks;
}

absl::StatusOr<std::vector<TaskSpec>> LoadTaskFile(const std::string& path) {
  std::ifstream in(path);
  if (!in) return absl::NotFoundError(absl::StrCat("cannot read task file ", path));
  std::stringstream buffer;
  buffer << in.rdbuf();
  absl::StatusOr<std::vector<TaskSpec>> tasks = ParseTaskSet(buffer.str());
  if (!tasks.ok()) {
    return absl::Status(tasks.status().code(), absl::StrCat(path, ": ", tasks.status().message()));
  }
  return tasks;
}

std::string DefaultTasksPath() {
  if (const char* env = std::getenv("METAADAPT_SIM_TASKS"); env != nullptr && *env != '\0') {
    return env;
  }
  if (FileExists(METAADAPT_SIM_TASKS_INSTALL_PATH)) return METAADAPT_SIM_TASKS_INSTALL_PATH;
  return METAADAPT_SIM_TASKS_SOURCE_PATH;
}

absl::StatusOr<TaskSpec> FindTask(const std::vector<TaskSpec>& tasks, absl::string_view name) {
  std::vector<std::string> names;
  for (const TaskSpec& t : tasks) {
    if (t.name == name) return t;
    names.push_back(t.name);
  }
  return absl::NotFoundError(
      absl::StrCat("no task \"", name, "\"; tasks are: ", absl::StrJoin(names, ", ")));
}

}  // namespace metaadapt::sim
