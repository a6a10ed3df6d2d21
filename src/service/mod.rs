//! The application layer: every entry point hands it a request and the caller, and it
//! validates, decides, audits through the store's ports ([`crate::store::AuditLog`] and the
//! others) and returns a
//! typed answer. Facades (the REST handlers in [`crate::api`], the CDS Hooks service in
//! [`crate::cds`], the pages in [`crate::ui`] and the `recommend` command) translate to and from
//! it; they never decide.
//!
//! A window's path, from any entry point:
//!
//! 1. [`advise`] — the one function every entry point calls: parse the body once
//!    ([`parse_request`]), validate ([`Window::from_request`]), check `decision_time` against the
//!    clock when there is one ([`check_clock`]), decide ([`advice::advise`]) and build the wire
//!    form ([`Recommendation::new`]). No I/O: `recommend` calls it directly.
//! 2. [`Service::recommend`] — the service's use of it: idempotency, [`advise`] off the async
//!    runtime, the typed audit record, [`AuditLog::append`](crate::store::AuditLog::append),
//!    the typed response.
//!
//! "Now" is an argument, never read here, so tests can pin it.

mod admin;
mod callers;
mod cds;
mod feedback;
mod heads;
mod pages;
pub mod prior;
mod sessions;
mod verify;

use std::sync::Arc;

use time::OffsetDateTime;

use crate::advice::{self, AdviceError, AdviceSettings};
use crate::control::{Provenance, shipped_provenance};
use crate::digest::sha256;
use crate::fhir::{self, BundleContext, Formulas};
use crate::keys::Role;
use crate::local_time::WardZone;
use crate::model::{Prior, PriorProvenance};
use crate::protocol::Charts;
use crate::store::ports::*;
use crate::store::{Appended, NewRecord, Store, StoreError, StoredRecord};
// The queries' and rows' value types are the service's vocabulary too: facades name them here.
pub use crate::store::{
    AccessEntry, AccessFilter, AccessRow, FeedbackOutcome, Kind, ListFilter, OutcomeCount, OutcomeFilter,
};
pub use crate::store::{VerificationRow, WriterMetrics};
use crate::window::{FieldIssue, Warning, Window, WindowError, WindowRequest, parse_request};
use crate::wire::{
    AuditRef, Content, FeedbackView, Page, Recommendation, RecommendationDetail, RecommendationRecord,
    RecommendationResponse,
};

pub use admin::Admin;
pub use callers::{KEY_CACHE_TTL, KeyProblem};
pub use cds::{CdsAnswer, CdsCall, CdsRefusal, Hook, PrefetchSource};
pub use feedback::{CdsFeedback, CdsOverrideReason, CdsSuggestionRef, FeedbackInput, feedback_issues};
pub use heads::HeadSigning;
pub use pages::{AuditExport, START_PAGE_ROWS, WithFeedback};
pub use sessions::{
    NewSession, SESSION_IDLE_MS, SESSION_MAX_MS, Session, SessionEnded, Viewed, csrf_matches, csrf_token, login_secret,
};
pub use verify::{ROWS_PER_CALL, VerifyJobView};

/// A `decision_time` further ahead of the clock than this is refused (min).
pub const MAX_DECISION_AHEAD_MIN: i64 = 5;
/// A `decision_time` further behind the clock than this is flagged (min).
pub const DECISION_BEHIND_WARNING_MIN: i64 = 60;

pub use crate::units::rfc3339;

/// What the engine needs: the charts, the settings, and for FHIR input the formula table.
#[derive(Debug, Clone)]
pub struct Engine {
    /// Loaded charts.
    pub charts: Charts,
    /// Fit, controller and envelope settings.
    pub settings: AdviceSettings,
    /// Carbohydrate content of enteral formulas, for FHIR NutritionOrders.
    pub formulas: Formulas,
    /// The ward's time zone, for every time a person reads (cards, pages, the picture).
    pub zone: WardZone,
    /// Where the risk settings in force came from (`--risk-settings`, or the shipped default);
    /// recorded with every audit record.
    pub risk_provenance: Provenance,
    /// Where the ward's prior in the settings came from (`--prior`), recorded with every audit
    /// record; `None` without a prior.
    pub prior_provenance: Option<PriorProvenance>,
}

impl Engine {
    /// The charts and settings, with an empty formula table, times read in UTC, the risk
    /// settings' provenance the shipped default's.
    pub fn new(charts: Charts, settings: AdviceSettings) -> Self {
        Engine {
            charts,
            settings,
            formulas: Formulas::default(),
            zone: WardZone::default(),
            risk_provenance: shipped_provenance(),
            prior_provenance: None,
        }
    }

    /// This engine with the ward's prior of a prior file: maximum-a-posteriori fits and the
    /// envelope's limits for them ([`AdviceSettings::with_prior`]).
    pub fn with_prior(self, prior: Prior, provenance: PriorProvenance) -> Self {
        Engine { settings: self.settings.with_prior(prior), prior_provenance: Some(provenance), ..self }
    }

    /// This engine with the prior a command chose ([`PriorInUse::apply`]), where it applies to
    /// the engine's controller, and its provenance then.
    pub fn with_prior_in_use(self, prior: &crate::advice::PriorInUse) -> Self {
        if !prior.applies_to(self.settings.controller.kind()) {
            return self;
        }
        Engine { settings: prior.apply(self.settings), prior_provenance: Some(prior.provenance.clone()), ..self }
    }

    /// The settings as the audit record keeps them: fit, controller (with its risk settings)
    /// and envelope, and the risk settings' provenance.
    pub fn settings_record(&self) -> Option<serde_json::Value> {
        let mut value = serde_json::to_value(self.settings).ok()?;
        if let Some(map) = value.as_object_mut() {
            map.insert("risk_settings_provenance".into(), serde_json::to_value(&self.risk_provenance).ok()?);
            if let Some(prior) = &self.prior_provenance {
                map.insert("prior_provenance".into(), serde_json::to_value(prior).ok()?);
            }
        }
        Some(value)
    }
}

/// A window as a caller sends it.
#[derive(Debug, Clone, PartialEq)]
// The mapped window is the common CDS case and is moved once into the advice; boxing it would
// only add an allocation per call.
#[allow(clippy::large_enum_variant)]
pub enum WindowInput {
    /// The native window JSON.
    Json(Vec<u8>),
    /// A FHIR R4 Bundle with the decision time and chart given beside it.
    Fhir {
        /// The Bundle's bytes.
        bundle: Vec<u8>,
        /// Decision time and chart.
        context: BundleContext,
    },
    /// A CDS call's Bundle, already read into the native window (the card needs the window's
    /// facts), with the call's request.
    Mapped {
        /// The window and the mapping's warnings.
        mapped: fhir::Mapped,
        /// The hook request without `fhirAuthorization`: what the record keeps and what
        /// idempotency compares (the decision time is the service's clock, so not the Bundle).
        cds_request: serde_json::Value,
        /// The rate of the order being signed (CDS Hooks order-sign), whose risk the
        /// recommendation then gives beside the advice.
        ordered_rate_u_per_h: Option<f64>,
    },
}

impl WindowInput {
    /// SHA-256 of everything that makes the request: the body, and for a Bundle the decision
    /// time and chart (so that idempotency compares them too).
    fn sha256(&self) -> String {
        match self {
            WindowInput::Json(b) => sha256(b),
            WindowInput::Mapped { cds_request, .. } => sha256(cds_request.to_string().as_bytes()),
            WindowInput::Fhir { bundle, context } => {
                let mut all = bundle.clone();
                all.extend_from_slice(b"\n");
                all.extend_from_slice(context.decision_time.as_bytes());
                all.extend_from_slice(b"\n");
                all.extend_from_slice(context.protocol.as_bytes());
                sha256(&all)
            }
        }
    }
}

/// A page's cursor, as the service gives it: `s` and the sequence number of the page's last
/// row; the next page holds the rows before that one.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Cursor(i64);

impl Cursor {
    /// Reads a cursor this service gave; `None` for anything else.
    pub fn parse(text: &str) -> Option<Cursor> {
        text.strip_prefix('s')?.parse::<i64>().ok().filter(|n| *n > 0).map(Cursor)
    }

    /// The cursor of the page whose rows come before sequence number `seq`.
    pub fn before(seq: i64) -> Cursor {
        Cursor(seq)
    }

    /// The sequence number the next page's rows come before.
    pub fn before_seq(self) -> i64 {
        self.0
    }
}

impl std::fmt::Display for Cursor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "s{}", self.0)
    }
}

/// The authenticated caller.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Caller {
    /// The key's public id.
    pub key_id: String,
    /// Its role.
    pub role: Role,
    /// The person the key is labelled with, if any.
    pub user: Option<String>,
}

impl Caller {
    /// Refuses unless the caller has one of `roles`.
    pub fn require(&self, roles: &[Role], action: &'static str) -> Result<(), ServiceError> {
        if roles.contains(&self.role) {
            Ok(())
        } else {
            Err(ServiceError::Forbidden { role: self.role.as_str(), action })
        }
    }
}

/// Everything the application layer can refuse or fail with. [`crate::http::ApiError`] maps
/// each to a status in one place.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// The window is malformed (400) or invalid (422).
    #[error(transparent)]
    Window(#[from] WindowError),
    /// A small body (feedback) is invalid (422).
    #[error("{detail}")]
    Invalid {
        /// Stable code.
        code: &'static str,
        /// In words.
        detail: String,
        /// Offending fields.
        issues: Vec<FieldIssue>,
    },
    /// A known caller whose role may not do this.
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
    /// Feedback exists and the new one does not say it corrects the current one.
    #[error("{}", match .current {
        Some(id) => format!("this recommendation already has feedback {id}; to correct it, send \"corrects\": \"{id}\""),
        None => "this recommendation has no feedback to correct; leave out \"corrects\"".to_string(),
    })]
    FeedbackConflict {
        /// The current feedback's id.
        current: Option<String>,
    },
    /// A bearer key that is unknown, revoked or expired.
    #[error("{}", match .0 {
        KeyProblem::Unknown => "the key is not a key of this service (unknown, revoked or mistyped)",
        KeyProblem::Withdrawn(crate::keys::KeyRefusal::Revoked) => "this key was revoked; ask for a new one",
        KeyProblem::Withdrawn(crate::keys::KeyRefusal::Expired) => "this key has expired; ask for a new one",
    })]
    Key(KeyProblem),
    /// A CDS call refused: its token already used, not a hook call, or its data unobtainable.
    #[error(transparent)]
    Cds(CdsRefusal),
    /// The store failed; nothing was stored.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// The engine failed on a valid window: a defect.
    #[error(transparent)]
    Engine(#[from] AdviceError),
    /// A stored record does not read back: a defect or a damaged database.
    #[error("stored record {0} does not read back")]
    Corrupt(String),
    /// The engine's worker thread failed.
    #[error("the engine's worker failed: {0}")]
    Worker(#[from] tokio::task::JoinError),
    /// Signing the log's head failed, or the chain does not verify to it: nothing was signed.
    #[error("signed heads: {0}")]
    Signing(String),
}

/// A stored recommendation as the pages show it.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordView {
    /// The audit record (the window as received, the answer, who posted it).
    pub record: RecommendationRecord,
    /// Its place in the chain.
    pub audit: AuditRef,
    /// Every feedback, oldest first.
    pub feedback: Vec<FeedbackView>,
}

/// A window and its recommendation, as [`advise`] gives them.
#[derive(Debug, Clone, PartialEq)]
pub struct Advised {
    /// The validated window.
    pub window: Window,
    /// The wire form of the advice.
    pub recommendation: Recommendation,
}

/// Why a list's time range is refused, if it is: `from` must come before `to` (the same rule
/// for the API and the pages).
pub fn time_range_issue(from_ms: Option<i64>, to_ms: Option<i64>) -> Option<&'static str> {
    match (from_ms, to_ms) {
        (Some(f), Some(t)) if f >= t => Some("the range is empty: from must be earlier than to"),
        _ => None,
    }
}

/// Checks `window.decision_time` against `now`: more than [`MAX_DECISION_AHEAD_MIN`] ahead is
/// refused (`decision_time_in_future`), more than [`DECISION_BEHIND_WARNING_MIN`] behind gives
/// the warning `decision_time_in_past`. The retrospective commands never call this.
pub fn check_clock(window: &mut Window, now: OffsetDateTime) -> Result<(), WindowError> {
    let ahead = window.decision_time - now;
    if ahead > time::Duration::minutes(MAX_DECISION_AHEAD_MIN) {
        return Err(WindowError::single(
            "/decision_time",
            "decision_time_in_future",
            format!(
                "decision_time is {:.0} min ahead of the service's clock ({}); advice is for now, not for later: send the time the nurse acts, with its UTC offset",
                ahead.as_seconds_f64() / 60.0,
                rfc3339(now)
            ),
        ));
    }
    let behind = -ahead;
    if behind > time::Duration::minutes(DECISION_BEHIND_WARNING_MIN) {
        window.warnings.push(Warning {
            code: "decision_time_in_past",
            message: format!(
                "decision_time is {:.1} h behind the service's clock: this advice is for that past moment, not for now; check the time and its UTC offset",
                behind.as_seconds_f64() / 3600.0
            ),
        });
    }
    Ok(())
}

/// The one path of a window, for every entry point: parse once, validate, check the clock
/// (when `now` is given), decide and build the wire form. Pure: no I/O, no clock.
///
/// # Examples
///
/// ```
/// use glycemic_cds::service::{Engine, advise};
/// use glycemic_cds::protocol::Charts;
/// let engine = Engine::new(Charts::shipped(), Default::default());
/// let body = std::fs::read("examples/window-typical.json").unwrap();
/// let advised = advise(&engine, &body, None).unwrap();
/// assert_eq!(advised.recommendation.protocol.id, "A");
/// ```
pub fn advise(engine: &Engine, body: &[u8], now: Option<OffsetDateTime>) -> Result<Advised, ServiceError> {
    let request = parse_request(body).map_err(|e| fhir_hint(body).unwrap_or(e))?;
    advise_window(engine, Window::from_request(request, &engine.charts)?, now, None)
}

/// A FHIR resource sent as a native window gets a refusal that says how to send it.
fn fhir_hint(body: &[u8]) -> Option<WindowError> {
    #[derive(serde::Deserialize)]
    struct Probe {
        #[serde(rename = "resourceType")]
        resource_type: String,
    }
    let probe: Probe = serde_json::from_slice(body).ok()?;
    Some(WindowError::single(
        "/resourceType",
        "fhir_resource_as_window",
        format!(
            "this is a FHIR {}, not a patient window: post a Bundle as application/fhir+json with ?decision_time=...&protocol=... (recommend: --decision-time and --protocol)",
            probe.resource_type
        ),
    ))
}

/// [`advise`] for any input: a FHIR Bundle is read into the native window first (its records
/// keeping their sources, its assumptions added to the warnings). Returns the window JSON that
/// the audit record stores: the body as received for native input, the window read from the
/// Bundle for FHIR input.
pub fn advise_input(
    engine: &Engine,
    input: WindowInput,
    now: Option<OffsetDateTime>,
) -> Result<(Advised, Vec<u8>), ServiceError> {
    match input {
        WindowInput::Json(body) => Ok((advise(engine, &body, now)?, body)),
        WindowInput::Fhir { bundle, context, .. } => {
            advise_mapped(engine, fhir::to_window(&bundle, &context, &engine.formulas)?, now, None)
        }
        WindowInput::Mapped { mapped, ordered_rate_u_per_h, .. } => {
            advise_mapped(engine, mapped, now, ordered_rate_u_per_h)
        }
    }
}

/// The advice on a window read from a Bundle, and the window's JSON as stored.
fn advise_mapped(
    engine: &Engine,
    mapped: fhir::Mapped,
    now: Option<OffsetDateTime>,
    ordered_rate_u_per_h: Option<f64>,
) -> Result<(Advised, Vec<u8>), ServiceError> {
    let json = serde_json::to_vec(&mapped.request).map_err(|e| ServiceError::Corrupt(e.to_string()))?;
    let mut window = Window::from_request(mapped.request, &engine.charts)?;
    window.warnings.extend(mapped.warnings);
    Ok((advise_window(engine, window, now, ordered_rate_u_per_h)?, json))
}

/// The one path from a validated window: clock check, decision, wire form.
fn advise_window(
    engine: &Engine,
    mut window: Window,
    now: Option<OffsetDateTime>,
    ordered_rate_u_per_h: Option<f64>,
) -> Result<Advised, ServiceError> {
    if let Some(now) = now {
        check_clock(&mut window, now)?;
    }
    // Validation refused unknown protocols, so the chart is there.
    let chart = engine.charts.get(&window.protocol_id).ok_or_else(|| {
        WindowError::single("/protocol", "unknown_protocol", format!("unknown protocol {:?}", window.protocol_id))
    })?;
    let advice = advice::advise_with_order(&window, chart, &engine.settings, ordered_rate_u_per_h)?;
    let recommendation = Recommendation::new(&window, chart, &advice, &engine.settings, &engine.zone);
    Ok(Advised { window, recommendation })
}

/// Per-request facts the facade knows: the request id and an idempotency key.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RequestContext {
    /// The request id (logged, stored).
    pub request_id: String,
    /// The caller's idempotency key, if sent.
    pub idempotency_key: Option<String>,
}

/// A stored answer, and whether this request stored it (false for an idempotent replay).
#[derive(Debug, Clone, PartialEq)]
pub struct Stored<T> {
    /// The answer.
    pub value: T,
    /// True when this request appended the record.
    pub new: bool,
}

/// The application: the engine and the audit store.
#[derive(Debug, Clone)]
pub struct Service(Arc<Inner>);

#[derive(Debug)]
struct Inner {
    engine: Engine,
    store: Store,
    keys: callers::KeyCache,
    /// Signed heads, when `serve` was given a signing key and a checkpoint file.
    signing: std::sync::OnceLock<heads::HeadSigning>,
    /// Full verifications running or done in this process.
    verify_jobs: verify::VerifyJobs,
}

fn parse_content<T: serde::de::DeserializeOwned>(stored: &StoredRecord) -> Result<T, ServiceError> {
    serde_json::from_str::<Content<T>>(&stored.content)
        .map(|c| c.record)
        .map_err(|_| ServiceError::Corrupt(stored.record_id.clone()))
}

fn audit_ref(stored: &StoredRecord) -> AuditRef {
    AuditRef { sequence: stored.seq, hash: stored.hash.clone() }
}

fn recommendation_of(stored: Option<StoredRecord>) -> Result<StoredRecord, ServiceError> {
    stored.filter(|s| s.kind == Kind::Recommendation.as_str()).ok_or(ServiceError::NotFound("recommendation"))
}

fn valid_uuid(id: &str) -> Result<(), ServiceError> {
    uuid::Uuid::parse_str(id).map(|_| ()).map_err(|_| ServiceError::NotFound("recommendation"))
}

impl Service {
    /// The application over a store.
    pub fn new(store: Store, engine: Engine) -> Self {
        Service(Arc::new(Inner {
            engine,
            store,
            keys: callers::KeyCache::default(),
            signing: Default::default(),
            verify_jobs: Default::default(),
        }))
    }

    /// The engine's charts and settings.
    pub fn engine(&self) -> &Engine {
        &self.0.engine
    }

    /// Opens the audit database a URL names and the application over it; the writer's handle
    /// ends once every clone of the service is dropped and what was queued is committed.
    pub async fn open(url: &str, engine: Engine) -> Result<(Service, tokio::task::JoinHandle<()>), ServiceError> {
        let (store, writer) = crate::store::open(url, crate::store::Opening::CreateIfMissing).await?;
        Ok((Service::new(store, engine), writer))
    }

    /// The audit writer's figures, for `/metrics`.
    pub fn writer_metrics(&self) -> WriterMetrics {
        self.store().writer_metrics()
    }

    /// Writes waiting for the audit writer now.
    pub fn writer_queue(&self) -> usize {
        self.store().writer_queue()
    }

    /// The audit database's size on disk (bytes).
    pub async fn database_bytes(&self) -> Result<i64, ServiceError> {
        Ok(self.store().database_bytes().await?)
    }

    /// True when opening created a new, empty database (a first start).
    pub fn store_created(&self) -> bool {
        self.store().created()
    }

    /// Whether records appended from now on keep their content compressed on disk (zstd; the
    /// chain's hash and every reader see the same text either way).
    pub fn compress_content(&self, on: bool) {
        self.store().compress_content(on)
    }

    /// True when the database is shared by replicas (PostgreSQL): no first-start keys there,
    /// since two replicas starting at once would both make them.
    pub fn store_shared(&self) -> bool {
        self.store().shared()
    }

    /// The audit store (the use cases' only way to storage).
    pub(crate) fn store(&self) -> &Store {
        &self.0.store
    }

    /// True when the audit database answers and its writer runs.
    pub async fn ready(&self) -> bool {
        self.store().ready().await
    }

    /// Where the audit data lives, for the operator (a file's path, or a URL without password).
    pub fn store_location(&self) -> String {
        self.store().location()
    }

    /// Claims a CDS token's one-time id (its issuer and jti, hashed) until `until_s`: false when
    /// any replica accepted the token already.
    pub async fn claim_token(&self, replay_id: &str, until_s: i64, now_s: i64) -> Result<bool, ServiceError> {
        Ok(self.store().claim_once(replay_id, until_s, now_s).await?)
    }

    /// Advises on a window and appends the audit record; answers only after the commit. An
    /// idempotent replay with the same body gives the first answer (`new: false`).
    pub async fn recommend(
        &self,
        caller: &Caller,
        ctx: RequestContext,
        body: Vec<u8>,
        now: OffsetDateTime,
    ) -> Result<Stored<RecommendationResponse>, ServiceError> {
        self.recommend_input(caller, ctx, WindowInput::Json(body), now).await
    }

    /// [`Service::recommend`] for any input (a native window or a FHIR Bundle).
    pub async fn recommend_input(
        &self,
        caller: &Caller,
        ctx: RequestContext,
        input: WindowInput,
        now: OffsetDateTime,
    ) -> Result<Stored<RecommendationResponse>, ServiceError> {
        caller.require(&[Role::Integration], "post recommendations")?;
        let body_sha = input.sha256();
        if let Some(key) = &ctx.idempotency_key
            && let Some(existing) = self.store().find_idempotent(&caller.key_id, key).await?
        {
            return Ok(Stored { value: replay(&existing, &body_sha)?, new: false });
        }
        let cds_request = match &input {
            WindowInput::Mapped { cds_request, .. } => Some(cds_request.clone()),
            WindowInput::Json(_) | WindowInput::Fhir { .. } => None,
        };
        // The fit is CPU work: off the async workers.
        let app = self.clone();
        let advised = tokio::task::spawn_blocking(move || advise_input(app.engine(), input, Some(now))).await?;
        let (Advised { window, recommendation }, body) = advised?;

        let id = uuid::Uuid::new_v4().to_string();
        let record = RecommendationRecord {
            id: id.clone(),
            kind: Kind::Recommendation.as_str().into(),
            created_at: rfc3339(now),
            key_id: caller.key_id.clone(),
            request_id: ctx.request_id.clone(),
            idempotency_key: ctx.idempotency_key.clone(),
            request_sha256: body_sha.clone(),
            // The body parsed as JSON (or was written as JSON), so it is UTF-8.
            window_json: String::from_utf8(body).map_err(|_| ServiceError::Corrupt(id.clone()))?,
            recommendation,
            settings: self.engine().settings_record(),
            cds_request,
        };
        let appended = self
            .store()
            .append(NewRecord {
                kind: Kind::Recommendation,
                record_id: id.clone(),
                recommendation_id: id,
                patient_id: Some(window.patient_id.clone()),
                protocol: Some(window.protocol_id.clone()),
                decision_time_ms: Some(unix_ms(window.decision_time)),
                outcome: None,
                created_at: record.created_at.clone(),
                key_id: caller.key_id.clone(),
                request_id: ctx.request_id,
                idempotency_key: ctx.idempotency_key,
                request_sha256: Some(body_sha.clone()),
                precondition: None,
                record_json: serde_json::to_string(&record).map_err(|_| ServiceError::Corrupt(record.id.clone()))?,
            })
            .await?;
        match appended {
            Appended::New { sequence, hash } => {
                Ok(Stored { value: RecommendationResponse::new(record, AuditRef { sequence, hash }), new: true })
            }
            Appended::Existing(existing) => Ok(Stored { value: replay(&existing, &body_sha)?, new: false }),
            Appended::PreconditionFailed { .. } => Err(ServiceError::Corrupt(record.id)),
        }
    }

    /// A recommendation with its input window and its feedback.
    pub async fn get(
        &self,
        caller: &Caller,
        id: &str,
        now: OffsetDateTime,
    ) -> Result<RecommendationDetail, ServiceError> {
        let v = self.record_view(caller, id).await?;
        self.viewed(caller, Viewed::ApiRecommendation(id, &v.record.recommendation.patient_id), None, now).await?;
        let window = serde_json::from_str(&v.record.window_json).unwrap_or(serde_json::Value::Null);
        Ok(RecommendationDetail {
            response: RecommendationResponse::new(v.record, v.audit),
            window,
            feedback: v.feedback,
        })
    }

    /// A stored recommendation as recorded (with who posted it), its place in the chain and its
    /// feedback: what the pages show.
    pub async fn record_view(&self, caller: &Caller, id: &str) -> Result<RecordView, ServiceError> {
        caller.require(&[Role::Clinician, Role::Auditor], "read recommendations")?;
        valid_uuid(id)?;
        let stored = recommendation_of(self.store().get(id).await?)?;
        let record: RecommendationRecord = parse_content(&stored)?;
        let feedback = feedback::history(self.store().feedback_for(id).await?)?;
        Ok(RecordView { record, audit: audit_ref(&stored), feedback })
    }

    /// Recommendations matching `filter` with each one's current feedback, newest first.
    pub async fn list_with_feedback(
        &self,
        caller: &Caller,
        filter: ListFilter,
    ) -> Result<(Page, Vec<Option<FeedbackView>>), ServiceError> {
        let page = self.list(caller, filter).await?;
        let ids: Vec<String> = page.items.iter().map(|i| i.id.clone()).collect();
        let all = self.store().feedback_for_all(&ids).await?;
        let current = ids
            .iter()
            .map(|id| {
                // The latest feedback is the current one (a later one must correct it).
                let latest = all.iter().rfind(|f| &f.recommendation_id == id).cloned();
                latest.map(|f| feedback::history(vec![f]).map(|mut h| h.remove(0))).transpose()
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok((page, current))
    }

    /// Recommendations matching `filter`, newest first; `next_cursor` only when more exist.
    pub async fn list(&self, caller: &Caller, filter: ListFilter) -> Result<Page, ServiceError> {
        caller.require(&[Role::Clinician, Role::Auditor], "list recommendations")?;
        let limit = filter.limit.max(1);
        // One row more than the page tells whether another page exists.
        let mut rows = self.store().list(&ListFilter { limit: limit + 1, ..filter }).await?;
        let more = rows.len() as i64 > limit;
        rows.truncate(limit as usize);
        let next_cursor = if more { rows.last().map(|r| Cursor(r.seq).to_string()) } else { None };
        let mut items = Vec::with_capacity(rows.len());
        for r in &rows {
            items.push(RecommendationResponse::new(parse_content(r)?, audit_ref(r)));
        }
        Ok(Page { items, next_cursor })
    }

    /// Counts of the current feedback's outcome per protocol over the filter (auditors).
    pub async fn outcome_counts(
        &self,
        caller: &Caller,
        filter: &ListFilter,
    ) -> Result<Vec<OutcomeCount>, ServiceError> {
        caller.require(&[Role::Auditor], "count outcomes")?;
        Ok(self.store().outcome_counts(filter).await?)
    }

    /// [`Service::list`] for `GET /v1/recommendations`, in the access log with its query
    /// string (and its patient, when it lists one).
    pub async fn list_over_api(
        &self,
        caller: &Caller,
        filter: ListFilter,
        query: &str,
        now: OffsetDateTime,
    ) -> Result<Page, ServiceError> {
        let patient = filter.patient_id.clone();
        let page = self.list(caller, filter).await?;
        self.viewed(caller, Viewed::ApiList(query, patient.as_deref()), None, now).await?;
        Ok(page)
    }

    /// The access log for `GET /v1/access-log` (auditors); reading it is itself logged.
    pub async fn access_log_over_api(
        &self,
        caller: &Caller,
        filter: AccessFilter,
        query: &str,
        now: OffsetDateTime,
    ) -> Result<Vec<AccessRow>, ServiceError> {
        let rows = self.access_log(caller, filter).await?;
        self.viewed(caller, Viewed::ApiAccessLog(query), None, now).await?;
        Ok(rows)
    }
}

/// The window request a stored recommendation was made from, read back.
pub fn stored_request(record: &RecommendationRecord) -> Result<WindowRequest, ServiceError> {
    parse_request(record.window_json.as_bytes()).map_err(|_| ServiceError::Corrupt(record.id.clone()))
}

/// The window a stored recommendation was made from, validated again (it was valid when
/// stored) against the chart id it names, whether or not that chart is still loaded.
pub fn stored_window(record: &RecommendationRecord) -> Result<Window, ServiceError> {
    window_of(record, stored_request(record)?)
}

fn window_of(record: &RecommendationRecord, request: WindowRequest) -> Result<Window, ServiceError> {
    struct Named<'a>(&'a str);
    impl crate::window::KnownProtocols for Named<'_> {
        fn knows(&self, id: &str) -> bool {
            id == self.0
        }
        fn known(&self) -> Vec<&str> {
            vec![self.0]
        }
    }
    Window::from_request(request, &Named(&record.recommendation.protocol.id))
        .map_err(|_| ServiceError::Corrupt(record.id.clone()))
}

/// The picture of a stored recommendation (SVG): its advice and its window, never recomputed.
pub fn picture(record: &RecommendationRecord, zone: &WardZone) -> Result<String, ServiceError> {
    picture_of(record, stored_request(record)?, zone)
}

/// [`picture`] from the record's window request, already read back.
pub fn picture_of(
    record: &RecommendationRecord,
    request: WindowRequest,
    zone: &WardZone,
) -> Result<String, ServiceError> {
    let window = window_of(record, request)?;
    crate::report::advice_chart::svg(&record.recommendation, &window, zone)
        .map_err(|e| ServiceError::Corrupt(format!("{}: picture: {e}", record.id)))
}

/// Unix milliseconds of `t`.
pub fn unix_ms(t: OffsetDateTime) -> i64 {
    (t.unix_timestamp_nanos() / 1_000_000) as i64
}

/// A replayed idempotent request: the first answer if the body is the same, else a conflict.
fn replay(existing: &StoredRecord, body_sha: &str) -> Result<RecommendationResponse, ServiceError> {
    if existing.request_sha256.as_deref() != Some(body_sha) {
        return Err(ServiceError::IdempotencyConflict);
    }
    Ok(RecommendationResponse::new(parse_content(existing)?, audit_ref(existing)))
}
