// The server library's own helpers: --listen parsing and what counts as a
// loopback address (which decides whether a plaintext listener warns).
#include "server/server.h"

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

}  // namespace
}  // namespace metaadapt
