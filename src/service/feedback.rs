//! Feedback on a recommendation: accepted (naming the advice followed) or overridden (with the
//! rate given and why). One feedback is current at a time; a later one must say which feedback
//! it corrects, and the history keeps both, each correction naming the one it replaced.

use time::OffsetDateTime;

use super::{Caller, RequestContext, Service, ServiceError, audit_ref, parse_content, recommendation_of, rfc3339};
use crate::digest::sha256;
use crate::keys::Role;
use crate::store::AuditLog;
use crate::store::{Appended, Kind, NewRecord, Precondition, StoredRecord};
use crate::window::{FieldIssue, WindowError, deserialize_with_pointer};
use crate::wire::{
    Arm, AuditRef, FeedbackOutcome, FeedbackRecord, FeedbackRequest, FeedbackView, LqgSection, RecommendationRecord,
    Via,
};

/// Rates within this of an advised rate match it (U/h): half the finest pump increment.
const RATE_MATCH_U_PER_H: f64 = 0.05;
/// Longest reason.
const MAX_REASON_CHARS: usize = 1000;

fn issue(issues: &mut Vec<FieldIssue>, pointer: &str, code: &'static str, message: impl Into<String>) {
    issues.push(FieldIssue { pointer: pointer.into(), code, message: message.into() });
}

/// A clinician's feedback as it comes: a JSON body (the REST API), or already read (a page's
/// form).
#[derive(Debug, Clone, PartialEq)]
pub enum FeedbackInput<'a> {
    /// The body, read (and refused with the field named) only after the caller's role.
    Json(&'a [u8]),
    /// The request, built by a facade from its form.
    Typed(FeedbackRequest),
}

/// Reads a feedback body: malformed JSON is a 400 naming where it broke, a field of the wrong
/// kind a 422 naming the field.
fn parse_feedback(body: &[u8]) -> Result<FeedbackRequest, ServiceError> {
    deserialize_with_pointer(body).map_err(|e| match e {
        WindowError::Invalid(issues) => invalid(issues),
        malformed => ServiceError::Window(malformed),
    })
}

/// The checks that need no recommendation: outcome, rate range (at most the service's cap,
/// `max_rate_u_per_h`: a rate above it is a typo, and no advice of this service reaches it),
/// reason.
pub fn feedback_issues(req: &FeedbackRequest, max_rate_u_per_h: f64) -> Vec<FieldIssue> {
    let mut issues = Vec::new();
    let outcome = FeedbackOutcome::parse(&req.outcome);
    let overridden = outcome == Some(FeedbackOutcome::Overridden);
    if outcome.is_none() {
        issue(&mut issues, "/outcome", "invalid_outcome", "outcome must be \"accepted\" or \"overridden\"");
    }
    match req.rate_given_u_per_h {
        Some(r) if !(r.is_finite() && (0.0..=max_rate_u_per_h).contains(&r)) => issue(
            &mut issues,
            "/rate_given_u_per_h",
            "out_of_range",
            format!("the rate given must be 0-{max_rate_u_per_h} U/h, the service's cap"),
        ),
        None if overridden => issue(&mut issues, "/rate_given_u_per_h", "required", "an override needs the rate given"),
        _ => {}
    }
    match req.reason.as_deref().map(str::trim) {
        Some(r) if r.is_empty() || r.chars().count() > MAX_REASON_CHARS => {
            issue(&mut issues, "/reason", "invalid_reason", format!("reason must be 1-{MAX_REASON_CHARS} characters"))
        }
        None if overridden => issue(&mut issues, "/reason", "required", "an override needs a reason"),
        _ => {}
    }
    if overridden && req.arm.is_some() {
        issue(&mut issues, "/arm", "arm_with_override", "an override follows neither advice; leave out arm");
    }
    issues
}

/// For an acceptance: the arm and rate it stands for, checked against what was advised.
fn accepted_arm(
    req: &FeedbackRequest,
    rec: &RecommendationRecord,
    issues: &mut Vec<FieldIssue>,
) -> (Option<Arm>, Option<f64>) {
    let lqg = match &rec.recommendation.lqg {
        LqgSection::Available { rate_u_per_h, .. } => Some(*rate_u_per_h),
        LqgSection::Unavailable { .. } => None,
    };
    let protocol = rec.recommendation.protocol.rate_u_per_h;
    let advised = |arm: Arm| match arm {
        Arm::Lqg => lqg,
        Arm::Protocol => Some(protocol),
    };
    let matches = |a: f64, b: f64| (a - b).abs() <= RATE_MATCH_U_PER_H;
    let lqg_text = lqg.map_or("unavailable".to_string(), |r| format!("{r} U/h"));
    match (req.arm, req.rate_given_u_per_h) {
        (Some(Arm::Lqg), _) if lqg.is_none() => {
            issue(issues, "/arm", "arm_unavailable", "the model's advice was unavailable for this recommendation");
            (None, None)
        }
        (Some(arm), Some(rate)) => {
            let want = advised(arm).unwrap_or(protocol);
            if !matches(rate, want) {
                issue(
                    issues,
                    "/rate_given_u_per_h",
                    "rate_does_not_match_arm",
                    format!(
                        "{rate} U/h is not the {} advice of {want} U/h; if another rate was set, send an override",
                        if arm == Arm::Lqg { "model's" } else { "protocol's" }
                    ),
                );
            }
            (Some(arm), Some(want))
        }
        (Some(arm), None) => (Some(arm), advised(arm)),
        (None, Some(rate)) => {
            let by_lqg = lqg.is_some_and(|l| matches(rate, l));
            let by_protocol = matches(rate, protocol);
            match (by_lqg, by_protocol) {
                (true, false) => (Some(Arm::Lqg), lqg),
                (false, true) => (Some(Arm::Protocol), Some(protocol)),
                // Both advices were the same rate: which one was followed cannot be told.
                (true, true) => (None, Some(protocol)),
                (false, false) => {
                    issue(
                        issues,
                        "/rate_given_u_per_h",
                        "rate_matches_no_advice",
                        format!(
                            "{rate} U/h matches neither advice (model: {lqg_text}, protocol: {protocol} U/h); name the arm accepted, or send an override with the reason"
                        ),
                    );
                    (None, None)
                }
            }
        }
        (None, None) => {
            issue(
                issues,
                "/arm",
                "required",
                "an acceptance names the advice accepted (\"arm\": \"lqg\" or \"protocol\") or the rate given",
            );
            (None, None)
        }
    }
}

fn invalid(issues: Vec<FieldIssue>) -> ServiceError {
    ServiceError::Invalid {
        code: "invalid_feedback",
        detail: format!("{} issue(s), first at {}: {}", issues.len(), issues[0].pointer, issues[0].message),
        issues,
    }
}

/// The feedback records of a recommendation as answered, oldest first, each corrected one
/// naming the feedback that corrected it.
pub(super) fn history(stored: Vec<StoredRecord>) -> Result<Vec<FeedbackView>, ServiceError> {
    let records = stored
        .iter()
        .map(|s| Ok((parse_content::<FeedbackRecord>(s)?, audit_ref(s))))
        .collect::<Result<Vec<_>, ServiceError>>()?;
    let superseded_by =
        |id: &str| records.iter().find(|(r, _)| r.corrects.as_deref() == Some(id)).map(|(r, _)| r.id.clone());
    Ok(records.iter().map(|(r, a)| FeedbackView::new(r.clone(), a.clone(), superseded_by(&r.id))).collect())
}

impl Service {
    /// Appends a clinician's feedback on a recommendation, through the facade `via` (`None`:
    /// the REST API). A later feedback must name the current one in `corrects`.
    pub async fn feedback(
        &self,
        caller: &Caller,
        ctx: RequestContext,
        id: &str,
        input: FeedbackInput<'_>,
        via: Option<Via>,
        now: OffsetDateTime,
    ) -> Result<FeedbackView, ServiceError> {
        caller.require(&[Role::Clinician], "give feedback")?;
        super::valid_uuid(id)?;
        // What the record keeps of the request: the SHA-256 of the body, or of a form's
        // request as JSON.
        let (req, request_sha256) = match input {
            FeedbackInput::Json(body) => (parse_feedback(body)?, sha256(body)),
            FeedbackInput::Typed(req) => {
                let json = serde_json::to_vec(&req).map_err(|e| ServiceError::Corrupt(e.to_string()))?;
                (req, sha256(&json))
            }
        };
        let mut issues = feedback_issues(&req, self.engine().settings.envelope.max_rate_u_per_h);
        let stored = recommendation_of(self.store().get(id).await?)?;
        let rec: RecommendationRecord = parse_content(&stored)?;
        let outcome = FeedbackOutcome::parse(&req.outcome);
        let (arm, rate) = if outcome == Some(FeedbackOutcome::Accepted) && issues.is_empty() {
            accepted_arm(&req, &rec, &mut issues)
        } else {
            (None, req.rate_given_u_per_h)
        };
        let current = self.store().feedback_for(id).await?.last().map(|f| f.record_id.clone());
        if current.is_none() && req.corrects.is_some() {
            issue(&mut issues, "/corrects", "nothing_to_correct", "this recommendation has no feedback to correct");
        }
        let Some(outcome) = outcome.filter(|_| issues.is_empty()) else {
            return Err(invalid(issues));
        };
        if current.is_some() && req.corrects != current {
            return Err(ServiceError::FeedbackConflict { current });
        }
        let record = FeedbackRecord {
            id: uuid::Uuid::new_v4().to_string(),
            kind: Kind::Feedback.as_str().into(),
            recommendation_id: id.to_string(),
            created_at: rfc3339(now),
            key_id: caller.key_id.clone(),
            user: caller.user.clone(),
            request_id: ctx.request_id.clone(),
            outcome,
            arm,
            rate_given_u_per_h: rate,
            reason: req.reason.map(|r| r.trim().to_string()),
            corrects: req.corrects,
            via,
            outcome_timestamp: None,
            accepted_suggestions: Vec::new(),
        };
        self.append_feedback(record, ctx, Some(request_sha256), current).await
    }
}

impl Service {
    /// Appends a feedback record on condition that `current` is still the latest feedback of
    /// its recommendation (another one committed meanwhile is a conflict, not a fork).
    async fn append_feedback(
        &self,
        record: FeedbackRecord,
        ctx: RequestContext,
        request_sha256: Option<String>,
        current: Option<String>,
    ) -> Result<FeedbackView, ServiceError> {
        let appended = self
            .store()
            .append(NewRecord {
                kind: Kind::Feedback,
                record_id: record.id.clone(),
                recommendation_id: record.recommendation_id.clone(),
                patient_id: None,
                protocol: None,
                decision_time_ms: None,
                outcome: Some(record.outcome),
                created_at: record.created_at.clone(),
                key_id: record.key_id.clone(),
                request_id: ctx.request_id,
                idempotency_key: None,
                request_sha256,
                precondition: Some(Precondition::LatestFeedback(current)),
                record_json: serde_json::to_string(&record).map_err(|_| ServiceError::Corrupt(record.id.clone()))?,
            })
            .await?;
        match appended {
            Appended::New { sequence, hash } => Ok(FeedbackView::new(record, AuditRef { sequence, hash }, None)),
            Appended::PreconditionFailed { latest_feedback } => {
                Err(ServiceError::FeedbackConflict { current: latest_feedback })
            }
            Appended::Existing(_) => Err(ServiceError::Corrupt(record.id)),
        }
    }
}

/// One CDS Hooks feedback item (`spec/interop.md`): on the card whose uuid is the
/// recommendation's id.
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
#[serde(rename_all = "camelCase")]
pub struct CdsFeedback {
    /// The card's uuid.
    pub card: String,
    /// `accepted` or `overridden`.
    pub outcome: String,
    /// The suggestions accepted.
    #[serde(default)]
    pub accepted_suggestions: Vec<CdsSuggestionRef>,
    /// Why it was overridden.
    #[serde(default)]
    pub override_reason: Option<CdsOverrideReason>,
    /// When the clinician acted.
    pub outcome_timestamp: String,
}

/// `acceptedSuggestions[]`.
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
pub struct CdsSuggestionRef {
    /// The suggestion's uuid.
    pub id: String,
}

/// `overrideReason`.
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
#[serde(rename_all = "camelCase")]
pub struct CdsOverrideReason {
    /// The coded reason.
    #[serde(default)]
    pub reason: Option<serde_json::Value>,
    /// Free text.
    #[serde(default)]
    pub user_comment: Option<String>,
}

impl Service {
    /// Appends a CDS Hooks feedback, idempotently: the same item again (card, outcome,
    /// timestamp, suggestions) gives the feedback already stored; a different one corrects the
    /// current feedback (an EHR cannot name our ids).
    pub async fn cds_feedback(
        &self,
        caller: &Caller,
        ctx: RequestContext,
        f: CdsFeedback,
        now: OffsetDateTime,
    ) -> Result<FeedbackView, ServiceError> {
        caller.require(&[Role::Integration], "send CDS feedback")?;
        super::valid_uuid(&f.card)?;
        let mut issues = Vec::new();
        let outcome = FeedbackOutcome::parse(&f.outcome);
        if outcome.is_none() {
            issue(&mut issues, "/outcome", "invalid_outcome", "outcome must be \"accepted\" or \"overridden\"");
        }
        if OffsetDateTime::parse(&f.outcome_timestamp, &time::format_description::well_known::Rfc3339).is_err() {
            issue(&mut issues, "/outcomeTimestamp", "invalid_time", "outcomeTimestamp must be RFC 3339 with an offset");
        }
        let Some(outcome) = outcome.filter(|_| issues.is_empty()) else {
            return Err(invalid(issues));
        };
        let stored = recommendation_of(self.store().get(&f.card).await?)?;
        let rec: RecommendationRecord = parse_content(&stored)?;
        let accepted: Vec<String> = f.accepted_suggestions.iter().map(|s| s.id.clone()).collect();
        let history = self.store().feedback_for(&f.card).await?;
        for (k, s) in history.iter().enumerate() {
            let r: FeedbackRecord = parse_content(s)?;
            if r.via == Some(Via::CdsHooks)
                && r.outcome == outcome
                && r.outcome_timestamp.as_deref() == Some(f.outcome_timestamp.as_str())
                && r.accepted_suggestions == accepted
            {
                let superseded_by = history.get(k + 1).map(|n| n.record_id.clone());
                return Ok(FeedbackView::new(r, AuditRef { sequence: s.seq, hash: s.hash.clone() }, superseded_by));
            }
        }
        let current = history.last().map(|s| s.record_id.clone());
        // Accepting the suggestion sets the model's rate; an acknowledged card or an override
        // says nothing of the rate set.
        let lqg = match &rec.recommendation.lqg {
            LqgSection::Available { rate_u_per_h, .. } => Some(*rate_u_per_h),
            LqgSection::Unavailable { .. } => None,
        };
        let (arm, rate) = if outcome == FeedbackOutcome::Accepted && !accepted.is_empty() {
            (Some(Arm::Lqg), lqg)
        } else {
            (None, None)
        };
        let reason = f.override_reason.as_ref().map(|o| {
            let coded = o.reason.as_ref().and_then(|r| r.get("display").or(r.get("code"))).and_then(|v| v.as_str());
            [coded, o.user_comment.as_deref()].into_iter().flatten().collect::<Vec<_>>().join(": ")
        });
        let record = FeedbackRecord {
            id: uuid::Uuid::new_v4().to_string(),
            kind: Kind::Feedback.as_str().into(),
            recommendation_id: f.card.clone(),
            created_at: rfc3339(now),
            key_id: caller.key_id.clone(),
            user: caller.user.clone(),
            request_id: ctx.request_id.clone(),
            outcome,
            arm,
            rate_given_u_per_h: rate,
            reason: reason
                .filter(|r| !r.is_empty())
                .or_else(|| (outcome == FeedbackOutcome::Overridden).then(|| "overridden in the EHR".into())),
            corrects: current.clone(),
            via: Some(Via::CdsHooks),
            outcome_timestamp: Some(f.outcome_timestamp.clone()),
            accepted_suggestions: accepted,
        };
        self.append_feedback(record, ctx, None, current).await
    }
}
