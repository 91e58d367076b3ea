// Rendering: the car-centred camera view and the observation made from it.
//
// Frame: 96 x 96 x 3, CV_8UC3, channels in RGB order (not OpenCV's usual
// BGR: convert before cv::imwrite). The view is top-down, rotates with the
// car so that the car always points up, and looks ahead: the car sits at
// column 48, row 72, so the view reaches ~46 m ahead and ~15 m behind at
// 1.555 px/m (gym CarRacing's zoom). Rows 84 to 95 are the indicator bar
// (speed, throttle, brake, steering, yaw rate), as in CarRacing.
//
// Observation: the top 84 rows (indicator bar dropped), resized to
// 64 x 64 x 3 RGB8 (PAPER.md section 1). Test tasks then add Gaussian noise
// (random.h) to every pixel of it.
//
// Drawing is per frame with anti-aliased polygons at 1/16 px precision:
// grass patches, the road as one polygon per visible run of tiles, per-tile
// shading (texture), kerbs, edge lines, the car with its steered wheels.
// Only tiles and patches near the view are drawn, and every buffer is
// reused, so a frame costs a few tens of microseconds.
//
// Thread safety: a Renderer is not thread-safe (it owns scratch buffers);
// use one per environment.
#ifndef METAADAPT_CLIENT_SIM_RENDER_H_
#define METAADAPT_CLIENT_SIM_RENDER_H_

#include <cstdint>
#include <string>
#include <vector>

#include <opencv2/core.hpp>

#include "client/sim/car.h"
#include "client/sim/track.h"

namespace metaadapt::sim {

inline constexpr int kFrameSize = 96;
inline constexpr int kObservationSize = 64;
inline constexpr int kObservationCropRows = 84;

struct Rgb {
  uint8_t r = 0, g = 0, b = 0;
  friend bool operator==(const Rgb&, const Rgb&) = default;
};

// A resolved visual theme (the Theme message of sim_config.proto with its
// colours parsed). Defaults are gym CarRacing's colours.
struct Theme {
  Rgb road{102, 102, 102};
  Rgb grass{102, 204, 102};
  Rgb grass_patch{102, 230, 102};
  Rgb background{102, 204, 102};
  Rgb kerb{255, 0, 0};
  Rgb kerb_alt{255, 255, 255};
  bool has_edge_line = false;
  Rgb edge_line{255, 255, 255};
  Rgb car{204, 0, 0};
  // Per-tile and per-patch shade jitter, fraction of full scale.
  double texture_noise = 0.0;
  double brightness = 1.0;
  bool headlights = false;
};

// Camera geometry of the 96 x 96 frame.
struct ViewParams {
  double pixels_per_m = 96.0 / 61.73;
  // Where the car's centre appears, in pixels (column, row).
  double car_col = 48.0;
  double car_row = 72.0;
  // Side of the square grass patches, m.
  double grass_patch_m = 12.0;
};

// What the indicator bar shows.
struct Indicators {
  double speed_mps = 0.0;
  double throttle = 0.0;
  double brake = 0.0;
  double steer_fraction = 0.0;  // steer / max steer, in [-1, 1]
  double yaw_rate_rps = 0.0;
};

// A 64 x 64 observation. `rgb` is CV_8UC3, RGB order, continuous (the
// 12,288 bytes at rgb.data, row-major, interleaved). Whoever produces it owns
// the buffer: an environment overwrites it on its next Step or Reset, so copy
// (rgb.clone()) to keep a frame.
struct Observation64 {
  cv::Mat rgb;
};

class Renderer {
 public:
  explicit Renderer(const Theme& theme, const ViewParams& view = {});

  const Theme& theme() const { return theme_; }
  const ViewParams& view() const { return view_; }

  // Prepares for drawing `track` (not owned; must outlive its use here, until
  // the next SetTrack): per-tile shades drawn from `seed`. nullptr clears.
  void SetTrack(const Track* track, uint64_t seed);

  // Draws the view from `car` into `frame`, which is (re)allocated to
  // 96 x 96 CV_8UC3 only if it is not that already. Requires SetTrack.
  void Render(const CarState& car, const CarParams& params,
              const Indicators& indicators, cv::Mat& frame);

 private:
  struct Screen;  // world -> fixed-point pixel transform of one frame
  void DrawGrass(const Screen& screen, cv::Mat& frame);
  void DrawRoad(const Screen& screen, cv::Mat& frame);
  void DrawCar(const CarState& car, const CarParams& params, cv::Mat& frame);
  void DrawIndicators(const Indicators& ind, cv::Mat& frame);

  Theme theme_;
  ViewParams view_;
  // Colours as drawn (brightness applied unless headlights are on).
  cv::Scalar road_, grass_, background_, kerb_, kerb_alt_, edge_line_, car_;
  // Headlights: per-pixel gain * 255 over the top 84 rows, CV_8UC3.
  cv::Mat light_;
  const Track* track_ = nullptr;
  uint64_t seed_ = 0;
  // Per tile: its drawn shade (base road colour with the tile's jitter).
  std::vector<cv::Scalar> tile_shade_;
  // Scratch reused every frame.
  std::vector<uint8_t> visible_;
  std::vector<cv::Point> poly_;
  std::vector<cv::Point> screen_left_, screen_right_;
};

// Crops the top 84 rows of a 96 x 96 frame and resizes them to 64 x 64 with
// area interpolation (the anti-aliased bilinear resize that World Models'
// imresize does). obs->rgb is reallocated only if needed.
void MakeObservation(const cv::Mat& frame, Observation64& obs);

// Converts an RGB image to BGR and writes it (PNG by extension).
bool WriteRgbImage(const std::string& path, const cv::Mat& rgb);

}  // namespace metaadapt::sim

#endif  // METAADAPT_CLIENT_SIM_RENDER_H_
