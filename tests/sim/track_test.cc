#include "client/sim/track.h"

#include <cmath>
#include <vector>

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include "client/sim/tasks.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::sim {
namespace {

using ::metaadapt::testing::StatusIs;
using ::testing::HasSubstr;

std::vector<Vec2> Circle(double radius, int n) {
  std::vector<Vec2> pts;
  for (int i = 0; i < n; ++i) {
    const double a = 2.0 * M_PI * i / n;
    pts.push_back(radius * Vec2(std::cos(a), std::sin(a)));
  }
  return pts;
}

TEST(TrackTest, ThousandSeedsGiveValidClosedTracks) {
  const TrackParams params;
  for (uint64_t seed = 0; seed < 1000; ++seed) {
    ASSERT_OK_AND_ASSIGN(Track track, Track::Generate(params, seed));
    // Closed: the closing segment is as long as the others.
    const int n = track.tile_count();
    ASSERT_GE(n, 16);
    const double closing = (track.centre()[0] - track.centre()[n - 1]).norm();
    EXPECT_NEAR(closing, track.length_m() / n, 0.5) << "seed " << seed;
    // The independent check agrees, and the road stays in the playfield.
    EXPECT_OK(CheckTrackGeometry(track.centre(), track.curvature(), params));
    for (const Vec2& c : track.centre()) {
      ASSERT_LT(c.cwiseAbs().maxCoeff(), track.playfield_half_m()) << "seed " << seed;
    }
    // One counter-clockwise loop: the headings turn by +2 pi in total.
    double turn = 0.0;
    for (int i = 0; i < n; ++i) turn += WrapAngle(track.heading()[(i + 1) % n] - track.heading()[i]);
    EXPECT_NEAR(turn, 2.0 * M_PI, 1e-6) << "seed " << seed;
  }
}

TEST(TrackTest, EveryShippedFamilyGeneratesValidTracks) {
  ASSERT_OK_AND_ASSIGN(std::vector<TaskSpec> tasks, LoadTaskFile(DefaultTasksPath()));
  for (const TaskSpec& task : tasks) {
    for (uint64_t seed = 0; seed < 100; ++seed) {
      ASSERT_OK_AND_ASSIGN(Track track, Track::Generate(task.track, seed));
      EXPECT_OK(CheckTrackGeometry(track.centre(), track.curvature(), task.track)) << task.name;
    }
  }
}

TEST(TrackTest, SameSeedSameTrackDifferentSeedDifferentTrack) {
  const TrackParams params;
  ASSERT_OK_AND_ASSIGN(Track a, Track::Generate(params, 42));
  ASSERT_OK_AND_ASSIGN(Track b, Track::Generate(params, 42));
  ASSERT_OK_AND_ASSIGN(Track c, Track::Generate(params, 43));
  ASSERT_EQ(a.tile_count(), b.tile_count());
  for (int i = 0; i < a.tile_count(); ++i) {
    ASSERT_EQ(a.centre()[i].x(), b.centre()[i].x());
    ASSERT_EQ(a.centre()[i].y(), b.centre()[i].y());
  }
  EXPECT_TRUE(a.tile_count() != c.tile_count() || a.centre()[5] != c.centre()[5]);
}

TEST(TrackTest, ValidityCheckRejectsFigureEight) {
  // A lemniscate crosses itself at the origin.
  std::vector<Vec2> eight;
  for (int i = 0; i < 400; ++i) {
    const double t = 2.0 * M_PI * i / 400;
    const double d = 1.0 + std::sin(t) * std::sin(t);
    eight.push_back(120.0 * Vec2(std::cos(t) / d, std::sin(t) * std::cos(t) / d));
  }
  EXPECT_THAT(Track::FromCentreline(eight, TrackParams()).status(),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("overlaps itself")));
}

TEST(TrackTest, ValidityCheckRejectsTightBendAndOpenCurve) {
  TrackParams params;
  // A circle of 9.5 m radius is tighter than min_turn_radius_m.
  EXPECT_THAT(Track::FromCentreline(Circle(9.5, 64), params).status(),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("tighter")));
  // Points of a closed circle with one point pulled far out: a gap.
  std::vector<Vec2> pts = Circle(60.0, 108);
  const std::vector<double> kappa(pts.size(), 0.0);
  pts.erase(pts.begin() + 10, pts.begin() + 20);
  EXPECT_THAT(CheckTrackGeometry(pts, kappa, params),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("not closed")));
}

TEST(TrackTest, ProjectionGivesSignedLateralOffsetAndArcLength) {
  ASSERT_OK_AND_ASSIGN(Track track, Track::FromCentreline(Circle(60.0, 200), TrackParams()));
  // Counter-clockwise circle: left of travel is toward the centre.
  const TrackProjection inside = track.Project(Vec2(57.0, 0.0));
  EXPECT_NEAR(inside.lateral_m, 3.0, 0.05);
  const TrackProjection outside = track.Project(Vec2(0.0, 64.0), inside.segment);
  EXPECT_NEAR(outside.lateral_m, -4.0, 0.05);
  EXPECT_NEAR(outside.s_m, track.length_m() / 4.0, 0.5);
  EXPECT_NEAR(WrapAngle(outside.heading_rad - M_PI), 0.0, 0.05);
}

TEST(TrackTest, KerbsMarkOnlySharpBendsOnTheOutside) {
  const TrackParams params;
  int kerbs = 0;
  for (uint64_t seed = 0; seed < 50; ++seed) {
    ASSERT_OK_AND_ASSIGN(Track track, Track::Generate(params, seed));
    for (int i = 0; i < track.tile_count(); ++i) {
      const int side = track.kerb_side()[i];
      if (side == 0) continue;
      ++kerbs;
      EXPECT_GT(std::abs(track.curvature()[i]), params.kerb_min_curvature);
      EXPECT_EQ(side, track.curvature()[i] > 0.0 ? -1 : 1) << "kerb on the inside";
    }
  }
  EXPECT_GT(kerbs, 0);
}

}  // namespace
}  // namespace metaadapt::sim
