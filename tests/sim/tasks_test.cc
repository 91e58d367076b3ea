#include "client/sim/tasks.h"

#include <set>
#include <string>

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include "tests/testing/status_matchers.h"

namespace metaadapt::sim {
namespace {

using ::metaadapt::testing::StatusIs;
using ::testing::AllOf;
using ::testing::HasSubstr;

TEST(TasksTest, ShippedFileHasSixTrainAndFourNoisyTestTasks) {
  ASSERT_OK_AND_ASSIGN(std::vector<TaskSpec> tasks, LoadTaskFile(DefaultTasksPath()));
  ASSERT_GE(tasks.size(), 10u);
  int train = 0, test = 0;
  std::set<std::pair<int, int>> test_looks;
  for (const TaskSpec& t : tasks) {
    if (t.split == SPLIT_TRAIN) {
      ++train;
      EXPECT_EQ(t.observation_noise_sigma, 0.0) << t.name;
    } else {
      ++test;
      EXPECT_GT(t.observation_noise_sigma, 0.0) << t.name;
      test_looks.insert({t.theme.road.r * 65536 + t.theme.road.g * 256 + t.theme.road.b,
                         t.theme.grass.r * 65536 + t.theme.grass.g * 256 + t.theme.grass.b});
    }
    EXPECT_FALSE(t.demonstration_seeds.empty()) << t.name;
    EXPECT_FALSE(t.description.empty()) << t.name;
  }
  EXPECT_EQ(train, 6);
  EXPECT_EQ(test, 4);
  EXPECT_EQ(test_looks.size(), 4u) << "test tasks must look different";
  ASSERT_OK_AND_ASSIGN(TaskSpec snow, FindTask(tasks, "snow"));
  ASSERT_OK_AND_ASSIGN(TaskSpec classic, FindTask(tasks, "classic"));
  EXPECT_LT(snow.car.grip, 0.7 * classic.car.grip);
}

TEST(TasksTest, DefaultsApplyToUnsetFields) {
  ASSERT_OK_AND_ASSIGN(std::vector<TaskSpec> tasks,
                       ParseTaskSet(R"pb(task { name: "t" split: SPLIT_TRAIN })pb"));
  ASSERT_EQ(tasks.size(), 1u);
  EXPECT_EQ(tasks[0].theme.road, Theme().road);
  EXPECT_EQ(tasks[0].car.grip, CarParams().grip);
  EXPECT_EQ(tasks[0].track.radius_m, TrackParams().radius_m);
}

TEST(TasksTest, ErrorsNameTheTaskAndField) {
  EXPECT_THAT(ParseTaskSet(R"pb(task { name: "x" split: SPLIT_TEST theme { road: "#12345z" } })pb"),
              StatusIs(absl::StatusCode::kInvalidArgument,
                       AllOf(HasSubstr("\"x\""), HasSubstr("theme.road"))));
  EXPECT_THAT(ParseTaskSet(R"pb(task { name: "x" split: SPLIT_TEST physics { grip: 9 } })pb"),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("physics.grip")));
  EXPECT_THAT(ParseTaskSet(R"pb(task { name: "x" })pb"),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("split")));
  EXPECT_THAT(ParseTaskSet(R"pb(task { name: "bad name" split: SPLIT_TRAIN })pb"),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("name")));
  EXPECT_THAT(ParseTaskSet("task { name: \"a\" split: SPLIT_TRAIN }\n"
                           "task { name: \"a\" split: SPLIT_TEST }"),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("defined twice")));
  EXPECT_THAT(ParseTaskSet("task {\n  name: \"a\"\n  colour: 3\n}"),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("line 3")));
  EXPECT_THAT(LoadTaskFile("/nonexistent/tasks.textproto"),
              StatusIs(absl::StatusCode::kNotFound, HasSubstr("/nonexistent")));
}

TEST(TasksTest, FindTaskListsTheNamesWhenMissing) {
  ASSERT_OK_AND_ASSIGN(std::vector<TaskSpec> tasks, LoadTaskFile(DefaultTasksPath()));
  EXPECT_THAT(FindTask(tasks, "mars"),
              StatusIs(absl::StatusCode::kNotFound, AllOf(HasSubstr("mars"), HasSubstr("classic"))));
}

TEST(TasksTest, ParseColour) {
  ASSERT_OK_AND_ASSIGN(Rgb c, ParseColour("#0aFf10"));
  EXPECT_EQ(c, (Rgb{10, 255, 16}));
  EXPECT_FALSE(ParseColour("#fff").ok());
  EXPECT_FALSE(ParseColour("#gg0000").ok());
}

}  // namespace
}  // namespace metaadapt::sim
