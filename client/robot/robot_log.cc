#include "client/robot/robot_log.h"

#include <algorithm>
#include <cmath>
#include <filesystem>
#include <fstream>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <opencv2/videoio.hpp>

#include "absl/strings/ascii.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_split.h"
#include "common/observation.h"
#include "common/status.h"
#include "common/world_model/world_model.h"

namespace metaadapt::robot {
namespace {

// The world model's input (world_model::VaeArchitecture's default).
constexpr int kModelSide = 64;

// Non-empty rows split at commas; a first row whose first field is not a
// number is a header.
absl::StatusOr<std::vector<std::pair<int, std::vector<std::string>>>> ReadCsv(const std::string& path) {
  std::ifstream in(path);
  if (!in) return absl::InvalidArgumentError(absl::StrCat("'", path, "': cannot read"));
  std::vector<std::pair<int, std::vector<std::string>>> rows;
  std::string line;
  int number = 0;
  while (std::getline(in, line)) {
    ++number;
    const absl::string_view text = absl::StripAsciiWhitespace(line);
    if (text.empty()) continue;
    std::vector<std::string> fields = absl::StrSplit(text, ',');
    for (std::string& f : fields) f = std::string(absl::StripAsciiWhitespace(f));
    int64_t ignored = 0;
    if (rows.empty() && number == 1 && !absl::SimpleAtoi(fields[0], &ignored)) continue;  // header
    rows.emplace_back(number, std::move(fields));
  }
  return rows;
}

class ImageFolder : public FrameSource {
 public:
  explicit ImageFolder(std::vector<std::pair<int64_t, std::string>> files) : files_(std::move(files)) {
    for (const auto& [t, path] : files_) timestamps_.push_back(t);
  }
  const std::vector<int64_t>& timestamps() const override { return timestamps_; }
  absl::StatusOr<cv::Mat> Frame(size_t i) override {
    const cv::Mat bgr = cv::imread(files_[i].second, cv::IMREAD_COLOR);
    if (bgr.empty()) return absl::InvalidArgumentError(absl::StrCat("'", files_[i].second, "': not an image"));
    cv::Mat rgb;
    cv::cvtColor(bgr, rgb, cv::COLOR_BGR2RGB);
    return rgb;
  }

 private:
  std::vector<std::pair<int64_t, std::string>> files_;
  std::vector<int64_t> timestamps_;
};

class Video : public FrameSource {
 public:
  Video(cv::VideoCapture capture, std::vector<int64_t> timestamps, std::string path)
      : capture_(std::move(capture)), timestamps_(std::move(timestamps)), path_(std::move(path)) {}
  const std::vector<int64_t>& timestamps() const override { return timestamps_; }
  absl::StatusOr<cv::Mat> Frame(size_t i) override {
    cv::Mat bgr;
    while (next_ <= i) {
      if (!capture_.read(bgr)) return absl::OutOfRangeError(absl::StrCat("'", path_, "': ends before frame ", i));
      ++next_;
    }
    cv::Mat rgb;
    cv::cvtColor(bgr, rgb, cv::COLOR_BGR2RGB);
    return rgb;
  }

 private:
  cv::VideoCapture capture_;
  std::vector<int64_t> timestamps_;
  std::string path_;
  size_t next_ = 0;
};

}  // namespace

absl::StatusOr<std::vector<Command>> ReadCommands(const std::string& path) {
  ASSIGN_OR_RETURN(auto rows, ReadCsv(path));
  std::vector<Command> out;
  for (const auto& [line, fields] : rows) {
    Command c;
    if (fields.size() < 2 || !absl::SimpleAtoi(fields[0], &c.timestamp_ns) || !absl::SimpleAtoi(fields[1], &c.action)) {
      return absl::InvalidArgumentError(
          absl::StrCat("--commands: '", path, "' line ", line, ": expected timestamp_ns,action"));
    }
    out.push_back(c);
  }
  std::stable_sort(out.begin(), out.end(),
                   [](const Command& a, const Command& b) { return a.timestamp_ns < b.timestamp_ns; });
  return out;
}

absl::StatusOr<std::vector<Takeover>> ReadTakeovers(const std::string& path) {
  ASSIGN_OR_RETURN(auto rows, ReadCsv(path));
  std::vector<Takeover> out;
  for (const auto& [line, fields] : rows) {
    Takeover t;
    const std::string kind = fields.size() >= 2 ? absl::AsciiStrToUpper(fields[1]) : "";
    if (fields.size() < 2 || !absl::SimpleAtoi(fields[0], &t.timestamp_ns) || (kind != "START" && kind != "END")) {
      return absl::InvalidArgumentError(
          absl::StrCat("--takeovers: '", path, "' line ", line, ": expected timestamp_ns,START|END[,reason]"));
    }
    t.start = kind == "START";
    t.reason = fields.size() >= 3 ? fields[2] : "takeover";
    out.push_back(t);
  }
  std::stable_sort(out.begin(), out.end(),
                   [](const Takeover& a, const Takeover& b) { return a.timestamp_ns < b.timestamp_ns; });
  return out;
}

absl::StatusOr<std::unique_ptr<FrameSource>> OpenImageFolder(const std::string& dir) {
  std::error_code error;
  std::vector<std::pair<int64_t, std::string>> files;
  for (const auto& entry : std::filesystem::directory_iterator(dir, error)) {
    const std::string ext = absl::AsciiStrToLower(entry.path().extension().string());
    if (ext != ".png" && ext != ".jpg" && ext != ".jpeg") continue;
    int64_t t = 0;
    if (!absl::SimpleAtoi(entry.path().stem().string(), &t)) {
      return absl::InvalidArgumentError(
          absl::StrCat("--images: '", entry.path().string(), "' is not named <timestamp_ns>", ext));
    }
    files.emplace_back(t, entry.path().string());
  }
  if (error) return absl::InvalidArgumentError(absl::StrCat("--images: '", dir, "': ", error.message()));
  if (files.empty()) return absl::InvalidArgumentError(absl::StrCat("--images: '", dir, "' holds no .png or .jpg"));
  std::sort(files.begin(), files.end());
  return std::make_unique<ImageFolder>(std::move(files));
}

absl::StatusOr<std::unique_ptr<FrameSource>> OpenVideo(const std::string& path, int64_t start_ns) {
  cv::VideoCapture capture(path);
  if (!capture.isOpened()) return absl::InvalidArgumentError(absl::StrCat("--video: '", path, "': OpenCV cannot open it"));
  const double fps = capture.get(cv::CAP_PROP_FPS);
  const double count = capture.get(cv::CAP_PROP_FRAME_COUNT);
  if (!(fps > 0) || !(count > 0)) {
    return absl::InvalidArgumentError(absl::StrCat("--video: '", path, "': no frame rate or frame count"));
  }
  std::vector<int64_t> timestamps(static_cast<size_t>(count));
  for (size_t i = 0; i < timestamps.size(); ++i) {
    timestamps[i] = start_ns + static_cast<int64_t>(std::llround(static_cast<double>(i) * 1e9 / fps));
  }
  return std::make_unique<Video>(std::move(capture), std::move(timestamps), path);
}

double Percentile(std::vector<double> values, double q) {
  if (values.empty()) return 0.0;
  std::sort(values.begin(), values.end());
  const size_t i = static_cast<size_t>(std::ceil(q * static_cast<double>(values.size()))) - 1;
  return values[std::min(i, values.size() - 1)];
}

Pairing PairFrames(const std::vector<int64_t>& frame_ns, const std::vector<Command>& commands, int64_t tolerance_ns) {
  Pairing out;
  std::vector<double> offsets;
  size_t c = 0;  // commands[0, c) are at or before the current frame
  for (size_t f = 0; f < frame_ns.size(); ++f) {
    while (c < commands.size() && commands[c].timestamp_ns <= frame_ns[f]) ++c;
    if (c == 0 || frame_ns[f] - commands[c - 1].timestamp_ns > tolerance_ns) {
      ++out.dropped;
      continue;
    }
    out.frame.push_back(f);
    out.command.push_back(c - 1);
    offsets.push_back(static_cast<double>(frame_ns[f] - commands[c - 1].timestamp_ns) / 1e6);
  }
  out.offset_p50_ms = Percentile(offsets, 0.5);
  out.offset_p99_ms = Percentile(offsets, 0.99);
  return out;
}

std::string Describe(const Pairing& pairing, int64_t tolerance_ns) {
  return absl::StrFormat("pairs %d, dropped %d (no command within %.0f ms), offset p50 %.1f ms, p99 %.1f ms",
                         pairing.frame.size(), pairing.dropped, tolerance_ns / 1e6, pairing.offset_p50_ms,
                         pairing.offset_p99_ms);
}

absl::StatusOr<cv::Mat> PreprocessForWorldModel(const cv::Mat& rgb) {
  const v1::Preprocessing pre = world_model::DefaultPreprocessing(rgb.cols, rgb.rows);
  const world_model::Shape3 input{3, kModelSide, kModelSide};
  std::vector<uint8_t> chw(static_cast<size_t>(input.size()));
  RETURN_IF_ERROR(world_model::Preprocess(pre, input, rgb, chw.data()));
  cv::Mat out(kModelSide, kModelSide, CV_8UC3);
  for (int y = 0; y < kModelSide; ++y) {
    for (int x = 0; x < kModelSide; ++x) {
      for (int ch = 0; ch < 3; ++ch) out.at<cv::Vec3b>(y, x)[ch] = chw[(ch * kModelSide + y) * kModelSide + x];
    }
  }
  return out;
}

absl::StatusOr<v1::Step> FrameStep(const std::string& episode_id, int64_t index, int64_t timestamp_ns,
                                   const cv::Mat& small) {
  v1::Step step;
  step.set_episode_id(episode_id);
  step.set_index(index);
  step.set_timestamp_ns(timestamp_ns);
  v1::EncodedImage* image = step.mutable_observation()->mutable_image();
  image->set_encoding(v1::IMAGE_ENCODING_PNG);
  image->set_width(small.cols);
  image->set_height(small.rows);
  ASSIGN_OR_RETURN(*image->mutable_data(), EncodePngRgb(small));
  return step;
}

absl::Status BuildEpisode(FrameSource& frames, const std::vector<Command>& commands,
                          const std::vector<Takeover>& takeovers, const EpisodeOptions& options,
                          const std::function<absl::Status(v1::RecordRequest)>& emit, Pairing* pairing) {
  *pairing = PairFrames(frames.timestamps(), commands, options.tolerance_ns);
  {
    v1::RecordRequest request;
    v1::EpisodeStart* start = request.mutable_start();
    start->set_episode_id(options.episode_id);
    start->set_task(options.task);
    start->set_trial(options.trial);
    start->set_source(options.source);
    start->set_policy_version(options.policy_version);
    RETURN_IF_ERROR(emit(std::move(request)));
  }
  size_t t = 0;  // takeovers[0, t) happened at or before the current frame
  bool person = false;
  std::string reason;
  for (size_t k = 0; k < pairing->frame.size(); ++k) {
    const int64_t time = frames.timestamps()[pairing->frame[k]];
    bool now = person;
    while (t < takeovers.size() && takeovers[t].timestamp_ns <= time) {
      now = takeovers[t].start;
      if (now) reason = takeovers[t].reason;
      ++t;
    }
    // Overrides before the step they name: the server accepts an event at
    // index k once k steps are in.
    if (options.source == v1::SOURCE_AGENT && now != person) {
      v1::RecordRequest request;
      v1::OverrideEvent* event = request.mutable_override_event();
      event->set_episode_id(options.episode_id);
      event->set_step_index(static_cast<int64_t>(k));
      event->set_kind(now ? v1::OverrideEvent::KIND_START : v1::OverrideEvent::KIND_END);
      event->set_reason(reason);
      RETURN_IF_ERROR(emit(std::move(request)));
    }
    person = now;
    ASSIGN_OR_RETURN(const cv::Mat rgb, frames.Frame(pairing->frame[k]));
    ASSIGN_OR_RETURN(const cv::Mat small, PreprocessForWorldModel(rgb));
    v1::RecordRequest request;
    v1::Step* step = request.mutable_step();
    ASSIGN_OR_RETURN(*step, FrameStep(options.episode_id, static_cast<int64_t>(k), time, small));
    const int32_t action = commands[pairing->command[k]].action;
    const bool expert = options.source == v1::SOURCE_HUMAN || person;
    if (expert) {
      step->set_expert_action(action);
    } else {
      step->set_agent_action(action);
    }
    step->set_expert_in_control(expert);
    RETURN_IF_ERROR(emit(std::move(request)));
  }
  v1::RecordRequest request;
  request.mutable_end()->set_episode_id(options.episode_id);
  request.mutable_end()->set_step_count(static_cast<int64_t>(pairing->frame.size()));
  return emit(std::move(request));
}

}  // namespace metaadapt::robot
