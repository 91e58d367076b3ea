#include "client/sim/render.h"

#include <algorithm>
#include <cmath>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "client/sim/random.h"

namespace metaadapt::sim {
namespace {

// Fixed-point precision of polygon vertices: 4 fractional bits.
constexpr int kShift = 4;
constexpr double kOne = 1 << kShift;

cv::Scalar ToScalar(const Rgb& c, double gain) {
  return cv::Scalar(std::clamp(c.r * gain, 0.0, 255.0), std::clamp(c.g * gain, 0.0, 255.0),
                    std::clamp(c.b * gain, 0.0, 255.0));
}

cv::Scalar Scale(const cv::Scalar& c, double gain) {
  return cv::Scalar(std::clamp(c[0] * gain, 0.0, 255.0), std::clamp(c[1] * gain, 0.0, 255.0),
                    std::clamp(c[2] * gain, 0.0, 255.0));
}

// A uniform in [-1, 1] from a hash of the inputs: the shade of a tile or a
// grass patch is a pure function of its index and the episode's seed.
double HashSigned(uint64_t seed, int64_t a, int64_t b) {
  const uint64_t h = MixSeed(MixSeed(seed, static_cast<uint64_t>(a)), static_cast<uint64_t>(b));
  return static_cast<double>(h >> 11) * 0x1.0p-52 - 1.0;
}

double SmoothStep(double e0, double e1, double x) {
  const double t = std::clamp((x - e0) / (e1 - e0), 0.0, 1.0);
  return t * t * (3.0 - 2.0 * t);
}

}  // namespace

// World -> screen for one frame: the car at (car_col, car_row) pointing up.
struct Renderer::Screen {
  double px, py, c, s, ppm, col0, row0;
  Vec2 view_centre;
  double view_radius;

  cv::Point operator()(const Vec2& w) const {
    const double dx = w.x() - px, dy = w.y() - py;
    const double fwd = dx * c + dy * s;
    const double left = -dx * s + dy * c;
    return cv::Point(static_cast<int>(std::lround((col0 - left * ppm) * kOne)),
                     static_cast<int>(std::lround((row0 - fwd * ppm) * kOne)));
  }
};

Renderer::Renderer(const Theme& theme, const ViewParams& view)
    : theme_(theme), view_(view) {
  // With headlights the scene is drawn at full level and the light map
  // applies the ambient brightness; otherwise brightness scales the palette.
  const double gain = theme.headlights ? 1.0 : theme.brightness;
  road_ = ToScalar(theme.road, gain);
  grass_ = ToScalar(theme.grass, gain);
  background_ = ToScalar(theme.background, gain);
  kerb_ = ToScalar(theme.kerb, gain);
  kerb_alt_ = ToScalar(theme.kerb_alt, gain);
  edge_line_ = ToScalar(theme.edge_line, gain);
  car_ = ToScalar(theme.car, std::max(gain, 0.8));
  if (theme.headlights) {
    light_.create(kObservationCropRows, kFrameSize, CV_8UC3);
    const double ambient = std::clamp(theme.brightness, 0.0, 1.0);
    const double origin_row = view.car_row - 0.5 * 4.6 * view.pixels_per_m;
    for (int r = 0; r < light_.rows; ++r) {
      for (int col = 0; col < light_.cols; ++col) {
        const double ahead = origin_row - r;
        const double side = col - view.car_col;
        const double dist = std::hypot(ahead, side);
        double beam = 0.0;
        if (ahead > 0.0) {
          const double angle = std::abs(std::atan2(side, ahead));
          beam = (1.0 - SmoothStep(0.38, 0.62, angle)) *
                 std::sqrt(std::clamp(1.0 - dist / 75.0, 0.0, 1.0));
        }
        const double glow = 0.6 * (1.0 - SmoothStep(4.0, 14.0, dist));
        const double g = ambient + (1.0 - ambient) * std::max(beam, glow);
        const auto v = static_cast<uint8_t>(std::lround(255.0 * g));
        light_.at<cv::Vec3b>(r, col) = cv::Vec3b(v, v, v);
      }
    }
  }
}

void Renderer::SetTrack(const Track* track, uint64_t seed) {
  track_ = track;
  seed_ = seed;
  tile_shade_.clear();
  if (track == nullptr) return;
  const int n = track->tile_count();
  tile_shade_.resize(n);
  for (int i = 0; i < n; ++i) {
    // gym shades tiles by i % 3; here a seeded jitter of texture_noise, which
    // a task can turn up for visible texture.
    const double jitter = theme_.texture_noise * HashSigned(seed, 1, i);
    tile_shade_[i] = Scale(road_, 1.0 + jitter + 0.015 * (i % 3 - 1));
  }
  visible_.assign(n, 0);
}

void Renderer::Render(const CarState& car, const CarParams& params,
                      const Indicators& indicators, cv::Mat& frame) {
  CV_Assert(track_ != nullptr);
  frame.create(kFrameSize, kFrameSize, CV_8UC3);
  Screen screen;
  screen.px = car.x_m;
  screen.py = car.y_m;
  screen.c = std::cos(car.heading_rad);
  screen.s = std::sin(car.heading_rad);
  screen.ppm = view_.pixels_per_m;
  screen.col0 = view_.car_col;
  screen.row0 = view_.car_row;
  // The screen's centre in the world, and the radius of a circle holding the
  // whole screen: everything farther is culled.
  const double ahead_m = (view_.car_row - 0.5 * kFrameSize) / view_.pixels_per_m;
  const double left_m = (view_.car_col - 0.5 * kFrameSize) / view_.pixels_per_m;
  screen.view_centre = Vec2(car.x_m + ahead_m * screen.c - left_m * screen.s,
                            car.y_m + ahead_m * screen.s + left_m * screen.c);
  screen.view_radius = 0.5 * std::sqrt(2.0) * kFrameSize / view_.pixels_per_m;

  DrawGrass(screen, frame);
  DrawRoad(screen, frame);
  if (theme_.headlights) {
    cv::Mat top = frame.rowRange(0, kObservationCropRows);
    cv::multiply(top, light_, top, 1.0 / 255.0);
  }
  DrawCar(car, params, frame);
  DrawIndicators(indicators, frame);
}

void Renderer::DrawGrass(const Screen& screen, cv::Mat& frame) {
  const double half = track_->playfield_half_m();
  const Vec2& vc = screen.view_centre;
  const double radius = screen.view_radius;
  if (std::abs(vc.x()) + radius < half && std::abs(vc.y()) + radius < half) {
    frame.setTo(grass_);
  } else {
    frame.setTo(background_);
    const cv::Point field[4] = {screen(Vec2(-half, -half)), screen(Vec2(half, -half)),
                                screen(Vec2(half, half)), screen(Vec2(-half, half))};
    cv::fillConvexPoly(frame, field, 4, grass_, cv::LINE_AA, kShift);
  }
  // Checker patches (gym's GRASS_DIM squares), only inside the playfield.
  const double p = view_.grass_patch_m;
  const int i0 = static_cast<int>(std::floor((vc.x() - radius) / p));
  const int i1 = static_cast<int>(std::floor((vc.x() + radius) / p));
  const int j0 = static_cast<int>(std::floor((vc.y() - radius) / p));
  const int j1 = static_cast<int>(std::floor((vc.y() + radius) / p));
  const double reach = radius + 0.7072 * p;
  const double gain = theme_.headlights ? 1.0 : theme_.brightness;
  const cv::Scalar patch = ToScalar(theme_.grass_patch, gain);
  for (int i = i0; i <= i1; ++i) {
    for (int j = j0; j <= j1; ++j) {
      if (((i + j) & 1) != 0) continue;
      const double x0 = i * p, y0 = j * p;
      if (x0 < -half || y0 < -half || x0 + p > half || y0 + p > half) continue;
      if ((Vec2(x0 + 0.5 * p, y0 + 0.5 * p) - vc).norm() > reach) continue;
      const cv::Point q[4] = {screen(Vec2(x0, y0)), screen(Vec2(x0 + p, y0)),
                              screen(Vec2(x0 + p, y0 + p)), screen(Vec2(x0, y0 + p))};
      const double jitter = theme_.texture_noise * HashSigned(seed_, 2 + i, j);
      cv::fillConvexPoly(frame, q, 4, Scale(patch, 1.0 + jitter), cv::LINE_AA, kShift);
    }
  }
}

void Renderer::DrawRoad(const Screen& screen, cv::Mat& frame) {
  const Track& t = *track_;
  const int n = t.tile_count();
  const std::vector<Vec2>& centre = t.centre();
  const std::vector<Vec2>& left = t.left_edge();
  const std::vector<Vec2>& right = t.right_edge();
  const double margin =
      screen.view_radius + t.params().tile_length_m + t.half_width_m() + t.params().kerb_width_m;
  const double margin2 = margin * margin;
  int visible_count = 0;
  for (int i = 0; i < n; ++i) {
    visible_[i] = (centre[i] - screen.view_centre).squaredNorm() < margin2;
    visible_count += visible_[i];
  }
  if (visible_count == 0) return;

  // Screen positions of the edge points of visible tiles (and their ends).
  screen_left_.resize(n);
  screen_right_.resize(n);
  for (int i = 0; i < n; ++i) {
    if (visible_[i] || visible_[(i + n - 1) % n]) {
      screen_left_[i] = screen(left[i]);
      screen_right_[i] = screen(right[i]);
    }
  }

  // Runs of consecutive visible tiles [start, start + len). Each is one
  // polygon, so that adjacent tiles leave no anti-aliasing seams. A loop
  // that is visible whole is split in two (one polygon would be an annulus).
  auto for_each_run = [&](auto&& fn) {
    if (visible_count == n) {
      fn(0, n / 2);
      fn(n / 2, n - n / 2);
      return;
    }
    for (int i = 0; i < n; ++i) {
      if (!visible_[i] || visible_[(i + n - 1) % n]) continue;
      int len = 1;
      while (len < n && visible_[(i + len) % n]) ++len;
      fn(i, len);
    }
  };
  for_each_run([&](int start, int len) {
    poly_.clear();
    for (int k = 0; k <= len; ++k) poly_.push_back(screen_left_[(start + k) % n]);
    for (int k = len; k >= 0; --k) poly_.push_back(screen_right_[(start + k) % n]);
    const cv::Point* pts = poly_.data();
    const int npts = static_cast<int>(poly_.size());
    cv::fillPoly(frame, &pts, &npts, 1, road_, cv::LINE_AA, kShift);
  });

  // Tile shading and kerbs, tile by tile.
  const double kerb_w = t.params().kerb_width_m;
  const std::vector<double>& heading = t.heading();
  for (int i = 0; i < n; ++i) {
    if (!visible_[i]) continue;
    const int j = (i + 1) % n;
    const cv::Point quad[4] = {screen_left_[i], screen_left_[j], screen_right_[j],
                               screen_right_[i]};
    cv::fillConvexPoly(frame, quad, 4, tile_shade_[i], cv::LINE_AA, kShift);
    const int side = t.kerb_side()[i];
    if (side == 0) continue;
    const std::vector<Vec2>& edge = side > 0 ? left : right;
    const Vec2 ni(-std::sin(heading[i]), std::cos(heading[i]));
    const Vec2 nj(-std::sin(heading[j]), std::cos(heading[j]));
    const cv::Point kerb[4] = {screen(edge[i]), screen(edge[j]),
                               screen(edge[j] + side * kerb_w * nj),
                               screen(edge[i] + side * kerb_w * ni)};
    cv::fillConvexPoly(frame, kerb, 4, (i % 2 == 0) ? kerb_ : kerb_alt_, cv::LINE_AA, kShift);
  }

  if (theme_.has_edge_line) {
    for_each_run([&](int start, int len) {
      for (const std::vector<cv::Point>* side : {&screen_left_, &screen_right_}) {
        poly_.clear();
        for (int k = 0; k <= len; ++k) poly_.push_back((*side)[(start + k) % n]);
        const cv::Point* pts = poly_.data();
        const int npts = static_cast<int>(poly_.size());
        cv::polylines(frame, &pts, &npts, 1, false, edge_line_, 1, cv::LINE_AA, kShift);
      }
    });
  }
}

void Renderer::DrawCar(const CarState& car, const CarParams& params, cv::Mat& frame) {
  // The car is fixed on screen, pointing up; (fwd, left) in metres.
  const double ppm = view_.pixels_per_m;
  auto px = [&](double fwd, double left) {
    return cv::Point(static_cast<int>(std::lround((view_.car_col - left * ppm) * kOne)),
                     static_cast<int>(std::lround((view_.car_row - fwd * ppm) * kOne)));
  };
  auto wheel = [&](double fwd, double left, double angle) {
    const double hl = 0.4, hw = 0.18;
    const double c = std::cos(angle), s = std::sin(angle);
    cv::Point q[4];
    const double corners[4][2] = {{hl, hw}, {hl, -hw}, {-hl, -hw}, {-hl, hw}};
    for (int k = 0; k < 4; ++k) {
      const double f = corners[k][0], l = corners[k][1];
      q[k] = px(fwd + f * c - l * s, left + f * s + l * c);
    }
    cv::fillConvexPoly(frame, q, 4, cv::Scalar(0, 0, 0), cv::LINE_AA, kShift);
  };
  const double half_track = 0.5 * params.track_width_m + 0.08;
  wheel(params.cg_to_front_m, half_track, car.steer_rad);
  wheel(params.cg_to_front_m, -half_track, car.steer_rad);
  wheel(-params.cg_to_rear_m, half_track, 0.0);
  wheel(-params.cg_to_rear_m, -half_track, 0.0);
  const double hl = 0.5 * params.length_m, hw = 0.42 * params.width_m;
  const cv::Point body[6] = {px(hl, 0.7 * hw),  px(hl - 0.5, hw),   px(-hl, hw),
                             px(-hl, -hw),      px(hl - 0.5, -hw),  px(hl, -0.7 * hw)};
  cv::fillConvexPoly(frame, body, 6, car_, cv::LINE_AA, kShift);
  const cv::Point screen_quad[4] = {px(0.9, 0.75 * hw), px(0.9, -0.75 * hw),
                                    px(0.1, -0.85 * hw), px(0.1, 0.85 * hw)};
  cv::fillConvexPoly(frame, screen_quad, 4, cv::Scalar(30, 30, 40), cv::LINE_AA, kShift);
}

void Renderer::DrawIndicators(const Indicators& ind, cv::Mat& frame) {
  cv::Mat bar = frame.rowRange(kObservationCropRows, kFrameSize);
  bar.setTo(cv::Scalar(0, 0, 0));
  const int bottom = kFrameSize - 2;
  auto vbar = [&](int col, double fraction, const cv::Scalar& colour) {
    const int h = static_cast<int>(std::lround(std::clamp(fraction, 0.0, 1.0) * 9.0));
    if (h > 0) cv::rectangle(frame, cv::Rect(col, bottom - h + 1, 2, h), colour, cv::FILLED);
  };
  auto hbar = [&](int centre, double fraction, const cv::Scalar& colour) {
    const int w = static_cast<int>(std::lround(std::clamp(fraction, -1.0, 1.0) * 16.0));
    if (w == 0) return;
    const int x0 = w > 0 ? centre : centre + w;
    cv::rectangle(frame, cv::Rect(x0, 88, std::abs(w), 3), colour, cv::FILLED);
  };
  vbar(4, ind.speed_mps / 60.0, cv::Scalar(255, 255, 255));
  vbar(8, ind.throttle, cv::Scalar(0, 0, 255));
  vbar(11, ind.brake, cv::Scalar(153, 0, 255));
  // Steering to the left draws to the left of centre.
  hbar(48, -ind.steer_fraction, cv::Scalar(0, 255, 0));
  hbar(76, -ind.yaw_rate_rps / 2.0, cv::Scalar(255, 0, 0));
}

void MakeObservation(const cv::Mat& frame, Observation64& obs) {
  CV_Assert(frame.rows == kFrameSize && frame.cols == kFrameSize && frame.type() == CV_8UC3);
  obs.rgb.create(kObservationSize, kObservationSize, CV_8UC3);
  cv::resize(frame.rowRange(0, kObservationCropRows), obs.rgb, obs.rgb.size(), 0.0, 0.0,
             cv::INTER_AREA);
}

bool WriteRgbImage(const std::string& path, const cv::Mat& rgb) {
  cv::Mat bgr;
  cv::cvtColor(rgb, bgr, cv::COLOR_RGB2BGR);
  return cv::imwrite(path, bgr);
}

}  // namespace metaadapt::sim
