// The TrainWorldModel job (PAPER.md section 1 and section 4, training step
// 2): V on the frames of the chosen tasks' episodes (expert rollouts by
// default, the paper's change to World Models), then M on their latent
// sequences and executed actions; publishes a world-model version with its
// provenance and reconstruction sheet, then computes the states of every
// stored image step under it (the state cache).
#ifndef METAADAPT_SERVER_JOBS_WORLD_MODEL_JOBS_H_
#define METAADAPT_SERVER_JOBS_WORLD_MODEL_JOBS_H_

#include <string>
#include <vector>

#include <opencv2/core.hpp>

#include "absl/status/statusor.h"
#include "common/world_model/world_model.h"
#include "metaadapt/v1/training.pb.h"
#include "server/jobs/job_manager.h"
#include "server/jobs/training_jobs.h"

namespace metaadapt::jobs {

// Checks the request (parameters, tasks, that image episodes exist and
// share one frame size) and returns the run function.
absl::StatusOr<JobManager::Run> PrepareTrainWorldModel(const TrainingDeps& deps,
                                                       const v1::TrainWorldModelRequest& request);

// A PNG of `count` frames (top row) beside V's decodings of their means
// (bottom row), each scaled up `scale` times (nearest neighbour) so that a
// person can see the detail.
absl::StatusOr<std::string> ReconstructionSheet(world_model::WorldModel& model,
                                                const world_model::FrameSet& frames, int count,
                                                int scale = 2);

}  // namespace metaadapt::jobs

#endif  // METAADAPT_SERVER_JOBS_WORLD_MODEL_JOBS_H_
