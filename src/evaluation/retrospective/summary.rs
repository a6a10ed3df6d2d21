//! The retrospective evaluation's tables: the counts in the shape of the paper's Table 6 and
//! the cohort description of its Tables 1 and S1.

use std::collections::BTreeMap;

use serde::Serialize;

use super::{EventType, Judged, Outcome, PatientRecords, events};

/// Counts for one chart and event type.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Counts {
    /// Chart id.
    pub protocol: String,
    /// Hypo or hyper.
    pub event_type: EventType,
    /// Events judged (LQG available).
    pub events: usize,
    /// By outcome.
    pub outcomes: BTreeMap<&'static str, usize>,
    /// By outcome with the risk-bounded rate in the place of `I_lqg` (empty when that
    /// controller was not configured).
    pub outcomes_risk_bounded: BTreeMap<&'static str, usize>,
    /// Events not judged because the controller's advice was unavailable, by reason
    /// (`insulin_effect_not_identified` among them).
    pub lqg_unavailable: BTreeMap<&'static str, usize>,
    /// Events whose fit put a parameter other than a low `beta` at a bound.
    pub parameter_at_bound: usize,
}

/// Five numbers of a per-patient quantity.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Describe {
    /// Mean.
    pub mean: f64,
    /// Sample SD.
    pub sd: f64,
    /// Minimum.
    pub min: f64,
    /// Median.
    pub median: f64,
    /// Maximum.
    pub max: f64,
}

fn describe(values: &[f64]) -> Option<Describe> {
    if values.is_empty() {
        return None;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    let mean = v.iter().sum::<f64>() / n as f64;
    let sd = if n > 1 { (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt() } else { 0.0 };
    let median = if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) };
    Some(Describe { mean, sd, min: v[0], median, max: v[n - 1] })
}

/// The cohort description.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Cohort {
    /// Patients in the data.
    pub patients: usize,
    /// Patients with at least one counted event.
    pub patients_with_events: usize,
    /// Counted hypoglycaemic events.
    pub hypoglycaemic_events: usize,
    /// Counted hyperglycaemic events.
    pub hyperglycaemic_events: usize,
    /// BG measurements per patient.
    pub bg_measurements: Option<Describe>,
    /// Hours from the first to the last record, per patient.
    pub length_of_record_h: Option<Describe>,
    /// Hours with a non-zero feed rate, per patient.
    pub tube_feed_h: Option<Describe>,
    /// Hours with a non-zero IV insulin rate, per patient.
    pub iv_insulin_h: Option<Describe>,
}

fn hours_on(changes: impl Iterator<Item = (time::OffsetDateTime, f64)>, end: time::OffsetDateTime) -> f64 {
    let v: Vec<_> = changes.collect();
    v.iter()
        .enumerate()
        .filter(|(_, (_, r))| *r > 0.0)
        .map(|(k, (t, _))| {
            let until = v.get(k + 1).map_or(end, |n| n.0);
            (until - *t).as_seconds_f64().max(0.0) / 3600.0
        })
        .sum()
}

/// Describes the patients (all of them, as in Table S1).
pub fn describe_cohort(patients: &[PatientRecords]) -> Cohort {
    let (mut bg, mut length, mut feed, mut ins) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let (mut with, mut hypo, mut hyper) = (0, 0, 0);
    for p in patients {
        let times =
            p.glucose.iter().map(|g| g.0).chain(p.insulin.iter().map(|i| i.0)).chain(p.feed.iter().map(|f| f.0));
        let (first, last) =
            times.fold((None, None), |(lo, hi): (Option<time::OffsetDateTime>, Option<time::OffsetDateTime>), t| {
                (Some(lo.map_or(t, |l| l.min(t))), Some(hi.map_or(t, |h| h.max(t))))
            });
        if let (Some(first), Some(last)) = (first, last) {
            length.push((last - first).as_seconds_f64() / 3600.0);
            feed.push(hours_on(p.feed.iter().map(|f| (f.0, f.1)), last));
            ins.push(hours_on(p.insulin.iter().copied(), last));
        }
        bg.push(p.glucose.len() as f64);
        let e = events(p);
        if !e.is_empty() {
            with += 1;
        }
        hypo += e.iter().filter(|e| e.event_type == EventType::Hypoglycaemia).count();
        hyper += e.iter().filter(|e| e.event_type == EventType::Hyperglycaemia).count();
    }
    Cohort {
        patients: patients.len(),
        patients_with_events: with,
        hypoglycaemic_events: hypo,
        hyperglycaemic_events: hyper,
        bg_measurements: describe(&bg),
        length_of_record_h: describe(&length),
        tube_feed_h: describe(&feed),
        iv_insulin_h: describe(&ins),
    }
}

/// Counts judged events by chart, event type and outcome.
pub fn count(judged: &[Judged], protocols: &[&str]) -> Vec<Counts> {
    let mut out = Vec::new();
    for &protocol in protocols {
        for event_type in [EventType::Hypoglycaemia, EventType::Hyperglycaemia] {
            let mine: Vec<&Judged> =
                judged.iter().filter(|j| j.protocol == protocol && j.event.event_type == event_type).collect();
            let mut outcomes: BTreeMap<&'static str, usize> = Outcome::ALL.iter().map(|o| (o.name(), 0)).collect();
            let mut lqg_unavailable = BTreeMap::new();
            let mut outcomes_risk_bounded = BTreeMap::new();
            for j in &mine {
                if let Some(o) = j.outcome_risk_bounded {
                    *outcomes_risk_bounded.entry(o.name()).or_default() += 1;
                }
                match (j.outcome, j.controller_unavailable) {
                    (Some(o), _) => *outcomes.entry(o.name()).or_default() += 1,
                    (None, Some(r)) => *lqg_unavailable.entry(r).or_default() += 1,
                    (None, None) => {}
                }
            }
            out.push(Counts {
                protocol: protocol.to_string(),
                event_type,
                events: mine.iter().filter(|j| j.outcome.is_some()).count(),
                outcomes,
                outcomes_risk_bounded,
                lqg_unavailable,
                parameter_at_bound: mine.iter().filter(|j| j.parameter_at_bound).count(),
            });
        }
    }
    out
}

/// A row of the paper's Table 6: `(outcome, hypo vs A, hypo vs B, hyper vs A, hyper vs B)`.
pub type PaperRow = (Outcome, usize, usize, Option<usize>, Option<usize>);

/// The paper's counts on its 23 patients.
pub const PAPER_TABLE_6: [PaperRow; 6] = [
    (Outcome::BothAppropriate, 6, 16, Some(23), Some(20)),
    (Outcome::ProtocolMoreAppropriate, 0, 0, Some(18), Some(19)),
    (Outcome::LqgMoreAppropriate, 13, 0, Some(56), Some(52)),
    (Outcome::BothInappropriate, 0, 0, Some(8), Some(12)),
    (Outcome::AllEqualInappropriate, 0, 0, Some(2), Some(4)),
    (Outcome::AllEqualAppropriate, 0, 3, None, None),
];

/// Table 6 with ours beside the paper's (Markdown).
pub fn table6(counts: &[Counts]) -> String {
    let get = |p: &str, e: EventType, o: Outcome| {
        counts.iter().find(|c| c.protocol == p && c.event_type == e).map_or(0, |c| c.outcomes[o.name()])
    };
    let total =
        |p: &str, e: EventType| counts.iter().find(|c| c.protocol == p && c.event_type == e).map_or(0, |c| c.events);
    let mut s = format!(
        "| outcome | hypo vs A: ours / paper | hypo vs B: ours / paper | hyper vs A: ours / paper | hyper vs B: ours / paper |\n|---|---|---|---|---|\n| events judged | {} / 19 | {} / 19 | {} / 107 | {} / 107 |\n",
        total("A", EventType::Hypoglycaemia),
        total("B", EventType::Hypoglycaemia),
        total("A", EventType::Hyperglycaemia),
        total("B", EventType::Hyperglycaemia)
    );
    for (o, ha, hb, ya, yb) in PAPER_TABLE_6 {
        let paper = |v: Option<usize>| v.map_or("n/a".to_string(), |v| v.to_string());
        let hyper = |p: &str, v: Option<usize>| {
            if v.is_none() {
                "n/a / n/a".to_string()
            } else {
                format!("{} / {}", get(p, EventType::Hyperglycaemia, o), paper(v))
            }
        };
        s += &format!(
            "| {} | {} / {ha} | {} / {hb} | {} | {} |\n",
            o.label(),
            get("A", EventType::Hypoglycaemia, o),
            get("B", EventType::Hypoglycaemia, o),
            hyper("A", ya),
            hyper("B", yb)
        );
    }
    s
}

/// The classification with the risk-bounded rate in the place of `I_lqg`, beside the paper's
/// controller (Markdown): the third column of the comparison. Empty when the risk-bounded
/// controller was not configured.
pub fn table6_risk_bounded(counts: &[Counts]) -> String {
    if counts.iter().all(|c| c.outcomes_risk_bounded.is_empty()) {
        return String::new();
    }
    let get = |p: &str, e: EventType, o: Outcome, rb: bool| {
        counts.iter().find(|c| c.protocol == p && c.event_type == e).map_or(0, |c| {
            let m = if rb { &c.outcomes_risk_bounded } else { &c.outcomes };
            m.get(o.name()).copied().unwrap_or(0)
        })
    };
    let mut s = String::from(
        "| outcome (\"LQG\" = the controller named) | hypo vs A: paper LQG / risk-bounded | hypo vs B: paper LQG / risk-bounded | hyper vs A: paper LQG / risk-bounded | hyper vs B: paper LQG / risk-bounded |\n|---|---|---|---|---|\n",
    );
    for o in Outcome::ALL {
        s += &format!("| {} |", o.label());
        for (p, e) in [
            ("A", EventType::Hypoglycaemia),
            ("B", EventType::Hypoglycaemia),
            ("A", EventType::Hyperglycaemia),
            ("B", EventType::Hyperglycaemia),
        ] {
            s += &format!(" {} / {} |", get(p, e, o, false), get(p, e, o, true));
        }
        s += "\n";
    }
    s
}
