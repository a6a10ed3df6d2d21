//! Learning the ward's prior (`glycemic-cds prior`): one rule picks the fits that teach it,
//! whether they come from the audit log (the recommendations the service made) or are made now
//! from a cohort file's windows.
//!
//! A fit teaches the prior when it converged, saw at least [`MIN_SPAN_H`] hours of glucose data,
//! has no parameter at a bound and was itself made without a prior (a prior learned from its
//! own posteriors would narrow with every round): a stored fit made under a prior is made again
//! from its window without one ([`Samples::add_record`]). The values used are the recommendation's
//! parameters as answered and stored (five significant digits), so that both sources give the
//! same prior for the same windows.

use time::{Duration, OffsetDateTime};

use super::{Engine, ServiceError, advise};
use crate::advice::engine_version;
use crate::evaluation::retrospective::PatientRecords;
use crate::model::{Prior, PriorError, PriorFile, PriorProvenance};
use crate::units::rfc3339;
use crate::window::{GlucoseRecord, InsulinRecord, NutritionRecord, WINDOW_H, WindowRequest};
use crate::wire::Recommendation;

/// The fewest hours of glucose data a fit needs to teach the prior.
pub const MIN_SPAN_H: f64 = 20.0;

/// Hours between two windows of a cohort file's patient (`prior --cohort`).
pub const COHORT_WINDOW_EVERY_H: f64 = 6.0;

/// The fit of a recommendation as a sample of the prior: its patient and the logs of its
/// parameters in the prior's order, when it qualifies (see the module docs).
pub fn sample(rec: &Recommendation) -> Option<(String, [f64; 4])> {
    let model = rec.model.as_ref()?;
    let qualifies = model.converged
        && model.prior.is_none()
        && rec.glucose_span_h.is_some_and(|h| h >= MIN_SPAN_H)
        && !model.warnings.iter().any(|w| w.code == "parameter_at_bound");
    let p = &model.params;
    let logs = [p.basal_glucose_mg_dl.ln(), p.gamma_per_h.ln(), p.beta_mg_dl_per_u.ln(), p.sigma_mg_dl.ln()];
    (qualifies && logs.iter().all(|x| x.is_finite())).then(|| (rec.patient_id.clone(), logs))
}

/// Samples gathered from a source, and how many recommendations were read.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Samples {
    /// `(patient, log parameters)` of each qualifying fit.
    pub samples: Vec<(String, [f64; 4])>,
    /// Recommendations read (qualifying or not).
    pub recommendations: usize,
    /// Of them, stored fits made under a prior and therefore made again without one.
    pub refitted: usize,
}

impl Samples {
    /// Adds a recommendation: its fit if it qualifies.
    pub fn add(&mut self, rec: &Recommendation) {
        self.recommendations += 1;
        self.samples.extend(sample(rec));
    }

    /// Adds a stored recommendation. A fit the service made under a prior (the shipped
    /// population prior, by default) is made again from the record's window by `mle`, an engine
    /// without a prior, so that a log written under a prior still teaches the ward's prior from
    /// the ward's data alone. A window that cannot be advised again (a chart this engine does
    /// not load) teaches nothing.
    pub fn add_record(&mut self, mle: &Engine, record: &crate::wire::RecommendationRecord) {
        if record.recommendation.model.as_ref().is_none_or(|m| m.prior.is_none()) {
            return self.add(&record.recommendation);
        }
        self.recommendations += 1;
        self.refitted += 1;
        let again = advise(mle, record.window_json.as_bytes(), None).ok();
        self.samples.extend(again.and_then(|a| sample(&a.recommendation)));
    }

    /// The prior file these samples make, with its provenance; its covariance multiplied by
    /// `widen` (1: as learned).
    pub fn learn(&self, source: &str, created: OffsetDateTime, widen: u32) -> Result<PriorFile, PriorError> {
        let learned = Prior::learn(self.samples.iter().map(|(p, x)| (p.as_str(), *x)))?;
        let prior = match widen {
            0 | 1 => learned.prior,
            k => learned.prior.widened(f64::from(k)).ok_or(PriorError::NotPositiveDefinite)?,
        };
        let provenance = PriorProvenance {
            source: source.to_string(),
            patients: learned.patients,
            fits: learned.fits,
            created: rfc3339(created),
            engine_version: engine_version(),
            covariance_widened_by: (widen > 1).then_some(widen),
        };
        Ok(PriorFile::new(&prior, provenance))
    }
}

/// The windows of a recorded patient, one every [`COHORT_WINDOW_EVERY_H`] hours from the end
/// of its first day to its last glucose value, each as the service receives it: the 24 h of
/// records before the decision, with the insulin and feed rates in force at the window's start.
pub fn cohort_windows(p: &PatientRecords, protocol: &str) -> Vec<WindowRequest> {
    let (Some(&(first, _)), Some(&(last, _))) = (p.glucose.first(), p.glucose.last()) else { return Vec::new() };
    let day = Duration::seconds_f64(WINDOW_H * 3600.0);
    let every = Duration::seconds_f64(COHORT_WINDOW_EVERY_H * 3600.0);
    let mut out = Vec::new();
    let mut at = first + day;
    while at <= last {
        let start = at - day;
        // Records inside the window, plus the latest one at or before its start (in force then).
        let keep = |times: &mut dyn Iterator<Item = OffsetDateTime>| -> Vec<bool> {
            let times: Vec<OffsetDateTime> = times.collect();
            let in_force = times.iter().rposition(|&t| t <= start);
            times.iter().enumerate().map(|(k, &t)| (t > start && t <= at) || Some(k) == in_force).collect()
        };
        let insulin_kept = keep(&mut p.insulin.iter().map(|r| r.0));
        let feed_kept = keep(&mut p.feed.iter().map(|r| r.0));
        out.push(WindowRequest {
            patient_id: p.patient_id.clone(),
            decision_time: rfc3339(at),
            protocol: protocol.to_string(),
            weight_kg: None,
            target_mg_dl: None,
            glucose: p
                .glucose
                .iter()
                .filter(|&&(t, _)| t >= start && t <= at)
                .map(|&(t, v)| GlucoseRecord { time: rfc3339(t), value: v, unit: "mg/dL".into(), source: None })
                .collect(),
            insulin: p
                .insulin
                .iter()
                .zip(insulin_kept)
                .filter(|(_, k)| *k)
                .map(|(&(t, rate), _)| InsulinRecord { time: rfc3339(t), rate_u_per_h: rate, source: None })
                .collect(),
            nutrition: p
                .feed
                .iter()
                .zip(feed_kept)
                .filter(|(_, k)| *k)
                .map(|(&(t, rate, carbs), _)| NutritionRecord {
                    time: rfc3339(t),
                    rate_ml_per_h: rate,
                    carbs_g_per_l: carbs,
                    source: None,
                    planned: false,
                    route: None,
                })
                .collect(),
            dextrose: Vec::new(),
            ..Default::default()
        });
        at += every;
    }
    out
}

/// The recommendation for one window of a cohort file, made as the service makes it (no clock
/// check: the records are history).
pub fn advise_request(engine: &Engine, request: &WindowRequest) -> Result<Recommendation, ServiceError> {
    let body = serde_json::to_vec(request).map_err(|e| ServiceError::Corrupt(e.to_string()))?;
    Ok(advise(engine, &body, None)?.recommendation)
}
