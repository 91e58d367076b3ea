// TLS on the server's port (--tls_cert, --tls_key, optionally
// --tls_client_ca for mutual TLS), with the certificate and key reloaded
// on SIGHUP without dropping open streams.
//
// gRPC's FileWatcherCertificateProvider reads its files again every second.
// It watches staged copies (in "<db>.tls/", mode 0700: the key and the
// chain in one file, swapped by one rename), not the operator's
// files: those are checked and copied there only at start and on Reload(),
// so that a half-written certificate is never picked up and a change takes
// effect when the operator says so (SIGHUP), as with nginx or sshd.
// Connections made after a reload use the new pair; open ones keep theirs.
//
// Thread safety: Reload() may run on any thread (the signal thread);
// credentials() is thread safe (gRPC's).
#ifndef METAADAPT_SERVER_SECURITY_TLS_H_
#define METAADAPT_SERVER_SECURITY_TLS_H_

#include <memory>
#include <string>

#include <grpcpp/security/server_credentials.h>
#include <grpcpp/security/tls_certificate_provider.h>

#include "absl/status/statusor.h"
#include "absl/synchronization/mutex.h"

namespace metaadapt::security {

struct TlsFiles {
  std::string cert_path;       // PEM certificate chain, the server's first
  std::string key_path;        // PEM private key of the first certificate
  std::string client_ca_path;  // PEM CA bundle; set: clients must present a certificate it signed
};

class TlsServer {
 public:
  // Checks the files (INVALID_ARGUMENT naming --tls_cert, --tls_key or
  // --tls_client_ca and the reason) and stages them in staging_dir.
  static absl::StatusOr<std::unique_ptr<TlsServer>> Create(const TlsFiles& files,
                                                           const std::string& staging_dir);

  std::shared_ptr<grpc::ServerCredentials> credentials() const { return credentials_; }

  // Reads the files again; if they are valid, stages them (gRPC picks them
  // up within about a second). If not, keeps the pair in use and returns
  // the reason.
  absl::Status Reload() ABSL_LOCKS_EXCLUDED(mu_);

  // How many reloads have been staged (for logs and tests).
  int reloads() const ABSL_LOCKS_EXCLUDED(mu_);

 private:
  TlsServer(TlsFiles files, std::string staging_dir)
      : files_(std::move(files)), staging_dir_(std::move(staging_dir)) {}
  absl::Status Stage() ABSL_EXCLUSIVE_LOCKS_REQUIRED(mu_);

  const TlsFiles files_;
  const std::string staging_dir_;
  mutable absl::Mutex mu_;  // one reload at a time
  int reloads_ ABSL_GUARDED_BY(mu_) = 0;
  std::shared_ptr<grpc::experimental::FileWatcherCertificateProvider> provider_;
  std::shared_ptr<grpc::ServerCredentials> credentials_;
};

}  // namespace metaadapt::security

#endif  // METAADAPT_SERVER_SECURITY_TLS_H_
