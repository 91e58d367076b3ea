// The C++ Recorder's committed frames per second, as one half of
// client/python/bench/recorder_bench.py (the Python Recorder is the other,
// against the same server in the same run): one episode of `frames` raw
// RGB8 frames of width x height, made before the clock starts, recorded
// with the Recorder's default batching, from the first AddStep to the last
// ack (Flush). Prints one JSON line: {"frames": N, "seconds": S}.
//
//   recorder_rate --target=127.0.0.1:PORT --task=NAME [--frames=2000]
//                 [--width=96] [--height=96] [--episode=ID]
#include <chrono>
#include <cstdio>
#include <random>
#include <string>
#include <vector>

#include "absl/flags/flag.h"
#include "absl/flags/parse.h"
#include "client/lib/recorder.h"

ABSL_FLAG(std::string, target, "", "metaadapt-server host:port");
ABSL_FLAG(std::string, task, "", "an existing task to record on");
ABSL_FLAG(std::string, episode, "recorder-rate", "the episode id (unique per run)");
ABSL_FLAG(int, frames, 2000, "steps of the episode");
ABSL_FLAG(int, width, 96, "frame width");
ABSL_FLAG(int, height, 96, "frame height");

int main(int argc, char** argv) {
  absl::ParseCommandLine(argc, argv);
  namespace v1 = metaadapt::v1;
  const int frames = absl::GetFlag(FLAGS_frames);
  const int width = absl::GetFlag(FLAGS_width), height = absl::GetFlag(FLAGS_height);
  const std::string episode = absl::GetFlag(FLAGS_episode);
  // Distinct frames (as a simulator's), 16 of them cycled: the bytes differ
  // from step to step without the generation costing inside the clock.
  std::mt19937 rng(1);
  std::vector<std::string> pixels(16);
  for (std::string& p : pixels) {
    p.resize(static_cast<size_t>(width) * height * 3);
    for (char& c : p) c = static_cast<char>(rng() & 0xff);
  }
  std::vector<v1::Step> steps(frames);
  for (int i = 0; i < frames; ++i) {
    v1::Step& s = steps[i];
    s.set_episode_id(episode);
    s.set_index(i);
    s.set_timestamp_ns(i);
    s.set_expert_action(i % 5);
    v1::EncodedImage* image = s.mutable_observation()->mutable_image();
    image->set_encoding(v1::IMAGE_ENCODING_RAW_RGB8);
    image->set_width(width);
    image->set_height(height);
    image->set_data(pixels[i % pixels.size()]);
  }
  metaadapt::client::RecorderOptions options;
  options.target = absl::GetFlag(FLAGS_target);
  auto recorder = metaadapt::client::Recorder::Create(std::move(options));
  if (!recorder.ok()) {
    std::fprintf(stderr, "recorder_rate: %s\n", recorder.status().ToString().c_str());
    return 1;
  }
  v1::EpisodeStart start;
  start.set_episode_id(episode);
  start.set_task(absl::GetFlag(FLAGS_task));
  start.set_source(v1::SOURCE_EXPERT);
  const auto t0 = std::chrono::steady_clock::now();
  absl::Status status = (*recorder)->StartEpisode(start);
  for (int i = 0; status.ok() && i < frames; ++i) status = (*recorder)->AddStep(std::move(steps[i]));
  if (status.ok()) status = (*recorder)->EndEpisode(episode);
  if (status.ok()) status = (*recorder)->Flush(absl::Seconds(300));
  const double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  if (status.ok()) status = (*recorder)->Close();
  if (!status.ok()) {
    std::fprintf(stderr, "recorder_rate: %s\n", status.ToString().c_str());
    return 1;
  }
  std::printf("{\"frames\": %d, \"seconds\": %.6f}\n", frames, seconds);
  return 0;
}
