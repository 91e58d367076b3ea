// Short Eigen aliases for the learning core (in the spirit of Ceres'
// internal/eigen.h). Float32 throughout the fast path; double only in the
// reference implementation and the tests.
//
// Layout convention: matrices whose rows are samples are row-major, so that
// a sample is one contiguous row: S: N x d, row n is the state s_n.
#ifndef METAADAPT_COMMON_LEARNING_EIGEN_H_
#define METAADAPT_COMMON_LEARNING_EIGEN_H_

#include <cstdint>

#include <Eigen/Core>

namespace metaadapt::learning {

using MatrixRM = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
using VectorF = Eigen::VectorXf;
using VectorI = Eigen::Matrix<int32_t, Eigen::Dynamic, 1>;
using MatrixRMd = Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
using VectorD = Eigen::VectorXd;

using MatrixRMMap = Eigen::Map<MatrixRM>;
using ConstMatrixRMMap = Eigen::Map<const MatrixRM>;
using VectorFMap = Eigen::Map<VectorF>;
using ConstVectorFMap = Eigen::Map<const VectorF>;
using ConstVectorIMap = Eigen::Map<const VectorI>;

// Function arguments: accept a matrix, a Map or a block without copying.
// A ConstMatrixRef may have an outer stride != cols(); kernels honour it.
using ConstMatrixRef = Eigen::Ref<const MatrixRM>;
using ConstVectorRef = Eigen::Ref<const VectorF>;
using ConstVectorIRef = Eigen::Ref<const VectorI>;

}  // namespace metaadapt::learning

#endif  // METAADAPT_COMMON_LEARNING_EIGEN_H_
