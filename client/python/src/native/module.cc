// metaadapt._native: the client-side Agent (client/lib/agent.h) and the
// project's stable hash (common/hash.h), for the Python package. It links
// the model code alone (Eigen, OpenCV's core and imgproc, libprotobuf for
// the messages): no gRPC. Messages cross from Python as serialized bytes,
// so the Python and C++ protobuf runtimes never share objects.
//
// Errors: an absl::Status becomes the metaadapt.errors exception of its
// code (absl's codes are gRPC's), with its message.
//
// Thread safety: an Agent is not thread safe (agent.h); act() releases the
// GIL while V, M and C run, so other Python threads go on meanwhile, but
// one Agent must not be used from two threads at once.
#include <cstdint>
#include <memory>
#include <string>

#include <opencv2/core.hpp>
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include "absl/status/status.h"
#include "client/lib/agent.h"
#include "common/hash.h"
#include "common/thread_pool.h"
#include "metaadapt/v1/model.pb.h"
#include "metaadapt/v1/world_model.pb.h"

namespace py = pybind11;

namespace metaadapt::python {
namespace {

// Raises the metaadapt.errors exception of the status' code.
[[noreturn]] void Raise(const absl::Status& status) {
  py::object errors = py::module_::import("metaadapt.errors");
  py::object exception = errors.attr("error_from_code")(static_cast<int>(status.code()),
                                                        std::string(status.message()));
  PyErr_SetObject(reinterpret_cast<PyObject*>(Py_TYPE(exception.ptr())), exception.ptr());
  throw py::error_already_set();
}

// The Agent with the pool its V runs on (owned here: agent.h takes a pool
// it does not own).
class PyAgent {
 public:
  PyAgent(const py::bytes& world_model, const py::bytes& policy, int threads) {
    v1::WorldModel wm;
    v1::Policy p;
    if (!wm.ParseFromString(std::string(world_model))) {
      Raise(absl::InvalidArgumentError("world_model: not a serialized metaadapt.v1.WorldModel"));
    }
    if (!p.ParseFromString(std::string(policy))) {
      Raise(absl::InvalidArgumentError("policy: not a serialized metaadapt.v1.Policy"));
    }
    if (threads < 0) Raise(absl::InvalidArgumentError("threads: must be 0 or more"));
    if (threads > 1) pool_ = std::make_unique<ThreadPool>(threads, "metaadapt-agent");
    absl::StatusOr<std::unique_ptr<client::Agent>> agent =
        client::Agent::Create(wm, p, pool_.get());
    if (!agent.ok()) Raise(agent.status());
    agent_ = *std::move(agent);
    const v1::Preprocessing& pre = wm.preprocessing();
    frame_width_ = pre.frame_width();
    frame_height_ = pre.frame_height();
  }

  void Reset() { agent_->Reset(); }

  // frame: height x width x 3 uint8 (R, G, B), C-contiguous.
  int Act(const py::array_t<uint8_t, py::array::c_style>& frame) {
    if (frame.ndim() != 3 || frame.shape(2) != 3) {
      Raise(absl::InvalidArgumentError(
          "frame: must be a height x width x 3 uint8 array (RGB)"));
    }
    const cv::Mat rgb(static_cast<int>(frame.shape(0)), static_cast<int>(frame.shape(1)), CV_8UC3,
                      const_cast<uint8_t*>(frame.data()));
    absl::StatusOr<int> action;
    {
      py::gil_scoped_release release;
      action = agent_->Act(rgb);
    }
    if (!action.ok()) Raise(action.status());
    return *action;
  }

  void Observe(int executed) {
    const int actions = static_cast<int>(agent_->probabilities().cols());
    if (executed < 0 || executed >= actions) {
      Raise(absl::InvalidArgumentError(
          "executed_action: must lie in [0, " + std::to_string(actions) + ")"));
    }
    agent_->Observe(executed);
  }

  py::array_t<float> State() const {
    const auto& s = agent_->state();
    py::array_t<float> out(static_cast<py::ssize_t>(s.size()));
    std::copy(s.data(), s.data() + s.size(), out.mutable_data());
    return out;
  }

  py::array_t<float> Probabilities() const {
    const auto& p = agent_->probabilities();
    py::array_t<float> out(static_cast<py::ssize_t>(p.size()));
    std::copy(p.data(), p.data() + p.size(), out.mutable_data());
    return out;
  }

  int state_dim() const { return agent_->state_dim(); }
  int64_t world_model_version() const { return agent_->world_model_version(); }
  int64_t policy_version() const { return agent_->policy_version(); }
  int frame_width() const { return frame_width_; }
  int frame_height() const { return frame_height_; }

 private:
  std::unique_ptr<ThreadPool> pool_;  // before agent_: outlives it
  std::unique_ptr<client::Agent> agent_;
  int frame_width_ = 0;
  int frame_height_ = 0;
};

}  // namespace
}  // namespace metaadapt::python

PYBIND11_MODULE(_native, m) {
  using metaadapt::python::PyAgent;
  m.doc() = "The C++ model code of metaadapt: the V+M+C Agent and the stable hash.";
  py::class_<PyAgent>(m, "Agent")
      .def(py::init<const py::bytes&, const py::bytes&, int>(), py::arg("world_model"),
           py::arg("policy"), py::arg("threads") = 1,
           "From a serialized metaadapt.v1.WorldModel (parameters included) and Policy.")
      .def("reset", &PyAgent::Reset, "A new episode: M's state h = c = 0.")
      .def("act", &PyAgent::Act, py::arg("frame"),
           "The policy's action for the frame (H x W x 3 uint8 RGB, the world model's size).")
      .def("observe", &PyAgent::Observe, py::arg("executed_action"),
           "The action executed after the last act(): advances M with it.")
      .def_property_readonly("state", &PyAgent::State, "s_t of the last act() (float32).")
      .def_property_readonly("probabilities", &PyAgent::Probabilities,
                             "The policy's action probabilities at the last act().")
      .def_property_readonly("state_dim", &PyAgent::state_dim)
      .def_property_readonly("world_model_version", &PyAgent::world_model_version)
      .def_property_readonly("policy_version", &PyAgent::policy_version)
      .def_property_readonly("frame_width", &PyAgent::frame_width)
      .def_property_readonly("frame_height", &PyAgent::frame_height);
  m.def(
      "hash64", [](const py::bytes& data) {
        const std::string bytes = data;
        return metaadapt::Hash64(bytes);
      },
      py::arg("data"), "XXH64 (seed 0) of the bytes: the hash the server sends with a world model.");
}
