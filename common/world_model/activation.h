// Elementwise activations, fused into Conv2d, ConvTranspose2d and Dense (the
// layer applies it after the bias) or used on their own.
//
// Backward is written in terms of the activation's output y, which the
// layers keep: relu'(x) = [y > 0], sigmoid'(x) = y (1 - y),
// tanh'(x) = 1 - y^2.
#ifndef METAADAPT_COMMON_WORLD_MODEL_ACTIVATION_H_
#define METAADAPT_COMMON_WORLD_MODEL_ACTIVATION_H_

#include <cstdint>

#include "common/world_model/tensor.h"

namespace metaadapt::world_model {

enum class Activation { kNone, kRelu, kSigmoid, kTanh };

const char* ActivationName(Activation activation);

// y[i] = act(y[i]) for i < n, in place.
void ActivationForward(Activation activation, float* y, int64_t n);

// dz[i] = dy[i] * act'(x[i]) for i < n, from the output y = act(x).
// dz may alias dy.
void ActivationBackward(Activation activation, const float* y, const float* dy, float* dz,
                        int64_t n);

// Whole-matrix forms (any outer strides): y = act(y); dz = dy .* act'(.)
// with y, dy, dz of one shape.
void ActivationForward(Activation activation, MatrixRef y);
void ActivationBackward(Activation activation, const ConstMatrixRef& y, const ConstMatrixRef& dy,
                        MatrixRef dz);

}  // namespace metaadapt::world_model

#endif  // METAADAPT_COMMON_WORLD_MODEL_ACTIVATION_H_
