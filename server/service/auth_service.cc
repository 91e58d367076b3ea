#include "server/service/auth_service.h"

#include "absl/strings/str_cat.h"
#include "common/status.h"
#include "server/service/access.h"
#include "server/service/reactors.h"

namespace metaadapt::service {

grpc::ServerUnaryReactor* AuthServiceImpl::CreateToken(grpc::CallbackServerContext* context,
                                                       const v1::CreateTokenRequest* request,
                                                       v1::CreateTokenResponse* response) {
  absl::StatusOr<security::Caller> caller = access_->Check(context, "/metaadapt.v1.AuthService/CreateToken", *request);
  if (!caller.ok()) return FinishNow(context, caller.status());
  std::vector<std::string> tasks;
  for (int i = 0; i < request->tasks_size(); ++i) {
    if (!store_->FindTask(request->tasks(i)).ok()) {
      return FinishNow(context, absl::NotFoundError(absl::StrCat("tasks[", i, "]: no task '", request->tasks(i), "'")));
    }
    tasks.push_back(request->tasks(i));
  }
  absl::StatusOr<v1::CreateTokenResponse> created = tokens_->Create(request->name(), request->role(), tasks);
  if (created.ok()) *response = *std::move(created);
  return FinishNow(context, created.status());
}

grpc::ServerUnaryReactor* AuthServiceImpl::ListTokens(grpc::CallbackServerContext* context,
                                                      const v1::ListTokensRequest* request,
                                                      v1::ListTokensResponse* response) {
  absl::StatusOr<security::Caller> caller = access_->Check(context, "/metaadapt.v1.AuthService/ListTokens", *request);
  if (!caller.ok()) return FinishNow(context, caller.status());
  for (v1::Token& t : tokens_->List()) *response->add_tokens() = std::move(t);
  return FinishNow(context, absl::OkStatus());
}

grpc::ServerUnaryReactor* AuthServiceImpl::RevokeToken(grpc::CallbackServerContext* context,
                                                       const v1::RevokeTokenRequest* request, v1::Token* response) {
  absl::StatusOr<security::Caller> caller = access_->Check(context, "/metaadapt.v1.AuthService/RevokeToken", *request);
  if (!caller.ok()) return FinishNow(context, caller.status());
  absl::StatusOr<v1::Token> revoked = tokens_->Revoke(request->token_id());
  if (revoked.ok()) *response = *std::move(revoked);
  return FinishNow(context, revoked.status());
}

}  // namespace metaadapt::service
