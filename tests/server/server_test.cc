// The server library's own helpers: --listen parsing, what counts as a
// loopback address (which decides whether a plaintext listener warns), and
// the options' checks that main.cc relies on.
#include "server/server.h"

#include <functional>
#include <string>
#include <utility>
#include <vector>

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include "tests/testing/status_matchers.h"

namespace metaadapt {
namespace {

using ::metaadapt::testing::StatusIs;
using ::testing::HasSubstr;

TEST(ListenAddressTest, SplitsHostAndPortAndDropsIpv6Brackets) {
  ASSERT_OK_AND_ASSIGN(ListenAddress v4, ParseListenAddress("127.0.0.1:50051"));
  EXPECT_EQ(v4.host, "127.0.0.1");
  EXPECT_EQ(v4.port, 50051);
  ASSERT_OK_AND_ASSIGN(ListenAddress v6, ParseListenAddress("[::1]:0"));
  EXPECT_EQ(v6.host, "::1");
  EXPECT_EQ(v6.port, 0);
  ASSERT_OK_AND_ASSIGN(ListenAddress name, ParseListenAddress("localhost:9"));
  EXPECT_EQ(name.host, "localhost");
}

TEST(ListenAddressTest, RefusesWhatIsNotHostColonPortNamingTheFlag) {
  for (const char* bad : {"nonsense", "127.0.0.1", "127.0.0.1:", "127.0.0.1:http", "127.0.0.1:65536",
                          "127.0.0.1:-1", ":50051", "[]:1"}) {
    EXPECT_THAT(ParseListenAddress(bad).status(),
                StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("listen: '")))
        << bad;
  }
}

TEST(ListenAddressTest, LoopbackIsAll127SlashEightIpv6OneAndLocalhost) {
  for (const char* host : {"127.0.0.1", "127.255.3.4", "::1", "localhost"}) {
    EXPECT_TRUE(IsLoopbackHost(host)) << host;
  }
  for (const char* host : {"0.0.0.0", "::", "10.0.0.1", "128.0.0.1", "192.168.1.2", "example.org"}) {
    EXPECT_FALSE(IsLoopbackHost(host)) << host;
  }
}

TEST(ServiceWiringTest, EveryDemonstrationMethodRunsOnTheCallbackApi) {
  // The hand-written chain (Record raw, the rest callback) covers every
  // method of the service: none is left a synchronous UNIMPLEMENTED stub,
  // which Server::Start would refuse. A chain missing one is caught.
  service::DemonstrationCallbackBase complete;
  EXPECT_FALSE(complete.has_synchronous_methods());
  v1::DemonstrationService::WithCallbackMethod_CreateTask<v1::DemonstrationService::Service> partial;
  EXPECT_TRUE(partial.has_synchronous_methods());
}

TEST(ServerOptionsTest, DefaultsWithInsecureAreValidAndEachBadValueNamesItsFlag) {
  // Plaintext needs asking for; TLS needs both files.
  EXPECT_THAT(ServerOptions().Validate(), StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("--tls_cert")));
  ServerOptions plaintext;
  plaintext.insecure = true;
  EXPECT_OK(plaintext.Validate());
  EXPECT_EQ(ServerOptions().db_path, storage::StoreOptions().path);
  const std::vector<std::pair<std::function<void(ServerOptions&)>, std::string>> cases = {
      {[](ServerOptions& o) { o.listen = "no-port"; }, "listen"},
      {[](ServerOptions& o) { o.demonstrations.read_ahead_bytes_per_stream = 0; }, "--read_ahead_bytes"},
      {[](ServerOptions& o) { o.jobs.workers = 0; }, "--job_workers"},
      {[](ServerOptions& o) { o.jobs.compute_threads = -1; }, "--job_threads"},
      {[](ServerOptions& o) { o.max_message_bytes = 100; }, "--max_message_bytes"},
      {[](ServerOptions& o) { o.db_path = ""; }, "--db"},
      {[](ServerOptions& o) { o.listen = "0.0.0.0:0"; }, "--insecure: plaintext only on a loopback"},
      {[](ServerOptions& o) { o.tls.cert_path = "c.pem"; }, "--tls_key: --tls_cert and --tls_key go together"},
      {[](ServerOptions& o) { o.tls.client_ca_path = "ca.pem"; }, "--tls_client_ca"},
  };
  for (const auto& [change, flag] : cases) {
    ServerOptions options;
    options.insecure = true;
    change(options);
    EXPECT_THAT(options.Validate(), StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr(flag))) << flag;
    EXPECT_THAT(Server::Start(options).status(), StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr(flag)));
  }
}

TEST(ServerOptionsTest, SyncLevelsParseAndOthersAreRefused) {
  EXPECT_EQ(ParseSynchronous("normal").value(), storage::Synchronous::kNormal);
  EXPECT_EQ(ParseSynchronous("full").value(), storage::Synchronous::kFull);
  EXPECT_THAT(ParseSynchronous("off").status(),
              StatusIs(absl::StatusCode::kInvalidArgument, HasSubstr("--sync: 'off'")));
}

}  // namespace
}  // namespace metaadapt
