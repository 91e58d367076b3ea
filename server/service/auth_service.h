// AuthService over gRPC's callback API: tokens created (the bearer string
// shown once), listed (never a secret) and revoked; admin only.
//
// Thread safety: called by gRPC from many threads; the state lives in the
// thread-safe TokenRegistry.
#ifndef METAADAPT_SERVER_SERVICE_AUTH_SERVICE_H_
#define METAADAPT_SERVER_SERVICE_AUTH_SERVICE_H_

#include "metaadapt/v1/auth.grpc.pb.h"
#include "server/security/tokens.h"
#include "server/service/access.h"
#include "server/storage/store.h"

namespace metaadapt::service {

class AuthServiceImpl final : public v1::AuthService::CallbackService {
 public:
  // None owned. tokens: those the server checks (its `required` decides
  // whether callers need one; without, every caller is an anonymous admin).
  AuthServiceImpl(storage::Store* store, security::TokenRegistry* tokens, const Access* access)
      : store_(store), tokens_(tokens), access_(access) {}

  grpc::ServerUnaryReactor* CreateToken(grpc::CallbackServerContext* context, const v1::CreateTokenRequest* request,
                                        v1::CreateTokenResponse* response) override;
  grpc::ServerUnaryReactor* ListTokens(grpc::CallbackServerContext* context, const v1::ListTokensRequest* request,
                                       v1::ListTokensResponse* response) override;
  grpc::ServerUnaryReactor* RevokeToken(grpc::CallbackServerContext* context, const v1::RevokeTokenRequest* request,
                                        v1::Token* response) override;

 private:
  storage::Store* const store_;
  security::TokenRegistry* const tokens_;
  const Access* const access_;
};

}  // namespace metaadapt::service

#endif  // METAADAPT_SERVER_SERVICE_AUTH_SERVICE_H_
