#include "server/storage/job_table.h"

#include <memory>

#include "common/status.h"

namespace metaadapt::storage {

absl::StatusOr<std::vector<v1::Job>> JobTable::LoadAll() {
  std::vector<v1::Job> jobs;
  RETURN_IF_ERROR(Read([&](Database& db) -> absl::Status {
    ASSIGN_OR_RETURN(StatementLease q, db.Prepare("SELECT job FROM jobs ORDER BY create_time_ns"));
    while (true) {
      ASSIGN_OR_RETURN(bool row, q->Step());
      if (!row) break;
      const absl::string_view blob = q->ColumnBlob(0);
      if (!jobs.emplace_back().ParseFromArray(blob.data(), static_cast<int>(blob.size()))) {
        return absl::DataLossError("jobs table: a row does not parse as metaadapt.v1.Job");
      }
    }
    return absl::OkStatus();
  }));
  return jobs;
}

void JobTable::Put(const v1::Job& job, Store::Done done) {
  auto copy = std::make_shared<v1::Job>(job);
  Write(
      [copy](Database& db) -> absl::Status {
        ASSIGN_OR_RETURN(StatementLease q, db.Prepare(
            "INSERT INTO jobs(id, task, state, job, create_time_ns) VALUES(?1, ?2, ?3, ?4, ?5) "
            "ON CONFLICT(id) DO UPDATE SET state = ?3, job = ?4"));
        q->BindText(1, copy->job_id());
        q->BindText(2, copy->task());
        q->BindInt(3, copy->state());
        q->BindBlob(4, copy->SerializeAsString());
        q->BindInt(5, copy->create_time().seconds() * 1000000000LL + copy->create_time().nanos());
        return q->Run();
      },
      std::move(done));
}

}  // namespace metaadapt::storage
