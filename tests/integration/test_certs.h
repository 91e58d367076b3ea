// Test certificates made at test time with Debian's openssl: CAs and
// certificates they sign, for a server (IP 127.0.0.1, DNS localhost) or a
// client. EC P-256 keys: quick to make.
#ifndef METAADAPT_TESTS_INTEGRATION_TEST_CERTS_H_
#define METAADAPT_TESTS_INTEGRATION_TEST_CERTS_H_

#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <memory>
#include <string>

#include <grpcpp/security/credentials.h>

#include "absl/strings/str_cat.h"
#include "client/lib/channel.h"
#include "tests/integration/integration_util.h"

namespace metaadapt::testing {

class TestCerts {
 public:
  explicit TestCerts(std::string dir) : dir_(std::move(dir)) {}

  std::string Path(const std::string& name) const { return dir_ + "/" + name; }

  // A self-signed CA: <name>.pem, <name>.key.
  bool MakeCa(const std::string& name) const {
    return Shell(absl::StrCat("openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -days 2",
                              " -subj /CN=metaadapt-test-", name, " -keyout ", Path(name + ".key"), " -out ",
                              Path(name + ".pem")));
  }
  // <name>.pem and <name>.key signed by `ca`, for a server or a client.
  bool MakeLeaf(const std::string& name, const std::string& ca, bool server) const {
    std::ofstream(Path(name + ".ext"))
        << (server ? "subjectAltName=IP:127.0.0.1,DNS:localhost\nextendedKeyUsage=serverAuth\n"
                   : "extendedKeyUsage=clientAuth\n");
    return Shell(absl::StrCat("openssl req -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -subj /CN=",
                              server ? "localhost" : name, " -keyout ", Path(name + ".key"), " -out ",
                              Path(name + ".csr"))) &&
           Shell(absl::StrCat("openssl x509 -req -days 2 -in ", Path(name + ".csr"), " -CA ", Path(ca + ".pem"),
                              " -CAkey ", Path(ca + ".key"), " -CAcreateserial -extfile ", Path(name + ".ext"),
                              " -out ", Path(name + ".pem")));
  }
  // Client credentials trusting `ca`, with the client certificate `cert`
  // (empty: none).
  std::shared_ptr<grpc::ChannelCredentials> Trusting(const std::string& ca, const std::string& cert = "") const {
    client::TlsClientFiles files;
    files.ca_path = Path(ca + ".pem");
    if (!cert.empty()) {
      files.cert_path = Path(cert + ".pem");
      files.key_path = Path(cert + ".key");
    }
    return client::ClientCredentials(files).value();
  }

 private:
  static bool Shell(const std::string& command) {
    return std::system((command + " >/dev/null 2>&1").c_str()) == 0;
  }
  const std::string dir_;
};

// `metaadapt-server token create --role=admin` on a database no server has
// open: the bearer string (stdout, trimmed), or what the command printed
// if it failed.
inline std::string MakeAdminToken(const std::string& db_path) {
  const std::string out = CommandOutput(
      absl::StrCat(METAADAPT_SERVER_BINARY, " token create --role=admin --name=test --db=", db_path, " 2>/dev/null"));
  const size_t end = out.find_last_not_of("\n");
  return end == std::string::npos ? out : out.substr(0, end + 1);
}

}  // namespace metaadapt::testing

#endif  // METAADAPT_TESTS_INTEGRATION_TEST_CERTS_H_
