// The two job kinds of the TrainingService: TrainPolicy (theta* on D_train)
// and Adapt (a test task's policy by WEIGHTED, DAGGER or FINETUNE), as
// PAPER.md sections 4 and 5 describe. Each validates its request up front
// (so the RPC can refuse it with a clear status), then runs on a job
// worker: loads states through the StateSource, calls the learning engine,
// and publishes its policy - for WEIGHTED together with the task's
// importance weights - in one transaction.
#ifndef METAADAPT_SERVER_JOBS_TRAINING_JOBS_H_
#define METAADAPT_SERVER_JOBS_TRAINING_JOBS_H_

#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "common/learning/adapt.h"
#include "metaadapt/v1/model.pb.h"
#include "metaadapt/v1/training.pb.h"
#include "server/jobs/dataset.h"
#include "server/jobs/job_manager.h"
#include "server/jobs/policy_store.h"
#include "server/storage/store.h"

namespace metaadapt::security {
class TokenRegistry;
}  // namespace metaadapt::security

namespace metaadapt::jobs {

class StateCache;
class WorldModelStore;

// What the job kinds use; all required, none owned.
struct TrainingDeps {
  storage::Store* store = nullptr;
  StateSource* states = nullptr;  // feature vectors
  PolicyStore* policies = nullptr;
  WorldModelStore* world_models = nullptr;
  StateCache* state_cache = nullptr;  // world-model states of image steps
};

// The paper's defaults where a field is zero; INVALID_ARGUMENT naming
// "parameters.<field>" if out of range.
absl::StatusOr<learning::TrainPolicyOptions> ToOptions(const v1::TrainPolicyParameters& p);
absl::StatusOr<learning::AdaptOptions> ToOptions(const v1::AdaptParameters& p, v1::AdaptMethod method);

// The TRAIN tasks named (or all of them if none): NOT_FOUND for an unknown
// one, INVALID_ARGUMENT for a TEST task.
absl::StatusOr<std::vector<storage::TaskRecord>> ResolveTrainTasks(
    storage::Store& store, const google::protobuf::RepeatedPtrField<std::string>& names);

// Checks the request and the data it needs; returns the run function.
absl::StatusOr<JobManager::Run> PrepareTrainPolicy(const TrainingDeps& deps,
                                                   const v1::TrainPolicyRequest& request);
absl::StatusOr<JobManager::Run> PrepareAdapt(const TrainingDeps& deps, const v1::AdaptRequest& request);

}  // namespace metaadapt::jobs

#endif  // METAADAPT_SERVER_JOBS_TRAINING_JOBS_H_
