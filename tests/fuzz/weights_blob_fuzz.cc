// Fuzz target: the importance weights as read back from SQLite
// (DecodeImportanceWeights, server/storage/policy_table.h): five blobs and
// a sharing value, as a damaged or foreign file could hold them. Checked:
// a decoded record is consistent (a logit per key, a logit and a weight
// per row, all finite, weights in [0, 1], a known sharing), and every
// refusal is DATA_LOSS.
#include <cmath>
#include <cstdio>
#include <cstdlib>

#include "server/storage/policy_table.h"
#include "tests/fuzz/fuzz_input.h"

namespace {

[[noreturn]] void Fail(const std::string& what) { metaadapt::fuzz::Fail("weights_blob_fuzz", what); }

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  metaadapt::fuzz::FuzzInput in(data, size);
  const int64_t sharing = in.Int(-1, 5);
  const std::string logit_keys = in.Bytes(512), logits = in.Bytes(256), row_keys = in.Bytes(512),
                    row_logits = in.Bytes(256), row_weights = in.Rest();
  metaadapt::storage::ImportanceWeightsColumns columns;
  columns.sharing = sharing;
  columns.logit_keys = logit_keys;
  columns.logits = logits;
  columns.row_keys = row_keys;
  columns.row_logits = row_logits;
  columns.row_weights = row_weights;
  const absl::StatusOr<metaadapt::storage::ImportanceWeightsRecord> w =
      metaadapt::storage::DecodeImportanceWeights("fuzz", columns);
  if (!w.ok()) {
    if (!absl::IsDataLoss(w.status())) Fail("a refusal that is not DATA_LOSS");
    return 0;
  }
  if (w->logits.size() != w->logit_keys.size() || w->row_logits.size() != w->row_keys.size() ||
      w->row_weights.size() != w->row_keys.size()) {
    Fail("lengths disagree");
  }
  if (w->logit_keys.size() * 8 != logit_keys.size() || w->row_weights.size() * 4 != row_weights.size()) {
    Fail("a blob was not decoded whole");
  }
  for (float p : w->logits) {
    if (!std::isfinite(p)) Fail("a logit is not finite");
  }
  for (float p : w->row_weights) {
    if (!(p >= 0.0f && p <= 1.0f)) Fail("a weight outside [0, 1]");
  }
  if (w->sharing == metaadapt::v1::WEIGHT_SHARING_UNSPECIFIED || !metaadapt::v1::WeightSharing_IsValid(w->sharing)) {
    Fail("an unknown sharing value");
  }
  return 0;
}
