//! The API's one error type: every refusal, and the only place HTTP statuses are chosen.

use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};

use crate::problem::Problem;
use crate::store::StoreError;
use crate::window::{FieldIssue, WindowError};

/// Media type of every error body.
pub const PROBLEM_JSON: &str = "application/problem+json";

/// Everything a request can fail with.
#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    /// The patient window is malformed (400) or invalid (422).
    #[error(transparent)]
    Window(#[from] WindowError),
    /// A query parameter, header or small body is invalid (400 or 422 per `status`).
    #[error("{detail}")]
    Invalid {
        /// 400 or 422.
        status: StatusCode,
        /// Stable code.
        code: &'static str,
        /// In words.
        detail: String,
        /// Offending fields.
        issues: Vec<FieldIssue>,
    },
    /// Body over the limit.
    #[error("request body over {limit} bytes")]
    PayloadTooLarge {
        /// Bytes.
        limit: usize,
    },
    /// Not `application/json`.
    #[error("the body must be application/json")]
    UnsupportedMediaType,
    /// No key, or not a known key.
    #[error("missing or invalid API key")]
    Unauthorized,
    /// A known key whose role may not do this.
    #[error("a key with role {role} may not {action}")]
    Forbidden {
        /// The caller's role.
        role: &'static str,
        /// What was attempted.
        action: &'static str,
    },
    /// No such resource.
    #[error("{0} not found")]
    NotFound(&'static str),
    /// The same idempotency key with a different body.
    #[error("the Idempotency-Key was already used with a different body")]
    IdempotencyConflict,
    /// The database is unavailable; nothing was stored.
    #[error("storage unavailable: {0}")]
    Unavailable(String),
    /// A defect.
    #[error("internal error")]
    Internal(String),
}

impl From<StoreError> for ApiError {
    fn from(e: StoreError) -> Self {
        ApiError::Unavailable(e.to_string())
    }
}

impl ApiError {
    /// A 400 about one query parameter or header.
    pub fn bad_parameter(name: &str, code: &'static str, message: impl Into<String>) -> Self {
        let message = message.into();
        ApiError::Invalid {
            status: StatusCode::BAD_REQUEST,
            code,
            detail: format!("{name}: {message}"),
            issues: vec![FieldIssue { pointer: format!("/{name}"), code, message }],
        }
    }

    /// The problem document and status.
    pub fn problem(&self) -> Problem {
        match self {
            ApiError::Window(e) => Problem::from(e),
            ApiError::Invalid { status, code, detail, issues } => Problem {
                errors: issues.clone(),
                ..Problem::new(status.as_u16(), code, "The request is invalid", detail.clone())
            },
            ApiError::PayloadTooLarge { .. } => {
                Problem::new(413, "payload_too_large", "The body is too large", self.to_string())
            }
            ApiError::UnsupportedMediaType => {
                Problem::new(415, "unsupported_media_type", "Unsupported media type", self.to_string())
            }
            ApiError::Unauthorized => Problem::new(
                401,
                "unauthorized",
                "Authentication required",
                "send an API key as Authorization: Bearer <key>",
            ),
            ApiError::Forbidden { .. } => {
                Problem::new(403, "forbidden", "Not allowed for this key's role", self.to_string())
            }
            ApiError::NotFound(_) => Problem::new(404, "not_found", "Not found", self.to_string()),
            ApiError::IdempotencyConflict => {
                Problem::new(409, "idempotency_conflict", "Idempotency conflict", self.to_string())
            }
            // Storage and internal details stay in the logs, not in the answer.
            ApiError::Unavailable(_) => Problem::new(
                503,
                "storage_unavailable",
                "Storage unavailable",
                "the audit log could not be written or read; nothing was stored; retry later",
            ),
            ApiError::Internal(_) => {
                Problem::new(500, "internal_error", "Internal error", "an unexpected error occurred")
            }
        }
    }
}

/// Writes a problem document with its status (and `WWW-Authenticate` for 401).
pub fn problem_response(problem: &Problem) -> Response {
    let status = StatusCode::from_u16(problem.status).unwrap_or(StatusCode::INTERNAL_SERVER_ERROR);
    let body = serde_json::to_vec(problem).unwrap_or_default();
    let mut resp = (status, body).into_response();
    resp.headers_mut().insert(header::CONTENT_TYPE, HeaderValue::from_static(PROBLEM_JSON));
    if status == StatusCode::UNAUTHORIZED {
        resp.headers_mut().insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
    }
    resp.extensions_mut().insert(ProblemCode(problem.code.clone()));
    resp
}

/// The problem code of an error response, for the metrics middleware.
#[derive(Debug, Clone)]
pub struct ProblemCode(pub String);

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        match &self {
            ApiError::Unavailable(e) | ApiError::Internal(e) => tracing::error!(error = %e, "request failed"),
            _ => {}
        }
        problem_response(&self.problem())
    }
}
