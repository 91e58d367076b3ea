// Fuzz target: the world-model loader (WorldModel::FromProto,
// common/world_model/world_model.h), which every client runs on what
// GetWorldModel sends and the server on what its database holds. Two
// modes, by the first byte: the rest parsed as a serialized
// metaadapt.v1.WorldModel; or a small valid model with mutations read from
// the input (architecture fields, preprocessing, state kind, tensors
// renamed, cut short or grown). Checked: FromProto either refuses with
// INVALID_ARGUMENT or gives a model with a positive state size whose
// ToProto loads again.
#include <cstdio>
#include <cstdlib>
#include <optional>
#include <random>

#include "common/world_model/world_model.h"
#include "tests/fuzz/fuzz_input.h"
#include "tests/world_model/model_testing.h"

namespace {

using metaadapt::fuzz::FuzzInput;
namespace v1 = metaadapt::v1;
namespace wm = metaadapt::world_model;

[[noreturn]] void Fail(const std::string& what) { metaadapt::fuzz::Fail("world_model_fuzz", what); }

// 3 x 16 x 16 frames, encoder 4, 8 channels, latent 3, an LSTM of 7: a
// valid model of a few thousand parameters (tests/world_model's MicroVae).
const v1::WorldModel& SmallModel() {
  static const v1::WorldModel* model = [] {
    const wm::VaeArchitecture vae = wm::MicroVae();
    const wm::MdnRnnArchitecture mdn{vae.latent, 5, 7, 2};
    absl::StatusOr<wm::WorldModel> created = wm::WorldModel::Create(vae, mdn, wm::DefaultPreprocessing(16, 16));
    if (!created.ok()) Fail("the small model does not build");
    std::mt19937 rng(1);
    created->Initialize(rng);
    auto* out = new v1::WorldModel;
    created->ToProto(out);
    return out;
  }();
  return *model;
}

void Mutate(FuzzInput& in, v1::WorldModel& m) {
  const int count = static_cast<int>(in.Int(0, 8));
  for (int i = 0; i < count && !in.empty(); ++i) {
    const int32_t value = static_cast<int32_t>(in.Int(-3, 70));
    switch (in.Byte() % 14) {
      case 0: m.mutable_vae()->set_input_channels(value); break;
      case 1: m.mutable_vae()->set_input_height(value); break;
      case 2: m.mutable_vae()->set_input_width(value); break;
      case 3: m.mutable_vae()->set_latent(value); break;
      case 4: m.mutable_vae()->set_encoder_kernel(value); break;
      case 5: m.mutable_vae()->set_decoder_dense(value); break;
      case 6:
        if (m.vae().encoder_channels_size() > 0) m.mutable_vae()->set_encoder_channels(0, value);
        break;
      case 7: m.mutable_vae()->add_decoder_kernels(value); break;
      case 8: m.mutable_mdn_rnn()->set_hidden(value); break;
      case 9: m.mutable_mdn_rnn()->set_components(value); break;
      case 10: m.set_state_kind(static_cast<v1::StateKind>(in.Byte() % 4)); break;
      case 11: m.mutable_preprocessing()->set_crop_top_rows(value); break;
      case 12:
        if (m.parameters_size() > 0) {
          v1::ParameterTensor* t = m.mutable_parameters(static_cast<int>(in.Int(0, m.parameters_size() - 1)));
          t->mutable_values()->Resize(static_cast<int>(in.Int(0, t->values_size() + 2)), in.Float());
        }
        break;
      case 13:
        if (m.parameters_size() > 0) {
          m.mutable_parameters(static_cast<int>(in.Int(0, m.parameters_size() - 1)))->set_name(in.Bytes(12));
        }
        break;
    }
  }
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  FuzzInput in(data, size);
  v1::WorldModel message;
  if (in.Byte() % 2 == 0) {
    const std::string bytes = in.Rest();
    if (!message.ParseFromString(bytes)) return 0;
  } else {
    message = SmallModel();
    Mutate(in, message);
  }
  absl::StatusOr<wm::WorldModel> model = wm::WorldModel::FromProto(message);
  if (!model.ok()) {
    if (!absl::IsInvalidArgument(model.status())) Fail("a refusal that is not INVALID_ARGUMENT");
    return 0;
  }
  if (model->state_dim() <= 0) Fail("a loaded model with no state");
  v1::WorldModel again;
  model->ToProto(&again);
  if (!wm::WorldModel::FromProto(again).ok()) Fail("a loaded model's ToProto does not load");
  return 0;
}
