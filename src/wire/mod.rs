//! The boundary's serializable types: what the service answers, what `recommend` prints and what
//! the audit log stores. Engine types ([`crate::advice`], [`crate::control`], [`crate::model`])
//! are not the wire format; these are their counterparts, built at the boundary.
//!
//! The request side (the patient window) is [`crate::window::WindowRequest`].

mod recommendation;

pub use recommendation::{
    BasalChangeSection, Coded, ForecastOut, ForecastSection, GuardOut, HoldSection, LqgSection, ModelSection,
    OrderSection, ParamsSection, PriorSection, ProtocolAdvice, Recommendation, RiskOut, RiskSection, precision,
    round_significant, round_to,
};

use serde::{Deserialize, Serialize};

/// Where a record sits in the audit chain.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct AuditRef {
    /// Sequence number.
    pub sequence: i64,
    /// Chain hash.
    pub hash: String,
}

/// A stored record's canonical content: `{"sequence": n, "record": ...}`.
#[derive(Debug, Deserialize)]
pub struct Content<T> {
    /// The record.
    pub record: T,
}

/// The audit record of a recommendation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecommendationRecord {
    /// UUID.
    pub id: String,
    /// Always `recommendation`.
    pub kind: String,
    /// RFC 3339, UTC.
    pub created_at: String,
    /// The caller's key id.
    pub key_id: String,
    /// The request id.
    pub request_id: String,
    /// The idempotency key, if sent.
    pub idempotency_key: Option<String>,
    /// SHA-256 of the request body.
    pub request_sha256: String,
    /// The request body exactly as received.
    pub window_json: String,
    /// The recommendation as answered.
    pub recommendation: Recommendation,
    /// The engine's settings for this advice: the fit's bounds, the controller with its settings
    /// (alpha, L, omega, late margin, step limit, ...) and the envelope. Absent in records made
    /// before engine `msg-lqg 3`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub settings: Option<serde_json::Value>,
    /// A CDS Hooks call: its request as received, without `fhirAuthorization`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cds_request: Option<serde_json::Value>,
}

/// The answer for a stored recommendation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecommendationResponse {
    /// UUID.
    pub id: String,
    /// RFC 3339, UTC.
    pub created_at: String,
    /// The recommendation.
    #[serde(flatten)]
    pub recommendation: Recommendation,
    /// Its place in the audit chain.
    pub audit: AuditRef,
}

impl RecommendationResponse {
    /// The answer for a record at `audit`.
    pub fn new(record: RecommendationRecord, audit: AuditRef) -> Self {
        RecommendationResponse {
            id: record.id,
            created_at: record.created_at,
            recommendation: record.recommendation,
            audit,
        }
    }
}

/// `GET /v1/recommendations/{id}`: the recommendation, its input window and its feedback.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RecommendationDetail {
    /// The recommendation.
    #[serde(flatten)]
    pub response: RecommendationResponse,
    /// The window as received.
    pub window: serde_json::Value,
    /// Every feedback, oldest first; a corrected one names its correction.
    pub feedback: Vec<FeedbackView>,
}

/// A page of recommendations.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Page {
    /// Newest first.
    pub items: Vec<RecommendationResponse>,
    /// The next page's cursor; `null` on the last page.
    pub next_cursor: Option<String>,
}

/// Which advice a clinician followed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Arm {
    /// The controller's rate (`lqg`).
    Lqg,
    /// The chart's rate.
    Protocol,
}

/// Feedback as posted.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FeedbackRequest {
    /// `accepted` or `overridden` (checked with the other fields, so that every problem is said).
    pub outcome: String,
    /// The advice accepted; may be left out when `rate_given_u_per_h` matches one advice.
    #[serde(default)]
    pub arm: Option<Arm>,
    /// The rate set (U/h); required for an override.
    #[serde(default)]
    pub rate_given_u_per_h: Option<f64>,
    /// Why; required for an override.
    #[serde(default)]
    pub reason: Option<String>,
    /// The id of the current feedback this one corrects; required once feedback exists.
    #[serde(default)]
    pub corrects: Option<String>,
}

/// What a feedback says of its recommendation's advice. The store copies it into the
/// `outcome` column, which the auditor's filters and counts read; the chain's verification
/// checks the copy against the record.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FeedbackOutcome {
    /// An advice was followed.
    Accepted,
    /// Both advices were overridden.
    Overridden,
}

impl FeedbackOutcome {
    /// The name, as stored and sent.
    pub fn as_str(self) -> &'static str {
        match self {
            FeedbackOutcome::Accepted => "accepted",
            FeedbackOutcome::Overridden => "overridden",
        }
    }

    /// Parses a stored or sent name.
    pub fn parse(s: &str) -> Option<FeedbackOutcome> {
        [FeedbackOutcome::Accepted, FeedbackOutcome::Overridden].into_iter().find(|o| o.as_str() == s)
    }
}

/// The facade a feedback came through, when not the REST API.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Via {
    /// A CDS Hooks feedback call.
    #[serde(rename = "cds-hooks")]
    CdsHooks,
    /// The recommendation page's form.
    #[serde(rename = "ui")]
    Ui,
}

/// The audit record of a feedback.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeedbackRecord {
    /// UUID.
    pub id: String,
    /// Always `feedback`.
    pub kind: String,
    /// The recommendation fed back on.
    pub recommendation_id: String,
    /// RFC 3339, UTC.
    pub created_at: String,
    /// The caller's key id.
    pub key_id: String,
    /// The key's user label, when it has one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub user: Option<String>,
    /// The request id.
    pub request_id: String,
    /// `accepted` or `overridden`.
    pub outcome: FeedbackOutcome,
    /// The advice accepted (records before this field existed have none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub arm: Option<Arm>,
    /// The rate set (U/h).
    pub rate_given_u_per_h: Option<f64>,
    /// Why.
    pub reason: Option<String>,
    /// The feedback this one corrects.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub corrects: Option<String>,
    /// How it came: `cds-hooks` for a CDS Hooks feedback call, `ui` for the page's form (absent
    /// for the REST API).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub via: Option<Via>,
    /// CDS Hooks: the EHR's `outcomeTimestamp`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub outcome_timestamp: Option<String>,
    /// CDS Hooks: the suggestions accepted (their uuids).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub accepted_suggestions: Vec<String>,
}

/// A feedback as answered.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FeedbackView {
    /// UUID.
    pub id: String,
    /// The recommendation fed back on.
    pub recommendation_id: String,
    /// RFC 3339, UTC.
    pub created_at: String,
    /// The caller's key id.
    pub key_id: String,
    /// The key's user label, when it has one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub user: Option<String>,
    /// The request id.
    pub request_id: String,
    /// `accepted` or `overridden`.
    pub outcome: FeedbackOutcome,
    /// The advice accepted.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub arm: Option<Arm>,
    /// The rate set (U/h).
    pub rate_given_u_per_h: Option<f64>,
    /// Why.
    pub reason: Option<String>,
    /// The feedback this one corrects.
    pub corrects: Option<String>,
    /// The feedback that corrected this one; `null` for the current one.
    pub superseded_by: Option<String>,
    /// Its place in the audit chain.
    pub audit: AuditRef,
}

impl FeedbackView {
    /// The answer for a feedback record at `audit`.
    pub fn new(r: FeedbackRecord, audit: AuditRef, superseded_by: Option<String>) -> Self {
        FeedbackView {
            id: r.id,
            recommendation_id: r.recommendation_id,
            created_at: r.created_at,
            key_id: r.key_id,
            user: r.user,
            request_id: r.request_id,
            outcome: r.outcome,
            arm: r.arm,
            rate_given_u_per_h: r.rate_given_u_per_h,
            reason: r.reason,
            corrects: r.corrects,
            superseded_by,
            audit,
        }
    }
}

/// `GET /v1/audit/verify`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct VerifyResponse {
    /// True when the chain holds as far as it was checked.
    pub ok: bool,
    /// Records that hold: those verified before and those checked now.
    pub records: i64,
    /// Records verified by an earlier verification, from whose head this one started (0 for a
    /// full verification).
    pub verified_from: i64,
    /// False when this call stopped at its budget of rows before the log's end (call again, or
    /// run a full verification as a job).
    pub complete: bool,
    /// Head hash (or the hash before the break).
    pub head: String,
    /// The first sequence number that does not hold.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub first_broken_sequence: Option<i64>,
    /// Why it does not hold.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
}
