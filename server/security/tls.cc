#include "server/security/tls.h"

#include <sys/stat.h>

#include <cstdio>
#include <filesystem>
#include <fstream>
#include <sstream>

#include <openssl/bio.h>
#include <openssl/err.h>
#include <openssl/pem.h>
#include <openssl/x509.h>

#include <grpcpp/security/tls_credentials_options.h>

#include "absl/strings/str_cat.h"
#include "common/status.h"

namespace metaadapt::security {
namespace {

// gRPC's watcher reads the staged files again this often.
constexpr unsigned kRefreshSeconds = 1;

absl::StatusOr<std::string> ReadFile(const std::string& path, const char* flag) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return absl::InvalidArgumentError(absl::StrCat(flag, ": cannot read '", path, "'"));
  std::stringstream bytes;
  bytes << in.rdbuf();
  return bytes.str();
}

std::string OpenSslError() {
  const unsigned long code = ERR_get_error();
  ERR_clear_error();
  if (code == 0) return "no PEM data";
  char text[256];
  ERR_error_string_n(code, text, sizeof(text));
  return text;
}

// The PEM texts parse, the key is the first certificate's, and the CA
// bundle (if any) holds at least one certificate.
absl::Status Check(const std::string& cert, const std::string& key, const std::string* client_ca) {
  std::unique_ptr<BIO, decltype(&BIO_free)> cert_bio(BIO_new_mem_buf(cert.data(), static_cast<int>(cert.size())),
                                                     &BIO_free);
  std::unique_ptr<X509, decltype(&X509_free)> x509(PEM_read_bio_X509(cert_bio.get(), nullptr, nullptr, nullptr),
                                                   &X509_free);
  if (x509 == nullptr) return absl::InvalidArgumentError(absl::StrCat("--tls_cert: not a PEM certificate (", OpenSslError(), ")"));
  std::unique_ptr<BIO, decltype(&BIO_free)> key_bio(BIO_new_mem_buf(key.data(), static_cast<int>(key.size())),
                                                    &BIO_free);
  std::unique_ptr<EVP_PKEY, decltype(&EVP_PKEY_free)> pkey(
      PEM_read_bio_PrivateKey(key_bio.get(), nullptr, nullptr, nullptr), &EVP_PKEY_free);
  if (pkey == nullptr) return absl::InvalidArgumentError(absl::StrCat("--tls_key: not a PEM private key (", OpenSslError(), ")"));
  if (X509_check_private_key(x509.get(), pkey.get()) != 1) {
    ERR_clear_error();
    return absl::InvalidArgumentError("--tls_key: is not the key of the first certificate in --tls_cert");
  }
  if (client_ca != nullptr) {
    std::unique_ptr<BIO, decltype(&BIO_free)> ca_bio(
        BIO_new_mem_buf(client_ca->data(), static_cast<int>(client_ca->size())), &BIO_free);
    std::unique_ptr<X509, decltype(&X509_free)> ca(PEM_read_bio_X509(ca_bio.get(), nullptr, nullptr, nullptr),
                                                   &X509_free);
    if (ca == nullptr) {
      return absl::InvalidArgumentError(absl::StrCat("--tls_client_ca: no PEM certificate (", OpenSslError(), ")"));
    }
  }
  return absl::OkStatus();
}

// Writes `bytes` to `path` atomically (a new file renamed over the old), so
// that the watcher never reads half a file.
absl::Status WriteAtomically(const std::string& path, const std::string& bytes) {
  const std::string tmp = path + ".new";
  {
    std::ofstream out(tmp, std::ios::binary | std::ios::trunc);
    out.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
    if (!out) return absl::UnavailableError(absl::StrCat("cannot write '", tmp, "'"));
  }
  ::chmod(tmp.c_str(), 0600);
  if (std::rename(tmp.c_str(), path.c_str()) != 0) {
    return absl::UnavailableError(absl::StrCat("cannot rename '", tmp, "' to '", path, "'"));
  }
  return absl::OkStatus();
}

}  // namespace

absl::StatusOr<std::unique_ptr<TlsServer>> TlsServer::Create(const TlsFiles& files,
                                                             const std::string& staging_dir) {
  std::unique_ptr<TlsServer> tls(new TlsServer(files, staging_dir));
  std::error_code error;
  std::filesystem::create_directories(staging_dir, error);
  if (error) {
    return absl::UnavailableError(absl::StrCat("TLS staging folder '", staging_dir, "': ", error.message()));
  }
  ::chmod(staging_dir.c_str(), 0700);
  {
    absl::MutexLock lock(&tls->mu_);
    RETURN_IF_ERROR(tls->Stage());
    tls->reloads_ = 0;
  }
  const bool mutual = !files.client_ca_path.empty();
  // Key and certificate chain in one file, named as both: one rename swaps
  // the pair, so the watcher never reads a new key with an old certificate
  // (PEM readers skip the blocks of the other kind).
  const std::string identity = staging_dir + "/identity.pem";
  tls->provider_ = std::make_shared<grpc::experimental::FileWatcherCertificateProvider>(
      identity, identity, mutual ? staging_dir + "/client_ca.pem" : "", kRefreshSeconds);
  grpc::experimental::TlsServerCredentialsOptions options(tls->provider_);
  options.watch_identity_key_cert_pairs();
  if (mutual) {
    options.watch_root_certs();
    options.set_cert_request_type(GRPC_SSL_REQUEST_AND_REQUIRE_CLIENT_CERTIFICATE_AND_VERIFY);
  } else {
    options.set_cert_request_type(GRPC_SSL_DONT_REQUEST_CLIENT_CERTIFICATE);
  }
  tls->credentials_ = grpc::experimental::TlsServerCredentials(options);
  if (tls->credentials_ == nullptr) return absl::InternalError("TLS: gRPC refused the credentials");
  return tls;
}

absl::Status TlsServer::Stage() {
  ASSIGN_OR_RETURN(const std::string cert, ReadFile(files_.cert_path, "--tls_cert"));
  ASSIGN_OR_RETURN(const std::string key, ReadFile(files_.key_path, "--tls_key"));
  std::string client_ca;
  if (!files_.client_ca_path.empty()) {
    ASSIGN_OR_RETURN(client_ca, ReadFile(files_.client_ca_path, "--tls_client_ca"));
  }
  RETURN_IF_ERROR(Check(cert, key, files_.client_ca_path.empty() ? nullptr : &client_ca));
  if (!files_.client_ca_path.empty()) RETURN_IF_ERROR(WriteAtomically(staging_dir_ + "/client_ca.pem", client_ca));
  std::string identity = key;
  if (!identity.empty() && identity.back() != '\n') identity += '\n';
  identity += cert;
  RETURN_IF_ERROR(WriteAtomically(staging_dir_ + "/identity.pem", identity));
  ++reloads_;
  return absl::OkStatus();
}

absl::Status TlsServer::Reload() {
  absl::MutexLock lock(&mu_);
  return Stage();
}

int TlsServer::reloads() const {
  absl::MutexLock lock(&mu_);
  return reloads_;
}

}  // namespace metaadapt::security
