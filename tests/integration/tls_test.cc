// TLS on the real server: certificates made at test time with Debian's
// openssl (a test CA, another CA, server and client certificates), then the
// binary served with --tls_cert/--tls_key (and --tls_client_ca), clients
// that trust it or not, with and without their own certificates, and a
// certificate swapped on SIGHUP while a stream stays open.
#include <csignal>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <sstream>
#include <thread>

#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <grpcpp/grpcpp.h>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "client/lib/channel.h"
#include "metaadapt/v1/demonstration.grpc.pb.h"
#include "metaadapt/v1/model.grpc.pb.h"
#include "tests/integration/integration_util.h"
#include "tests/integration/test_certs.h"
#include "tests/testing/server_process.h"
#include "tests/testing/status_matchers.h"

namespace metaadapt::testing {
namespace {

using ::testing::HasSubstr;

class TlsTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = MakeTempDir("metaadapt-tls");
    ASSERT_FALSE(dir_.empty());
    certs_ = std::make_unique<TestCerts>(dir_);
    ASSERT_TRUE(MakeCa("ca")) << "openssl (Debian: openssl) is needed";
    ASSERT_TRUE(MakeCa("other-ca"));
    ASSERT_TRUE(MakeLeaf("server", "ca", true));
    ASSERT_TRUE(MakeLeaf("server2", "other-ca", true));
    ASSERT_TRUE(MakeLeaf("client", "ca", false));
    ASSERT_TRUE(MakeLeaf("stranger", "other-ca", false));
  }
  void TearDown() override {
    server_.reset();
    std::filesystem::remove_all(dir_);
  }

  std::string Path(const std::string& name) const { return certs_->Path(name); }
  bool MakeCa(const std::string& name) { return certs_->MakeCa(name); }
  bool MakeLeaf(const std::string& name, const std::string& ca, bool server) {
    return certs_->MakeLeaf(name, ca, server);
  }
  std::shared_ptr<grpc::ChannelCredentials> Trusting(const std::string& ca, const std::string& cert = "") {
    return certs_->Trusting(ca, cert);
  }

  void StartServer(std::vector<std::string> flags, std::shared_ptr<grpc::ChannelCredentials> ready) {
    // TLS servers require tokens (auth_test.cc covers them): one admin
    // token, made on the database before the server starts.
    token_ = MakeAdminToken(Path("db.sqlite"));
    ASSERT_TRUE(absl::StartsWith(token_, "mta_")) << token_;
    server_ = std::make_unique<ServerProcess>(METAADAPT_SERVER_BINARY, Path("db.sqlite"), std::move(flags));
    server_->set_credentials(std::move(ready));
    ASSERT_OK(server_->Start());
  }

  // One GetServerInfo on a fresh connection (no subchannel shared with an
  // earlier channel).
  grpc::Status Call(std::shared_ptr<grpc::ChannelCredentials> credentials) {
    grpc::ChannelArguments args;
    args.SetInt(GRPC_ARG_USE_LOCAL_SUBCHANNEL_POOL, 1);
    client::ChannelOptions options;
    options.credentials = credentials;
    options.token = token_;
    auto stub = v1::DemonstrationService::NewStub(client::MakeChannel(server_->address(), options, args));
    grpc::ClientContext context;
    context.set_deadline(In(5));
    v1::ServerInfo info;
    return stub->GetServerInfo(&context, v1::GetServerInfoRequest(), &info);
  }

  std::string dir_;
  std::unique_ptr<TestCerts> certs_;
  std::unique_ptr<ServerProcess> server_;
  std::string token_;
};

TEST_F(TlsTest, TlsServesOnlyClientsThatTrustItsCertificate) {
  StartServer({"--tls_cert=" + Path("server.pem"), "--tls_key=" + Path("server.key")}, Trusting("ca"));
  EXPECT_THAT(server_->ReadLog(), HasSubstr(", TLS, db"));
  EXPECT_OK(Call(Trusting("ca")));
  EXPECT_EQ(Call(grpc::InsecureChannelCredentials()).error_code(), grpc::StatusCode::UNAVAILABLE)
      << "plaintext to a TLS port";
  EXPECT_EQ(Call(Trusting("other-ca")).error_code(), grpc::StatusCode::UNAVAILABLE)
      << "a client that does not trust the server's CA";
}

TEST_F(TlsTest, MutualTlsRefusesClientsWithoutACertificateFromItsCa) {
  StartServer({"--tls_cert=" + Path("server.pem"), "--tls_key=" + Path("server.key"),
               "--tls_client_ca=" + Path("ca.pem")},
              Trusting("ca", "client"));
  EXPECT_THAT(server_->ReadLog(), HasSubstr(", mutual TLS, db"));
  EXPECT_OK(Call(Trusting("ca", "client")));
  EXPECT_EQ(Call(Trusting("ca")).error_code(), grpc::StatusCode::UNAVAILABLE) << "no client certificate";
  EXPECT_EQ(Call(Trusting("ca", "stranger")).error_code(), grpc::StatusCode::UNAVAILABLE)
      << "a client certificate from another CA";
}

TEST_F(TlsTest, AKeyThatIsNotTheCertificatesIsRefusedAtStartNamingTheFlag) {
  ServerProcess server(METAADAPT_SERVER_BINARY, Path("db.sqlite"),
                       {"--tls_cert=" + Path("server.pem"), "--tls_key=" + Path("client.key")});
  ASSERT_FALSE(server.Start().ok());
  EXPECT_EQ(server.exit_status(), 1);
  EXPECT_THAT(server.ReadLog(), HasSubstr("metaadapt-server: --tls_key: is not the key of the first certificate"));
  ServerProcess missing(METAADAPT_SERVER_BINARY, Path("db2.sqlite"),
                        {"--tls_cert=" + Path("nope.pem"), "--tls_key=" + Path("server.key")});
  ASSERT_FALSE(missing.Start().ok());
  EXPECT_THAT(missing.ReadLog(), HasSubstr("--tls_cert: cannot read"));
}

// The operator replaces the certificate and key and sends SIGHUP: new
// connections get the new certificate, the open stream stays, and a bad
// file on a later SIGHUP keeps the certificate in use.
TEST_F(TlsTest, SighupSwapsTheCertificateWithoutDroppingAnOpenStream) {
  std::filesystem::copy_file(Path("server.pem"), Path("live.pem"));
  std::filesystem::copy_file(Path("server.key"), Path("live.key"));
  StartServer({"--tls_cert=" + Path("live.pem"), "--tls_key=" + Path("live.key")}, Trusting("ca"));

  // An open stream on the old certificate: WatchPolicy waits for a version.
  client::ChannelOptions watch_options;
  watch_options.credentials = Trusting("ca");
  watch_options.token = token_;
  auto channel = client::MakeChannel(server_->address(), watch_options);
  auto models = v1::ModelService::NewStub(channel);
  grpc::ClientContext watch_context;
  v1::WatchPolicyRequest watch;
  auto watcher = models->WatchPolicy(&watch_context, watch);
  ASSERT_TRUE(channel->WaitForConnected(In(10)));

  std::filesystem::copy_file(Path("server2.pem"), Path("live.pem"), std::filesystem::copy_options::overwrite_existing);
  std::filesystem::copy_file(Path("server2.key"), Path("live.key"), std::filesystem::copy_options::overwrite_existing);
  server_->Signal(SIGHUP);
  bool swapped = false;
  for (int i = 0; i < 100 && !swapped; ++i) {  // bounded: 20 s
    swapped = Call(Trusting("other-ca")).ok();
    if (!swapped) std::this_thread::sleep_for(std::chrono::milliseconds(200));
  }
  ASSERT_TRUE(swapped) << server_->ReadLog();
  EXPECT_EQ(Call(Trusting("ca")).error_code(), grpc::StatusCode::UNAVAILABLE) << "the old certificate is gone";
  EXPECT_THAT(server_->ReadLog(), HasSubstr("SIGHUP: TLS certificate and key reloaded"));

  // A half-written certificate: refused, the new pair stays in use.
  std::ofstream(Path("live.pem"), std::ios::trunc) << "-----BEGIN CERTIFICATE-----\nnot base64\n";
  server_->Signal(SIGHUP);
  for (int i = 0; i < 100 && server_->ReadLog().find("TLS not reloaded") == std::string::npos; ++i) {
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
  }
  EXPECT_THAT(server_->ReadLog(), HasSubstr("SIGHUP: TLS not reloaded, the certificate in use stays: "));
  std::this_thread::sleep_for(std::chrono::milliseconds(1500));  // past a watcher refresh
  EXPECT_OK(Call(Trusting("other-ca")));

  // The stream opened before both reloads is still open: only our cancel
  // ends it.
  std::thread cancel([&] {
    std::this_thread::sleep_for(std::chrono::milliseconds(300));
    watch_context.TryCancel();
  });
  v1::Policy policy;
  EXPECT_FALSE(watcher->Read(&policy));
  cancel.join();
  EXPECT_EQ(watcher->Finish().error_code(), grpc::StatusCode::CANCELLED);
}

// metaadapt-ctl takes --tls_ca (and --tls_cert, --tls_key) and talks TLS;
// without them it cannot reach a TLS port.
TEST_F(TlsTest, TheCtlToolSpeaksTlsWithItsFlags) {
  StartServer({"--tls_cert=" + Path("server.pem"), "--tls_key=" + Path("server.key"),
               "--tls_client_ca=" + Path("ca.pem")},
              Trusting("ca", "client"));
  auto run = [&](const std::string& flags) {
    return CommandOutput(absl::StrCat("{ METAADAPT_TOKEN=", token_, " ", METAADAPT_CTL_BINARY, " tasks --server=",
                                      server_->address(), " ", flags, " 2>&1; echo exit=$?; }"));
  };
  EXPECT_THAT(run(absl::StrCat("--tls_ca=", Path("ca.pem"), " --tls_cert=", Path("client.pem"),
                               " --tls_key=", Path("client.key"))),
              HasSubstr("exit=0"));
  EXPECT_THAT(run(""), HasSubstr("exit=1"));
  EXPECT_THAT(run(absl::StrCat("--tls_ca=", Path("ca.pem"), " --tls_cert=", Path("client.pem"))),
              ::testing::AllOf(HasSubstr("--tls_key: --tls_cert and --tls_key go together"), HasSubstr("exit=2")));
}

}  // namespace
}  // namespace metaadapt::testing
