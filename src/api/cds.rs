//! `/cds-services`: CDS Hooks 2.0.1 discovery and the two services, over the same application
//! layer, audit log and errors as the REST API. Every call, discovery included, carries a JWT
//! from a configured client ([`crate::cds::auth`]); without clients the endpoints answer 404.

use axum::Json;
use axum::body::Bytes;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, Uri, header};
use axum::response::{IntoResponse, Response};
use serde_json::Value;
use time::OffsetDateTime;

use crate::cds::auth::{TokenRejection, Verified};
use crate::cds::fetch::Fetcher;
use crate::cds::{self, ADVICE_SERVICE, ORDER_SERVICE};
use crate::http::{ApiError, AppState, CdsConfig, RequestId};
use crate::keys::Role;
use crate::service::{Caller, CdsCall, Hook, PrefetchSource, RequestContext};

/// The CDS configuration; a call without a token is a 401 even when CDS Hooks is off (a 404
/// needs a token), so that no unauthenticated request is answered as if accepted.
fn config<'a>(state: &'a AppState, headers: &HeaderMap) -> Result<&'a CdsConfig, ApiError> {
    if !headers.contains_key(header::AUTHORIZATION) {
        return Err(ApiError::CdsToken(TokenRejection::Missing));
    }
    state.cds.as_ref().ok_or(ApiError::NotFound("CDS Hooks service (no CDS clients are configured)"))
}

/// Checks the call's JWT (signature, audience, times) for the URL called, against the
/// configured clients.
fn check_token(cfg: &CdsConfig, headers: &HeaderMap, uri: &Uri, now: i64) -> Result<Verified, ApiError> {
    let header = headers.get(header::AUTHORIZATION).ok_or(ApiError::CdsToken(TokenRejection::Missing))?;
    let token =
        crate::http::bearer_token(header.as_bytes()).map_err(|_| ApiError::CdsToken(TokenRejection::Malformed))?;
    let audience = format!("{}{}", cfg.public_url.trim_end_matches('/'), uri.path());
    cfg.clients.verify(token, &audience, now).map_err(ApiError::CdsToken)
}

/// [`check_token`], then the token's one use claimed, so that no replica accepts it again.
async fn verify(state: &AppState, cfg: &CdsConfig, headers: &HeaderMap, uri: &Uri) -> Result<Verified, ApiError> {
    let now = OffsetDateTime::now_utc().unix_timestamp();
    let verified = check_token(cfg, headers, uri, now)?;
    if !state.service.claim_token(&verified.replay_id(), verified.acceptable_until, now).await? {
        return Err(ApiError::CdsToken(TokenRejection::Replayed));
    }
    Ok(verified)
}

/// `GET /cds-services`.
pub async fn discovery(State(state): State<AppState>, headers: HeaderMap, uri: Uri) -> Result<Response, ApiError> {
    let cfg = config(&state, &headers)?;
    verify(&state, cfg, &headers, &uri).await?;
    Ok(Json(cds::discovery()).into_response())
}

/// The EHR's FHIR server, through the CDS configuration's client.
impl PrefetchSource for Fetcher {
    fn search(
        &self,
        server: &str,
        token: &str,
        search: &str,
        allowed: &[String],
    ) -> impl std::future::Future<Output = Result<Value, String>> + Send {
        Fetcher::search(self, server, token, search, allowed)
    }
}

/// `POST /cds-services/{id}`: the advice as a card ([`crate::service::Service::cds_call`]).
pub async fn call(
    State(state): State<AppState>,
    Path(id): Path<String>,
    axum::Extension(RequestId(request_id)): axum::Extension<RequestId>,
    headers: HeaderMap,
    uri: Uri,
    body: Bytes,
) -> Result<Response, ApiError> {
    let cfg = config(&state, &headers)?;
    let hook = Hook::of_service(&id).ok_or(ApiError::NotFound("CDS service"))?;
    let now = OffsetDateTime::now_utc();
    let verified = check_token(cfg, &headers, &uri, now.unix_timestamp())?;
    let fhir_servers = cfg.clients.client(&verified.iss).map(|c| c.fhir_servers.clone()).unwrap_or_default();
    let call = CdsCall {
        hook,
        client: &verified.iss,
        replay_id: verified.replay_id(),
        acceptable_until: verified.acceptable_until,
        fhir_servers: &fhir_servers,
        public_url: &cfg.public_url,
        protocol: &cfg.protocol,
        request_id,
    };
    let answer = state.service.cds_call(call, &body, &cfg.fetcher, now).await?;
    if let Some(made) = &answer.made {
        state.metrics.count_recommendation(made);
    }
    Ok(Json(serde_json::json!({ "cards": answer.cards })).into_response())
}

/// `POST /cds-services/{id}/feedback`: each item appended to the audit log of its card's
/// recommendation, idempotently.
pub async fn feedback(
    State(state): State<AppState>,
    Path(id): Path<String>,
    axum::Extension(RequestId(request_id)): axum::Extension<RequestId>,
    headers: HeaderMap,
    uri: Uri,
    body: Bytes,
) -> Result<Response, ApiError> {
    let cfg = config(&state, &headers)?;
    if id != ADVICE_SERVICE && id != ORDER_SERVICE {
        return Err(ApiError::NotFound("CDS service"));
    }
    let verified = verify(&state, cfg, &headers, &uri).await?;
    #[derive(serde::Deserialize)]
    struct Body {
        feedback: Vec<crate::service::CdsFeedback>,
    }
    let parsed: Body = serde_json::from_slice(&body)
        .map_err(|e| ApiError::BadHookRequest(format!("not a CDS Hooks feedback: {e}")))?;
    let caller = Caller { key_id: format!("cds:{}", verified.iss), role: Role::Integration, user: None };
    let mut ids = Vec::new();
    for item in parsed.feedback {
        let ctx = RequestContext { request_id: request_id.clone(), idempotency_key: None };
        let view = state.service.cds_feedback(&caller, ctx, item, OffsetDateTime::now_utc()).await?;
        ids.push(view.id);
    }
    Ok(Json(serde_json::json!({ "recorded": ids })).into_response())
}
