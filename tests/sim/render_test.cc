#include "client/sim/render.h"

#include <cmath>
#include <optional>
#include <vector>

#include <opencv2/core.hpp>
#include <gtest/gtest.h>

#include "client/sim/random.h"
#include "client/sim/tasks.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::sim {
namespace {

// A circle of 500 m radius: within the view, a straight road. The car at
// (500, 0) heading +y drives along it, counter-clockwise.
absl::StatusOr<Track> StraightTrack() {
  std::vector<Vec2> pts;
  for (int i = 0; i < 1000; ++i) {
    const double a = 2.0 * M_PI * i / 1000;
    pts.push_back(500.0 * Vec2(std::cos(a), std::sin(a)));
  }
  TrackParams params;
  params.radius_m = 300.0;  // playfield 660 m
  return Track::FromCentreline(pts, params);
}

cv::Vec3b Px(const cv::Mat& img, int row, int col) { return img.at<cv::Vec3b>(row, col); }

bool Near(const cv::Vec3b& px, const Rgb& c, int tol) {
  return std::abs(px[0] - c.r) <= tol && std::abs(px[1] - c.g) <= tol && std::abs(px[2] - c.b) <= tol;
}

bool IsGrass(const cv::Vec3b& px, const Theme& t) {
  return Near(px, t.grass, 3) || Near(px, t.grass_patch, 3);
}

class RenderTest : public ::testing::Test {
 protected:
  // A track that cannot be made fails SetUp, and no test body runs.
  void SetUp() override {
    absl::StatusOr<Track> track = StraightTrack();
    ASSERT_OK(track.status());
    track_.emplace(*std::move(track));
  }

  std::optional<Track> track_;
  Theme theme_;  // gym colours, no texture jitter
  CarParams car_;
  cv::Mat frame_;

  void Draw(const Theme& theme, double heading) {
    Renderer renderer(theme);
    renderer.SetTrack(&*track_, 1);
    CarState s;
    s.x_m = 500.0;
    s.heading_rad = heading;
    renderer.Render(s, car_, Indicators(), frame_);
  }
};

TEST_F(RenderTest, CarOnStraightRoadSeesRoadAheadAndGrassAtTheSides) {
  Draw(theme_, M_PI / 2);
  ASSERT_EQ(frame_.rows, 96);
  ASSERT_EQ(frame_.cols, 96);
  ASSERT_EQ(frame_.type(), CV_8UC3);
  // Road ahead of the car along the centre column (tile shades vary by 1.5 %).
  for (int row : {5, 30, 60}) EXPECT_TRUE(Near(Px(frame_, row, 48), theme_.road, 3)) << row;
  // The road is 13.3 m wide (~21 px): grass 15 px or more to either side.
  for (int row : {5, 30, 60}) {
    EXPECT_TRUE(IsGrass(Px(frame_, row, 30), theme_)) << row;
    EXPECT_TRUE(IsGrass(Px(frame_, row, 66), theme_)) << row;
  }
  // The car's body at its fixed place, the indicator bar black below.
  EXPECT_TRUE(Near(Px(frame_, 74, 48), theme_.car, 10));
  EXPECT_TRUE(Near(Px(frame_, 93, 40), Rgb{0, 0, 0}, 0));
}

TEST_F(RenderTest, ViewRotatesWithTheCar) {
  // Facing across the road (+x), the road runs left-right through the car.
  Draw(theme_, 0.0);
  for (int col : {5, 30, 70, 90}) EXPECT_TRUE(Near(Px(frame_, 66, col), theme_.road, 3)) << col;
  EXPECT_TRUE(IsGrass(Px(frame_, 40, 48), theme_));
  EXPECT_TRUE(IsGrass(Px(frame_, 20, 20), theme_));
}

TEST_F(RenderTest, ThemeColoursAndBrightnessApply) {
  Theme dark = theme_;
  dark.road = Rgb{200, 40, 40};
  dark.brightness = 0.5;
  Draw(dark, M_PI / 2);
  EXPECT_TRUE(Near(Px(frame_, 30, 48), Rgb{100, 20, 20}, 3));
}

TEST_F(RenderTest, HeadlightsLightTheRoadAheadOnly) {
  Theme night = theme_;
  night.brightness = 0.2;
  night.headlights = true;
  Draw(night, M_PI / 2);
  const cv::Vec3b lit = Px(frame_, 50, 48);       // in the beam
  const cv::Vec3b dark = Px(frame_, 20, 5);        // outside it
  EXPECT_GT(lit[0], 60);
  EXPECT_LT(dark[1], 0.3 * 230);
}

TEST_F(RenderTest, ObservationIsTheTop84RowsAt64x64) {
  Draw(theme_, M_PI / 2);
  Observation64 obs;
  MakeObservation(frame_, obs);
  ASSERT_EQ(obs.rgb.rows, 64);
  ASSERT_EQ(obs.rgb.cols, 64);
  ASSERT_EQ(obs.rgb.type(), CV_8UC3);
  ASSERT_TRUE(obs.rgb.isContinuous());
  EXPECT_TRUE(Near(Px(obs.rgb, 10, 32), theme_.road, 3));
  EXPECT_TRUE(IsGrass(Px(obs.rgb, 10, 10), theme_));
  // The indicator bar is gone: the bottom rows are road and grass, not black.
  EXPECT_TRUE(IsGrass(Px(obs.rgb, 63, 5), theme_));
  EXPECT_TRUE(Near(Px(obs.rgb, 63, 32), theme_.road, 12));
}

TEST(NoiseTest, GaussianNoiseHasTheTasksSigmaAndIsSeeded) {
  const double sigma = 0.05;
  cv::Mat clean(64, 64, CV_8UC3, cv::Scalar(128, 100, 150));
  cv::Mat a = clean.clone(), b = clean.clone(), c = clean.clone();
  GaussianNoise n1(sigma, 7), n2(sigma, 7), n3(sigma, 8);
  n1.AddTo(a);
  n2.AddTo(b);
  n3.AddTo(c);
  EXPECT_EQ(cv::norm(a, b, cv::NORM_INF), 0.0) << "same seed, same noise";
  EXPECT_GT(cv::norm(a, c, cv::NORM_INF), 0.0);
  cv::Mat diff;
  a.convertTo(diff, CV_64FC3);
  cv::Mat base;
  clean.convertTo(base, CV_64FC3);
  diff -= base;
  cv::Scalar mean, stddev;
  cv::meanStdDev(diff.reshape(1), mean, stddev);
  EXPECT_NEAR(mean[0], 0.0, 0.5);
  EXPECT_NEAR(stddev[0], sigma * 255.0, 0.05 * sigma * 255.0);
  // Zero sigma leaves the image alone.
  cv::Mat d = clean.clone();
  GaussianNoise(0.0, 1).AddTo(d);
  EXPECT_EQ(cv::norm(d, clean, cv::NORM_INF), 0.0);
}

TEST(NoiseTest, NormalQuantileInvertsTheCdf) {
  for (double p : {1e-6, 0.01, 0.2, 0.5, 0.7, 0.975, 1 - 1e-6}) {
    const double x = NormalQuantile(p);
    EXPECT_NEAR(0.5 * std::erfc(-x / std::sqrt(2.0)), p, 1e-12 + 1e-9 * p);
  }
  EXPECT_NEAR(NormalQuantile(0.975), 1.959963984540054, 1e-12);
}

}  // namespace
}  // namespace metaadapt::sim
