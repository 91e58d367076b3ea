// Small file helpers for tests.
#ifndef METAADAPT_TESTS_TESTING_FILES_H_
#define METAADAPT_TESTS_TESTING_FILES_H_

#include <fstream>
#include <sstream>
#include <string>

namespace metaadapt::testing {

// The whole file, bytes as they are; empty if it cannot be read.
inline std::string ReadFile(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  std::stringstream s;
  s << in.rdbuf();
  return s.str();
}

}  // namespace metaadapt::testing

#endif  // METAADAPT_TESTS_TESTING_FILES_H_
