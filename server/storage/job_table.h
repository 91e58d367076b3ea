// The jobs table: every training, adaptation and world-model job with its
// last known state (schema v2), so that a restarted server lists them and
// marks the interrupted ones.
//
// Thread safety: thread safe (table.h).
#ifndef METAADAPT_SERVER_STORAGE_JOB_TABLE_H_
#define METAADAPT_SERVER_STORAGE_JOB_TABLE_H_

#include <vector>

#include "absl/status/statusor.h"
#include "metaadapt/v1/training.pb.h"
#include "server/storage/table.h"

namespace metaadapt::storage {

class JobTable : public Table {
 public:
  explicit JobTable(Store* store) : Table(store) {}

  // Every job, oldest first. DATA_LOSS if a row does not parse.
  absl::StatusOr<std::vector<v1::Job>> LoadAll();
  // Inserts the job, or updates its state and message if its id exists
  // (the create time stays the first one's). `done` on the writer thread.
  void Put(const v1::Job& job, Store::Done done);
};

}  // namespace metaadapt::storage

#endif  // METAADAPT_SERVER_STORAGE_JOB_TABLE_H_
