//! A small FHIR server of our own on loopback for the CDS tests (an EHR's cannot run here): it
//! answers the prefetch searches from fixtures, pages the glucose search in two, and records
//! every request with the bearer token it carried.

use std::sync::{Arc, Mutex};

use axum::Router;
use axum::extract::{Path, RawQuery, State};
use axum::http::{HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use serde_json::{Value, json};

/// What the server holds and what it saw.
#[derive(Clone, Default)]
pub struct FhirState {
    /// The prefetch the searches answer from (keys glucose, weight, insulin, feeds).
    pub data: Arc<Mutex<Value>>,
    /// `(path?query, Authorization header)` of every request.
    pub seen: Arc<Mutex<Vec<(String, String)>>>,
    /// A resource type that answers 403 with an OperationOutcome.
    pub refuse: Arc<Mutex<Option<String>>>,
    /// The server's base URL.
    pub base: Arc<Mutex<String>>,
    /// A JWK set served at `/jwks.json` (a client's published keys).
    pub jwks: Arc<Mutex<Value>>,
}

async fn jwks(State(s): State<FhirState>) -> Response {
    axum::Json(s.jwks.lock().unwrap().clone()).into_response()
}

async fn search(
    State(s): State<FhirState>,
    Path(kind): Path<String>,
    RawQuery(q): RawQuery,
    headers: HeaderMap,
) -> Response {
    let q = q.unwrap_or_default();
    let auth = headers.get("authorization").and_then(|v| v.to_str().ok()).unwrap_or("").to_string();
    s.seen.lock().unwrap().push((format!("/{kind}?{q}"), auth));
    if s.refuse.lock().unwrap().as_deref() == Some(kind.as_str()) {
        let oo = json!({ "resourceType": "OperationOutcome", "issue": [{ "severity": "error", "code": "forbidden", "diagnostics": "access denied" }] });
        return (StatusCode::FORBIDDEN, axum::Json(oo)).into_response();
    }
    let data = s.data.lock().unwrap().clone();
    let key = match kind.as_str() {
        "Observation" if q.contains("29463-7") => "weight",
        "Observation" => "glucose",
        "MedicationAdministration" => "insulin",
        "NutritionOrder" => "feeds",
        _ => return StatusCode::NOT_FOUND.into_response(),
    };
    let entries = data[key]["entry"].as_array().cloned().unwrap_or_default();
    if key != "glucose" {
        return axum::Json(json!({ "resourceType": "Bundle", "type": "searchset", "entry": entries })).into_response();
    }
    // Glucose in two pages, the second behind a next link.
    let half = entries.len() / 2;
    let base = s.base.lock().unwrap().clone();
    if q.contains("page=2") {
        axum::Json(json!({ "resourceType": "Bundle", "type": "searchset", "entry": entries[half..] })).into_response()
    } else {
        axum::Json(json!({ "resourceType": "Bundle", "type": "searchset", "entry": entries[..half],
                           "link": [{ "relation": "next", "url": format!("{base}/Observation?page=2") }] }))
        .into_response()
    }
}

/// Starts the server on a free loopback port; returns its base URL (`http://127.0.0.1:P/fhir`).
pub async fn start(state: FhirState) -> String {
    let app = Router::new()
        .route("/fhir/{kind}", axum::routing::get(search))
        .route("/jwks.json", axum::routing::get(jwks))
        .with_state(state.clone());
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let base = format!("http://{}/fhir", listener.local_addr().unwrap());
    *state.base.lock().unwrap() = base.clone();
    tokio::spawn(async move { axum::serve(listener, app).await.ok() });
    base
}
