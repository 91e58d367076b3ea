// Fuzz target: the Record sequencer (server/service/record_session.h) fed
// arbitrary message sequences, as a hostile or broken client could send
// them, against a real Store on a temporary SQLite file. Each input is one
// stream: starts, steps and step batches, overrides, ends and queries over
// four episode ids that persist across inputs (so resumes, resends and
// conflicts with earlier streams are reached), stopping at the first
// refusal as the server does. Checked after the stream's writes commit:
// every ack counts no more than the database holds, an acked end is
// stored, and every episode's stored steps are 0, 1, 2, ... without a gap.
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <future>
#include <map>
#include <memory>
#include <string>

#include "absl/synchronization/mutex.h"
#include "server/service/episode_registry.h"
#include "server/service/record_session.h"
#include "server/storage/store.h"
#include "tests/fuzz/fuzz_input.h"

namespace {

using metaadapt::fuzz::FuzzInput;
namespace v1 = metaadapt::v1;
namespace storage = metaadapt::storage;
namespace service = metaadapt::service;

[[noreturn]] void Fail(const std::string& what) { metaadapt::fuzz::Fail("record_session_fuzz", what); }

class LastAcks : public service::RecordSession::Sink {
 public:
  void OnAck(const v1::RecordAck& ack) override {
    absl::MutexLock lock(&mu_);
    acks_[ack.episode_id()] = ack;
  }
  void OnFailed(const absl::Status&) override {}
  void OnProgress() override {}
  std::map<std::string, v1::RecordAck> acks() {
    absl::MutexLock lock(&mu_);
    return acks_;
  }

 private:
  absl::Mutex mu_;
  std::map<std::string, v1::RecordAck> acks_;
};

// A Store with tasks "t" (TRAIN, 5 actions) and "u" (TEST, 3), on a fresh
// file every 256 inputs so that it stays small.
struct World {
  std::string dir;
  std::unique_ptr<storage::Store> store;
  std::unique_ptr<service::EpisodeRegistry> registry;
  int inputs = 0;

  void Reset() {
    registry.reset();
    store.reset();
    if (!dir.empty()) std::filesystem::remove_all(dir);
    char pattern[] = "/tmp/metaadapt-fuzz-XXXXXX";
    if (::mkdtemp(pattern) == nullptr) Fail("mkdtemp");
    dir = pattern;
    storage::StoreOptions options;
    options.path = dir + "/db.sqlite";
    absl::StatusOr<std::unique_ptr<storage::Store>> opened = storage::Store::Open(options);
    if (!opened.ok()) Fail(std::string(opened.status().message()));
    store = *std::move(opened);
    registry = std::make_unique<service::EpisodeRegistry>(store.get());
    for (const auto& [name, split, actions] :
         {std::tuple<const char*, v1::Split, int>{"t", v1::SPLIT_TRAIN, 5}, {"u", v1::SPLIT_TEST, 3}}) {
      v1::Task task;
      task.set_name(name);
      task.set_split(split);
      task.set_action_count(actions);
      std::promise<absl::Status> done;
      store->CreateTask(task, [&](absl::StatusOr<v1::Task> t) { done.set_value(t.status()); });
      if (!done.get_future().get().ok()) Fail("CreateTask");
    }
  }
};

World& TheWorld() {
  static World* world = [] {
    auto* w = new World;
    w->Reset();
    std::atexit([] { std::filesystem::remove_all(TheWorld().dir); });
    return w;
  }();
  return *world;
}

std::string EpisodeId(FuzzInput& in) { return "e" + std::to_string(in.Byte() % 4); }

void FillStep(FuzzInput& in, const std::string& id, v1::Step* step) {
  step->set_episode_id(id);
  step->set_index(in.Int(-2, 40));
  step->set_timestamp_ns(in.Int(-1, 1000));
  if (in.Byte() % 4 == 0) {
    // A raw frame, 1 to 3 pixels a side, sometimes of the wrong length.
    v1::EncodedImage* image = step->mutable_observation()->mutable_image();
    image->set_encoding(v1::IMAGE_ENCODING_RAW_RGB8);
    image->set_width(static_cast<int32_t>(in.Int(0, 3)));
    image->set_height(static_cast<int32_t>(in.Int(0, 3)));
    image->set_data(in.Bytes(30));
  } else if (in.Byte() % 8 != 0) {
    const int dim = static_cast<int>(in.Int(0, 5));
    for (int i = 0; i < dim; ++i) {
      step->mutable_observation()->mutable_features()->add_values(in.Bool() ? in.Float() : static_cast<float>(i));
    }
  }
  if (in.Bool()) step->set_expert_action(static_cast<int32_t>(in.Int(-1, 6)));
  if (in.Bool()) step->set_agent_action(static_cast<int32_t>(in.Int(-1, 6)));
  step->set_expert_in_control(in.Bool());
}

v1::RecordRequest NextRequest(FuzzInput& in) {
  v1::RecordRequest r;
  switch (in.Byte() % 7) {
    case 0: {
      v1::EpisodeStart* s = r.mutable_start();
      s->set_episode_id(EpisodeId(in));
      const uint8_t task = in.Byte() % 4;
      s->set_task(task == 0 ? "t" : task == 1 ? "u" : task == 2 ? "missing" : in.Bytes(6));
      s->set_trial(static_cast<int32_t>(in.Int(-1, 2)));
      s->set_source(static_cast<v1::Source>(in.Byte() % 5));
      s->set_policy_version(in.Int(-1, 2));
      if (in.Bool()) (*s->mutable_labels())[in.Bytes(4)] = in.Bytes(4);
      break;
    }
    case 1: FillStep(in, EpisodeId(in), r.mutable_step()); break;
    case 2: {
      const std::string id = EpisodeId(in);
      const int n = static_cast<int>(in.Int(0, 4));
      for (int i = 0; i < n; ++i) FillStep(in, in.Bool() ? id : EpisodeId(in), r.mutable_steps()->add_steps());
      break;
    }
    case 3: {
      v1::OverrideEvent* o = r.mutable_override_event();
      o->set_episode_id(EpisodeId(in));
      o->set_step_index(in.Int(-1, 40));
      o->set_kind(static_cast<v1::OverrideEvent::Kind>(in.Byte() % 4));
      o->set_reason(in.Bytes(300));
      break;
    }
    case 4:
      r.mutable_end()->set_episode_id(EpisodeId(in));
      r.mutable_end()->set_step_count(in.Int(-1, 40));
      break;
    case 5: r.mutable_query()->set_episode_id(EpisodeId(in)); break;
    default: break;  // no kind set
  }
  return r;
}

void CheckStored(storage::Store& store, const std::map<std::string, v1::RecordAck>& acks) {
  for (const auto& [id, ack] : acks) {
    absl::StatusOr<v1::Episode> e = store.GetEpisode(id);
    if (!e.ok()) {
      if (ack.known() || ack.committed_steps() > 0) Fail("an acked episode is not stored: " + id);
      continue;
    }
    if (ack.committed_steps() > e->step_count()) Fail("an ack counts more steps than are stored: " + id);
    if (ack.committed_overrides() > e->override_count()) Fail("an ack counts more overrides than stored: " + id);
    if (ack.ended() && !e->ended()) Fail("an acked end is not stored: " + id);
    absl::StatusOr<std::vector<v1::Step>> steps = store.ReadSteps(id, 0, 0, /*skip_observations=*/true, 1 << 20);
    if (!steps.ok()) Fail("ReadSteps: " + std::string(steps.status().message()));
    for (size_t i = 0; i < steps->size(); ++i) {
      if ((*steps)[i].index() != static_cast<int64_t>(i)) Fail("a gap in the stored steps of " + id);
    }
  }
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  World& world = TheWorld();
  if (++world.inputs % 256 == 0) world.Reset();
  FuzzInput in(data, size);
  LastAcks sink;
  auto session = std::make_shared<service::RecordSession>(world.store.get(), world.registry.get(), nullptr,
                                                          service::RecordLimits{});
  session->SetSink(&sink);
  for (int i = 0; i < 64 && !in.empty(); ++i) {
    if (!session->Handle(NextRequest(in)).ok()) break;  // the stream ends at a refusal
  }
  std::promise<void> flushed;
  world.store->AfterQueuedWrites([&](const absl::Status&) { flushed.set_value(); });
  flushed.get_future().wait();
  session->Close();
  session->SetSink(nullptr);
  CheckStored(*world.store, sink.acks());
  return 0;
}
