//! `/v1/recommendations`: create (fit, advise, audit), read, list, feedback.

use axum::Json;
use axum::body::Bytes;
use axum::extract::{FromRequest, Path, RawQuery, Request, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use time::OffsetDateTime;
use time::format_description::well_known::Rfc3339;

use super::auth::Caller;
use super::middleware::RequestId;
use super::{ApiError, AppState};
use crate::advice::{self, LqgSection, Recommendation};
use crate::store::chain::sha256;
use crate::store::keys::Role;
use crate::store::{Appended, Kind, ListFilter, NewRecord, StoredRecord};
use crate::window::{FieldIssue, Window, WindowError};

/// Longest accepted `Idempotency-Key`.
const MAX_IDEMPOTENCY_KEY: usize = 255;
/// Default and largest page sizes.
const DEFAULT_LIMIT: i64 = 20;
const MAX_LIMIT: i64 = 100;

/// A JSON body: `application/json`, within the body limit, as bytes.
pub struct JsonBody(pub Bytes);

impl FromRequest<AppState> for JsonBody {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &AppState) -> Result<Self, Self::Rejection> {
        let json = req
            .headers()
            .get(header::CONTENT_TYPE)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.split(';').next())
            .is_some_and(|v| v.trim().eq_ignore_ascii_case("application/json"));
        if !json {
            return Err(ApiError::UnsupportedMediaType);
        }
        let limit = state.config.body_limit_bytes;
        match Bytes::from_request(req, state).await {
            Ok(b) => Ok(JsonBody(b)),
            Err(e) if e.status() == StatusCode::PAYLOAD_TOO_LARGE => Err(ApiError::PayloadTooLarge { limit }),
            Err(e) => Err(ApiError::Invalid {
                status: StatusCode::BAD_REQUEST,
                code: "unreadable_body",
                detail: e.body_text(),
                issues: Vec::new(),
            }),
        }
    }
}

/// The stored form of a recommendation (the `record` of its audit content).
#[derive(Serialize)]
struct RecommendationRecord<'a> {
    id: &'a str,
    kind: &'static str,
    created_at: &'a str,
    key_id: &'a str,
    request_id: &'a str,
    idempotency_key: Option<&'a str>,
    request_sha256: &'a str,
    /// The request body exactly as received.
    window_json: &'a str,
    recommendation: &'a Value,
}

/// The stored form of feedback.
#[derive(Serialize, Deserialize)]
struct FeedbackRecord {
    id: String,
    kind: String,
    recommendation_id: String,
    created_at: String,
    key_id: String,
    request_id: String,
    outcome: String,
    rate_given_u_per_h: Option<f64>,
    reason: Option<String>,
}

/// Feedback as posted.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct FeedbackRequest {
    outcome: String,
    #[serde(default)]
    rate_given_u_per_h: Option<f64>,
    #[serde(default)]
    reason: Option<String>,
}

fn now_rfc3339() -> String {
    OffsetDateTime::now_utc().format(&Rfc3339).unwrap_or_default()
}

fn created(body: Value) -> Response {
    (StatusCode::CREATED, Json(body)).into_response()
}

/// The answer for a stored recommendation: the recommendation with `id`, `created_at` and
/// `audit`, built the same way for a fresh and a replayed request.
fn response_from(record: &Value, sequence: i64, hash: &str) -> Value {
    let mut out = record["recommendation"].clone();
    if let Some(o) = out.as_object_mut() {
        o.insert("id".into(), record["id"].clone());
        o.insert("created_at".into(), record["created_at"].clone());
        o.insert("audit".into(), json!({ "sequence": sequence, "hash": hash }));
    }
    out
}

fn parse_record(stored: &StoredRecord) -> Result<Value, ApiError> {
    let v: Value = serde_json::from_str(&stored.content).map_err(|e| ApiError::Internal(e.to_string()))?;
    Ok(v["record"].clone())
}

fn idempotency_key(headers: &HeaderMap) -> Result<Option<String>, ApiError> {
    let Some(v) = headers.get("idempotency-key") else { return Ok(None) };
    let s = v
        .to_str()
        .map_err(|_| ApiError::bad_parameter("Idempotency-Key", "invalid_idempotency_key", "must be visible ASCII"))?;
    if s.is_empty() || s.len() > MAX_IDEMPOTENCY_KEY || !s.bytes().all(|b| b.is_ascii_graphic()) {
        return Err(ApiError::bad_parameter(
            "Idempotency-Key",
            "invalid_idempotency_key",
            format!("must be 1-{MAX_IDEMPOTENCY_KEY} visible ASCII characters"),
        ));
    }
    Ok(Some(s.to_string()))
}

/// A replayed idempotent request: the first answer if the body is the same, else 409.
fn replay(existing: &StoredRecord, body_sha: &str) -> Result<Response, ApiError> {
    if existing.request_sha256.as_deref() != Some(body_sha) {
        return Err(ApiError::IdempotencyConflict);
    }
    Ok(created(response_from(&parse_record(existing)?, existing.seq, &existing.hash)))
}

/// `POST /v1/recommendations`.
pub async fn create(
    State(state): State<AppState>,
    caller: Caller,
    axum::Extension(RequestId(request_id)): axum::Extension<RequestId>,
    headers: HeaderMap,
    JsonBody(body): JsonBody,
) -> Result<Response, ApiError> {
    caller.require(&[Role::Integration], "post recommendations")?;
    let idem = idempotency_key(&headers)?;
    let body_sha = sha256(&body);
    if let Some(key) = &idem
        && let Some(existing) = state.store.find_idempotent(&caller.key_id, key).await?
    {
        return replay(&existing, &body_sha);
    }

    // The fit and the advice are CPU work: off the async workers.
    let engine = state.clone();
    let bytes = body.clone();
    let (window, rec) = tokio::task::spawn_blocking(move || -> Result<(Window, Recommendation), ApiError> {
        let window = Window::from_json(&bytes, &engine.charts)?;
        let rec = advice::recommend(&window, &engine.charts, &engine.settings)
            .map_err(|e| ApiError::Internal(e.to_string()))?;
        Ok((window, rec))
    })
    .await
    .map_err(|e| ApiError::Internal(e.to_string()))??;

    let id = uuid::Uuid::new_v4().to_string();
    let created_at = now_rfc3339();
    let rec_value = serde_json::to_value(&rec).map_err(|e| ApiError::Internal(e.to_string()))?;
    // Valid JSON is UTF-8, and the window parsed.
    let window_json = std::str::from_utf8(&body).map_err(|e| ApiError::Internal(e.to_string()))?;
    let record = RecommendationRecord {
        id: &id,
        kind: "recommendation",
        created_at: &created_at,
        key_id: &caller.key_id,
        request_id: &request_id,
        idempotency_key: idem.as_deref(),
        request_sha256: &body_sha,
        window_json,
        recommendation: &rec_value,
    };
    let record_json = serde_json::to_string(&record).map_err(|e| ApiError::Internal(e.to_string()))?;
    let appended = state
        .store
        .append(NewRecord {
            kind: Kind::Recommendation,
            record_id: id.clone(),
            recommendation_id: id.clone(),
            patient_id: Some(window.patient_id.clone()),
            protocol: Some(window.protocol_id.clone()),
            decision_time_ms: Some((window.decision_time.unix_timestamp_nanos() / 1_000_000) as i64),
            created_at: created_at.clone(),
            key_id: caller.key_id.clone(),
            request_id,
            idempotency_key: idem,
            request_sha256: Some(body_sha.clone()),
            record_json,
        })
        .await?;
    match appended {
        Appended::New { sequence, hash } => {
            count_recommendation(&state, &rec);
            let record = json!({ "id": id, "created_at": created_at, "recommendation": rec_value });
            Ok(created(response_from(&record, sequence, &hash)))
        }
        Appended::Existing(existing) => replay(&existing, &body_sha),
    }
}

fn count_recommendation(state: &AppState, rec: &Recommendation) {
    let status = match &rec.lqg {
        LqgSection::Available { guards, .. } => {
            for g in guards {
                state.metrics.guards.get_or_create(&vec![("code", g.code.to_string())]).inc();
            }
            "available".to_string()
        }
        LqgSection::Unavailable { reason, .. } => reason.to_string(),
    };
    state.metrics.recommendations.get_or_create(&vec![("protocol", rec.protocol.id.clone()), ("lqg", status)]).inc();
}

fn recommendation_record(stored: Option<StoredRecord>) -> Result<StoredRecord, ApiError> {
    stored.filter(|s| s.kind == "recommendation").ok_or(ApiError::NotFound("recommendation"))
}

fn valid_uuid(id: &str) -> Result<(), ApiError> {
    uuid::Uuid::parse_str(id).map(|_| ()).map_err(|_| ApiError::NotFound("recommendation"))
}

/// `GET /v1/recommendations/{id}`: the recommendation, its input window and its feedback.
pub async fn get(State(state): State<AppState>, caller: Caller, Path(id): Path<String>) -> Result<Response, ApiError> {
    caller.require(&[Role::Clinician, Role::Auditor], "read recommendations")?;
    valid_uuid(&id)?;
    let stored = recommendation_record(state.store.get(&id).await?)?;
    let record = parse_record(&stored)?;
    let mut out = response_from(&record, stored.seq, &stored.hash);
    let window: Value =
        record["window_json"].as_str().and_then(|s| serde_json::from_str(s).ok()).unwrap_or(Value::Null);
    let mut feedback = Vec::new();
    for f in state.store.feedback_for(&id).await? {
        let mut v = parse_record(&f)?;
        if let Some(o) = v.as_object_mut() {
            o.remove("kind");
            o.insert("audit".into(), json!({ "sequence": f.seq, "hash": f.hash }));
        }
        feedback.push(v);
    }
    if let Some(o) = out.as_object_mut() {
        o.insert("window".into(), window);
        o.insert("feedback".into(), Value::Array(feedback));
    }
    Ok(Json(out).into_response())
}

/// Parses the list's query string strictly: unknown parameters are refused.
fn list_filter(query: Option<&str>) -> Result<ListFilter, ApiError> {
    let mut f = ListFilter { limit: DEFAULT_LIMIT, ..ListFilter::default() };
    let time = |name: &str, v: &str| -> Result<i64, ApiError> {
        OffsetDateTime::parse(v, &Rfc3339)
            .map(|t| (t.unix_timestamp_nanos() / 1_000_000) as i64)
            .map_err(|_| ApiError::bad_parameter(name, "invalid_time", "must be an RFC 3339 timestamp with an offset"))
    };
    let mut seen = std::collections::HashSet::new();
    for pair in query.unwrap_or("").split('&').filter(|p| !p.is_empty()) {
        let (k, v) = pair.split_once('=').unwrap_or((pair, ""));
        let k = percent_decode(k)
            .ok_or_else(|| ApiError::bad_parameter("query", "invalid_query", "bad percent-encoding"))?;
        let v =
            percent_decode(v).ok_or_else(|| ApiError::bad_parameter(&k, "invalid_query", "bad percent-encoding"))?;
        if !seen.insert(k.clone()) {
            return Err(ApiError::bad_parameter(&k, "duplicate_parameter", "given more than once"));
        }
        match k.as_str() {
            "patient_id" if !v.is_empty() && v.chars().count() <= 128 => f.patient_id = Some(v),
            "patient_id" => return Err(ApiError::bad_parameter(&k, "invalid_query", "must be 1-128 characters")),
            "protocol" if !v.is_empty() && v.len() <= 32 => f.protocol = Some(v),
            "protocol" => return Err(ApiError::bad_parameter(&k, "invalid_query", "must be 1-32 characters")),
            "from" => f.from_ms = Some(time(&k, &v)?),
            "to" => f.to_ms = Some(time(&k, &v)?),
            "limit" => {
                f.limit = v.parse::<i64>().ok().filter(|n| (1..=MAX_LIMIT).contains(n)).ok_or_else(|| {
                    ApiError::bad_parameter(&k, "invalid_query", format!("must be an integer from 1 to {MAX_LIMIT}"))
                })?
            }
            "cursor" => {
                f.before_seq =
                    Some(v.strip_prefix("s").and_then(|n| n.parse::<i64>().ok()).filter(|n| *n > 0).ok_or_else(
                        || ApiError::bad_parameter(&k, "invalid_query", "not a cursor this service gave"),
                    )?)
            }
            _ => return Err(ApiError::bad_parameter(&k, "unknown_parameter", "not a parameter of this route")),
        }
    }
    Ok(f)
}

/// Decodes `%XX` and `+` in a query component; `None` for bad escapes or non-UTF-8.
fn percent_decode(s: &str) -> Option<String> {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut k = 0;
    while k < b.len() {
        match b[k] {
            b'%' => {
                let hex = std::str::from_utf8(b.get(k + 1..k + 3)?).ok()?;
                out.push(u8::from_str_radix(hex, 16).ok()?);
                k += 3;
            }
            b'+' => {
                out.push(b' ');
                k += 1;
            }
            c => {
                out.push(c);
                k += 1;
            }
        }
    }
    String::from_utf8(out).ok()
}

/// `GET /v1/recommendations`: newest first, with a cursor.
pub async fn list(
    State(state): State<AppState>,
    caller: Caller,
    RawQuery(query): RawQuery,
) -> Result<Response, ApiError> {
    caller.require(&[Role::Clinician, Role::Auditor], "list recommendations")?;
    let filter = list_filter(query.as_deref())?;
    let rows = state.store.list(&filter).await?;
    let next_cursor = (rows.len() as i64 == filter.limit).then(|| rows.last().map(|r| format!("s{}", r.seq))).flatten();
    let mut items = Vec::with_capacity(rows.len());
    for r in &rows {
        items.push(response_from(&parse_record(r)?, r.seq, &r.hash));
    }
    Ok(Json(json!({ "items": items, "next_cursor": next_cursor })).into_response())
}

fn feedback_issues(req: &FeedbackRequest) -> Vec<FieldIssue> {
    let mut issues = Vec::new();
    let mut issue = |pointer: &str, code: &'static str, message: &str| {
        issues.push(FieldIssue { pointer: pointer.into(), code, message: message.into() })
    };
    match req.outcome.as_str() {
        "accepted" | "overridden" => {}
        _ => issue("/outcome", "invalid_outcome", "outcome must be \"accepted\" or \"overridden\""),
    }
    match req.rate_given_u_per_h {
        Some(r) if !(r.is_finite() && (0.0..=100.0).contains(&r)) => {
            issue("/rate_given_u_per_h", "out_of_range", "rate must be 0-100 U/h")
        }
        None if req.outcome == "overridden" => {
            issue("/rate_given_u_per_h", "required", "an override needs the rate given")
        }
        _ => {}
    }
    match req.reason.as_deref().map(str::trim) {
        Some(r) if r.is_empty() || r.chars().count() > 1000 => {
            issue("/reason", "invalid_reason", "reason must be 1-1000 characters")
        }
        None if req.outcome == "overridden" => issue("/reason", "required", "an override needs a reason"),
        _ => {}
    }
    issues
}

/// `POST /v1/recommendations/{id}/feedback`: accepted or overridden, appended to the log.
pub async fn feedback(
    State(state): State<AppState>,
    caller: Caller,
    axum::Extension(RequestId(request_id)): axum::Extension<RequestId>,
    Path(id): Path<String>,
    JsonBody(body): JsonBody,
) -> Result<Response, ApiError> {
    caller.require(&[Role::Clinician], "give feedback")?;
    valid_uuid(&id)?;
    let req: FeedbackRequest = crate::window::deserialize_with_pointer(&body).map_err(|e| match e {
        WindowError::Invalid(issues) => ApiError::Invalid {
            status: StatusCode::UNPROCESSABLE_ENTITY,
            code: "invalid_feedback",
            detail: format!("{}: {}", issues[0].pointer, issues[0].message),
            issues,
        },
        malformed => ApiError::Window(malformed),
    })?;
    let issues = feedback_issues(&req);
    if !issues.is_empty() {
        return Err(ApiError::Invalid {
            status: StatusCode::UNPROCESSABLE_ENTITY,
            code: "invalid_feedback",
            detail: format!("{} issue(s), first at {}: {}", issues.len(), issues[0].pointer, issues[0].message),
            issues,
        });
    }
    recommendation_record(state.store.get(&id).await?)?;
    let record = FeedbackRecord {
        id: uuid::Uuid::new_v4().to_string(),
        kind: "feedback".into(),
        recommendation_id: id.clone(),
        created_at: now_rfc3339(),
        key_id: caller.key_id.clone(),
        request_id: request_id.clone(),
        outcome: req.outcome,
        rate_given_u_per_h: req.rate_given_u_per_h,
        reason: req.reason.map(|r| r.trim().to_string()),
    };
    let record_json = serde_json::to_string(&record).map_err(|e| ApiError::Internal(e.to_string()))?;
    let appended = state
        .store
        .append(NewRecord {
            kind: Kind::Feedback,
            record_id: record.id.clone(),
            recommendation_id: id,
            patient_id: None,
            protocol: None,
            decision_time_ms: None,
            created_at: record.created_at.clone(),
            key_id: caller.key_id,
            request_id,
            idempotency_key: None,
            request_sha256: Some(sha256(&body)),
            record_json,
        })
        .await?;
    let Appended::New { sequence, hash } = appended else {
        return Err(ApiError::Internal("feedback has no idempotency key".into()));
    };
    let mut v = serde_json::to_value(&record).map_err(|e| ApiError::Internal(e.to_string()))?;
    if let Some(o) = v.as_object_mut() {
        o.remove("kind");
        o.insert("audit".into(), json!({ "sequence": sequence, "hash": hash }));
    }
    Ok(created(v))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn query_strings_parse_strictly() {
        let f = list_filter(Some("patient_id=a%20b&limit=5&cursor=s10&protocol=A&from=2026-03-01T00:00:00Z")).unwrap();
        assert_eq!(f.patient_id.as_deref(), Some("a b"));
        assert_eq!((f.limit, f.before_seq), (5, Some(10)));
        for bad in [
            "limit=0",
            "limit=101",
            "limit=x",
            "cursor=10",
            "from=yesterday",
            "colour=red",
            "limit=1&limit=2",
            "patient_id=%zz",
        ] {
            assert!(list_filter(Some(bad)).is_err(), "{bad}");
        }
        assert_eq!(list_filter(None).unwrap().limit, DEFAULT_LIMIT);
    }
}
