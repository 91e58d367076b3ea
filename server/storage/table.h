// The base of the store's tables (jobs, policies, importance weights, world
// models, step states, labelled steps): each is a small class in storage/
// that turns typed values into SQL on the Store's connections, so that a
// schema change touches this folder only.
//
// Reads run on a pooled reader connection on the caller's thread; writes
// are queued to the Store's writer thread and commit in its batches
// (store.h). Thread safety: as the Store's, every method of a table is
// thread safe.
#ifndef METAADAPT_SERVER_STORAGE_TABLE_H_
#define METAADAPT_SERVER_STORAGE_TABLE_H_

#include <cstring>
#include <functional>
#include <future>
#include <memory>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/string_view.h"
#include "common/sqlite/sqlite.h"
#include "server/storage/store.h"

namespace metaadapt::storage {

class Table {
 protected:
  explicit Table(Store* store) : store_(store) {}

  absl::Status Read(const std::function<absl::Status(Database&)>& read) const {
    return store_->Read(read);
  }
  void Write(std::function<absl::Status(Database&)> apply, Store::Done done) const {
    store_->Write(std::move(apply), std::move(done));
  }
  // Queues the write and blocks until it has committed (or failed).
  absl::Status WriteAndWait(std::function<absl::Status(Database&)> apply) const {
    auto committed = std::make_shared<std::promise<absl::Status>>();
    std::future<absl::Status> result = committed->get_future();
    store_->Write(std::move(apply),
                  [committed](const absl::Status& status) { committed->set_value(status); });
    return result.get();
  }

  Store* const store_;
};

// Values <-> blobs of packed little-endian values (int64 keys, float32
// weights and states): the machine's layout, as every blob of the schema.
template <typename T>
absl::string_view AsBlob(const std::vector<T>& values) {
  return absl::string_view(reinterpret_cast<const char*>(values.data()), values.size() * sizeof(T));
}
// DATA_LOSS naming `what` if the blob is not a whole number of values (a
// file damaged or written by something else): never a silent truncation.
template <typename T>
absl::StatusOr<std::vector<T>> FromBlob(absl::string_view blob, absl::string_view what) {
  if (blob.size() % sizeof(T) != 0) {
    return absl::DataLossError(absl::StrCat(what, ": a blob of ", blob.size(), " bytes is not a whole number of ",
                                            sizeof(T), "-byte values"));
  }
  std::vector<T> values(blob.size() / sizeof(T));
  if (!values.empty()) std::memcpy(values.data(), blob.data(), values.size() * sizeof(T));
  return values;
}

}  // namespace metaadapt::storage

#endif  // METAADAPT_SERVER_STORAGE_TABLE_H_
