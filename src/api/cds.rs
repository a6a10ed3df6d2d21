//! `/cds-services`: CDS Hooks 2.0.1 discovery and the two services, over the same application
//! layer, audit log and errors as the REST API. Every call, discovery included, carries a JWT
//! from a configured client ([`crate::cds::auth`]); without clients the endpoints answer 404.

use axum::Json;
use axum::body::Bytes;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, Uri, header};
use axum::response::{IntoResponse, Response};
use serde::Deserialize;
use serde_json::Value;
use time::OffsetDateTime;

use crate::cds::auth::{TokenRejection, Verified};
use crate::cds::{self, ADVICE_SERVICE, CardFacts, HookRequest, ORDER_SERVICE, PrefetchGap};
use crate::fhir::BundleContext;
use crate::http::{ApiError, AppState, CdsConfig, RequestId};
use crate::keys::Role;
use crate::service::{Caller, RequestContext, WindowInput};

/// The CDS configuration; a call without a token is a 401 even when CDS Hooks is off (a 404
/// needs a token), so that no unauthenticated request is answered as if accepted.
fn config<'a>(state: &'a AppState, headers: &HeaderMap) -> Result<&'a CdsConfig, ApiError> {
    if !headers.contains_key(header::AUTHORIZATION) {
        return Err(ApiError::CdsToken(TokenRejection::Missing));
    }
    state.cds.as_ref().ok_or(ApiError::NotFound("CDS Hooks service (no CDS clients are configured)"))
}

/// Checks the call's JWT for the URL called, then claims its jti in the database, so that no
/// replica accepts the token again.
async fn verify(state: &AppState, cfg: &CdsConfig, headers: &HeaderMap, uri: &Uri) -> Result<Verified, ApiError> {
    let header = headers.get(header::AUTHORIZATION).ok_or(ApiError::CdsToken(TokenRejection::Missing))?;
    let token =
        crate::http::bearer_token(header.as_bytes()).map_err(|_| ApiError::CdsToken(TokenRejection::Malformed))?;
    let audience = format!("{}{}", cfg.public_url.trim_end_matches('/'), uri.path());
    let now = OffsetDateTime::now_utc().unix_timestamp();
    let verified = cfg.clients.verify(token, &audience, now).map_err(ApiError::CdsToken)?;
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

/// `POST /cds-services/{id}`: the advice as a card.
pub async fn call(
    State(state): State<AppState>,
    Path(id): Path<String>,
    axum::Extension(RequestId(request_id)): axum::Extension<RequestId>,
    headers: HeaderMap,
    uri: Uri,
    body: Bytes,
) -> Result<Response, ApiError> {
    let cfg = config(&state, &headers)?;
    let hook = match id.as_str() {
        ADVICE_SERVICE => "patient-view",
        ORDER_SERVICE => "order-sign",
        _ => return Err(ApiError::NotFound("CDS service")),
    };
    let verified = verify(&state, cfg, &headers, &uri).await?;
    let raw: Value =
        serde_json::from_slice(&body).map_err(|e| ApiError::BadHookRequest(format!("the body is not JSON: {e}")))?;
    let request = HookRequest::deserialize(&raw)
        .map_err(|e| ApiError::BadHookRequest(format!("not a CDS Hooks request: {e}")))?;
    if request.hook != hook {
        return Err(ApiError::BadHookRequest(format!("{id} answers the {hook} hook, not {}", request.hook)));
    }
    if uuid::Uuid::parse_str(&request.hook_instance).is_err() {
        return Err(ApiError::BadHookRequest("hookInstance must be a UUID".into()));
    }
    if request.context.patient_id.is_empty() || request.context.user_id.is_empty() {
        return Err(ApiError::BadHookRequest("context.userId and context.patientId are required".into()));
    }
    // order-sign looks at the order: with no insulin order among the drafts the service has
    // nothing to say, and answers with no card (CDS Hooks: an empty `cards` list).
    let order = request.context.draft_orders.as_ref().and_then(cds::insulin_order);
    if hook == "order-sign" && order.is_none() {
        return Ok(Json(serde_json::json!({ "cards": [] })).into_response());
    }
    let mut prefetch = request.prefetch.clone().unwrap_or_default();
    let gaps = cds::gaps(Some(&prefetch));
    if !gaps.is_empty() {
        let token = raw.pointer("/fhirAuthorization/access_token").and_then(Value::as_str);
        let (Some(server), Some(token)) = (request.fhir_server.as_deref(), token) else {
            return Err(ApiError::PreconditionFailed(format!(
                "prefetch {} missing or failed, and the call has no fhirServer with fhirAuthorization to fetch it",
                gaps.join(", ")
            )));
        };
        let allowed = cfg.clients.client(&verified.iss).map(|c| c.fhir_servers.clone()).unwrap_or_default();
        let templates = cds::prefetch_templates();
        for key in gaps {
            let template = templates[key].as_str().unwrap_or_default();
            let search = cds::fetch::search_for(template, &request.context.patient_id);
            let found = cfg
                .fetcher
                .search(server, token, &search, &allowed)
                .await
                .map_err(|why| ApiError::PreconditionFailed(format!("prefetch {key}: {why}")))?;
            prefetch.insert(key.to_string(), found);
        }
    }
    let bundle = match cds::prefetch_bundle(Some(&prefetch)) {
        Ok(b) => b,
        Err(PrefetchGap::Missing(key) | PrefetchGap::Failed(key)) => {
            return Err(ApiError::PreconditionFailed(format!("prefetch {key} could not be obtained")));
        }
    };
    let now = OffsetDateTime::now_utc();
    let context = BundleContext {
        decision_time: crate::units::rfc3339(now),
        protocol: cfg.protocol.clone(),
        // Every resource must be about the patient asked about (`patient_mismatch`).
        patient_id: Some(request.context.patient_id.clone()),
        fhir_server: request.fhir_server.clone(),
    };
    let bundle = serde_json::to_vec(&bundle).map_err(|e| ApiError::Internal(e.to_string()))?;
    // The stored request and the idempotency fingerprint leave out the EHR's access token.
    let fingerprint =
        serde_json::to_vec(&cds::without_authorization(&raw)).map_err(|e| ApiError::Internal(e.to_string()))?;
    // The Bundle is read once: the card needs the window's facts, the service its advice. A
    // Bundle that does not read goes to the service as it is, which answers with its errors.
    let (input, facts) = match crate::fhir::to_window(&bundle, &context, &state.service.engine().formulas) {
        Ok(mapped) => {
            let facts = cds::facts_of(&mapped.request);
            let ordered_rate_u_per_h = order.as_ref().and_then(|o| o.rate_u_per_h.as_ref().ok().copied());
            (WindowInput::Mapped { mapped, fingerprint, ordered_rate_u_per_h }, facts)
        }
        Err(_) => (WindowInput::Fhir { bundle, context, fingerprint: Some(fingerprint) }, cds::WindowFacts::default()),
    };
    let caller = Caller { key_id: format!("cds:{}", verified.iss), role: Role::Integration, user: None };
    let ctx = RequestContext { request_id, idempotency_key: Some(format!("cds:{}", request.hook_instance)) };
    let stored = state.service.recommend_input(&caller, ctx, input, now).await?;
    if stored.new {
        state.metrics.count_recommendation(&stored.value.recommendation);
    }
    // The clinician's page of the recommendation (the EHR opens it; the clinician logs in there).
    let link = format!("{}/ui/recommendations/{}", cfg.public_url.trim_end_matches('/'), stored.value.id);
    let engine = state.service.engine();
    let facts = CardFacts {
        latest_bg: facts.latest_bg,
        first_bg_at: facts.first_bg_at,
        counts: facts.counts,
        version: env!("CARGO_PKG_VERSION").into(),
        link: Some(link),
        patient_id: request.context.patient_id.clone(),
        late_margin_min: engine.settings.controller.risk_settings().late_margin_h * 60.0,
    };
    let card = cds::card(&stored.value, &facts, &engine.zone, order.as_ref());
    Ok(Json(serde_json::json!({ "cards": [card] })).into_response())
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
