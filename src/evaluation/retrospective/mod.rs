//! The retrospective evaluation (the paper's Algorithm 3, Tables 5 and 6): at the last insulin
//! change before each adverse BG in recorded data, what was given (`I_real`) against what the
//! chart (`I_protocol`) and the LQG controller (`I_lqg`) would have given.
//!
//! - Adverse events: BG below 70 mg/dL or above 250 mg/dL, after a patient's second insulin
//!   rate change and up to the last one (the controller needs insulin in its training window).
//! - An event's intervention is the latest insulin change strictly before it; events sharing an
//!   intervention are each counted.
//! - At an intervention, both suggestions see only what was known just before the nurse acted:
//!   BG up to and including that instant, and the insulin record *before* the change made then
//!   (so the real decision never leaks into the model). They come from the same engine as the
//!   service ([`crate::advice::decide`]); rates are compared after rounding to 0.1 U/h.
//! - Records carry no body weight, so the engine's documented 70 kg default is used for every
//!   patient, and 140 g/L for feed rows without `carbs_g_per_l`.

pub mod loader;
pub mod summary;

use serde::Serialize;
use time::OffsetDateTime;

use crate::advice::{AdviceSettings, decide};
use crate::model::{Observation, StepFunction};
use crate::protocol::Chart;
use crate::units::{DEFAULT_CARBS_G_PER_L, DEFAULT_WEIGHT_KG, nutrition_mg_dl_per_h, round_to_increment};
use crate::window::Window;
pub use loader::{HeaderError, Loaded, PatientRecords, REQUIRED_COLUMNS, RowError, read_csv, read_json_lines};

/// Below this BG (mg/dL) a measurement is a hypoglycaemic event.
pub const HYPO_BELOW_MG_DL: f64 = 70.0;
/// Above this BG (mg/dL) a measurement is a hyperglycaemic event.
pub const HYPER_ABOVE_MG_DL: f64 = 250.0;
/// Rates are compared at this resolution (U/h).
pub const COMPARE_INCREMENT_U_PER_H: f64 = 0.1;

/// The kind of adverse event.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EventType {
    /// BG below 70 mg/dL.
    Hypoglycaemia,
    /// BG above 250 mg/dL.
    Hyperglycaemia,
}

/// The paper's Table 5 outcomes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// LQG +1 and protocol +1.
    BothAppropriate,
    /// Protocol rank above LQG rank.
    ProtocolMoreAppropriate,
    /// LQG rank above protocol rank.
    LqgMoreAppropriate,
    /// LQG -1 and protocol -1.
    BothInappropriate,
    /// All three equal, and hyperglycaemia or rates above 0.
    AllEqualInappropriate,
    /// All three equal at 0 U/h for a hypoglycaemic event.
    AllEqualAppropriate,
}

impl Outcome {
    /// All, in the paper's row order.
    pub const ALL: [Outcome; 6] = [
        Outcome::BothAppropriate,
        Outcome::ProtocolMoreAppropriate,
        Outcome::LqgMoreAppropriate,
        Outcome::BothInappropriate,
        Outcome::AllEqualInappropriate,
        Outcome::AllEqualAppropriate,
    ];

    /// Snake-case name.
    pub fn name(self) -> &'static str {
        match self {
            Outcome::BothAppropriate => "both_appropriate",
            Outcome::ProtocolMoreAppropriate => "protocol_more_appropriate",
            Outcome::LqgMoreAppropriate => "lqg_more_appropriate",
            Outcome::BothInappropriate => "both_inappropriate",
            Outcome::AllEqualInappropriate => "all_equal_inappropriate",
            Outcome::AllEqualAppropriate => "all_equal_appropriate",
        }
    }

    /// The paper's wording.
    pub fn label(self) -> &'static str {
        match self {
            Outcome::BothAppropriate => "both gave appropriate advice",
            Outcome::ProtocolMoreAppropriate => "protocol more appropriate than LQG",
            Outcome::LqgMoreAppropriate => "LQG more appropriate than protocol",
            Outcome::BothInappropriate => "both gave inappropriate advice",
            Outcome::AllEqualInappropriate => "all three equal, inappropriate",
            Outcome::AllEqualAppropriate => "all three equal, appropriate",
        }
    }
}

/// +1 better than what was given, 0 equal, -1 worse; rates already rounded.
fn rank(event: EventType, suggestion: f64, real: f64) -> i8 {
    let tol = COMPARE_INCREMENT_U_PER_H / 2.0;
    if (suggestion - real).abs() < tol {
        0
    } else if (event == EventType::Hypoglycaemia) == (suggestion < real) {
        1
    } else {
        -1
    }
}

/// Classifies one event from the three rates (U/h, rounded to 0.1).
pub fn classify(event: EventType, i_lqg: f64, i_protocol: f64, i_real: f64) -> Outcome {
    let (l, p) = (rank(event, i_lqg, i_real), rank(event, i_protocol, i_real));
    match (l, p) {
        (1, 1) => Outcome::BothAppropriate,
        (-1, -1) => Outcome::BothInappropriate,
        (0, 0) if event == EventType::Hypoglycaemia && i_real.abs() < COMPARE_INCREMENT_U_PER_H / 2.0 => {
            Outcome::AllEqualAppropriate
        }
        (0, 0) => Outcome::AllEqualInappropriate,
        (l, p) if l > p => Outcome::LqgMoreAppropriate,
        _ => Outcome::ProtocolMoreAppropriate,
    }
}

/// An adverse event and its intervention.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Event {
    /// Patient.
    pub patient_id: String,
    /// Hypo or hyper.
    pub event_type: EventType,
    /// When the BG was measured.
    #[serde(with = "time::serde::rfc3339")]
    pub event_time: OffsetDateTime,
    /// The BG (mg/dL).
    pub bg_mg_dl: f64,
    /// The latest insulin change before it.
    #[serde(with = "time::serde::rfc3339")]
    pub intervention_time: OffsetDateTime,
    /// The rate set then (U/h).
    pub i_real_u_per_h: f64,
}

/// The events of one patient, in time order.
pub fn events(p: &PatientRecords) -> Vec<Event> {
    if p.insulin.len() < 2 {
        return Vec::new();
    }
    let (second, last) = (p.insulin[1].0, p.insulin[p.insulin.len() - 1].0);
    p.glucose
        .iter()
        .filter(|(t, _)| *t > second && *t <= last)
        .filter_map(|&(t, bg)| {
            let event_type = if bg < HYPO_BELOW_MG_DL {
                EventType::Hypoglycaemia
            } else if bg > HYPER_ABOVE_MG_DL {
                EventType::Hyperglycaemia
            } else {
                return None;
            };
            let &(intervention_time, rate) = p.insulin.iter().rev().find(|(c, _)| *c < t)?;
            Some(Event {
                patient_id: p.patient_id.clone(),
                event_type,
                event_time: t,
                bg_mg_dl: bg,
                intervention_time,
                i_real_u_per_h: rate,
            })
        })
        .collect()
}

/// One event judged under one chart.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Judged {
    /// The event.
    #[serde(flatten)]
    pub event: Event,
    /// Chart id.
    pub protocol: String,
    /// `I_real` rounded (U/h).
    pub i_real: f64,
    /// `I_protocol` rounded (U/h).
    pub i_protocol: f64,
    /// The paper controller's rate rounded (U/h), when available (`I_lqg` in the paper),
    /// whichever controller is configured.
    pub i_controller: Option<f64>,
    /// The outcome of `I_lqg`, when the controller's advice was available.
    pub outcome: Option<Outcome>,
    /// The risk-bounded controller's rate rounded (U/h), when it is configured and advised.
    pub i_risk_bounded: Option<f64>,
    /// The outcome with the risk-bounded rate in the place of `I_lqg`.
    pub outcome_risk_bounded: Option<Outcome>,
    /// Why the controller's advice was unavailable.
    pub controller_unavailable: Option<&'static str>,
    /// The fit put a parameter at a bound (the `parameter_at_bound` warning of the service).
    pub parameter_at_bound: bool,
}

fn hours(origin: OffsetDateTime, t: OffsetDateTime) -> f64 {
    (t - origin).as_seconds_f64() / 3600.0
}

/// Judges every event of a patient under each chart.
pub fn judge_patient(
    p: &PatientRecords,
    charts: &[&Chart],
    settings: &AdviceSettings,
) -> Result<Vec<Judged>, crate::advice::AdviceError> {
    let evs = events(p);
    if evs.is_empty() {
        return Ok(Vec::new());
    }
    let origin = [p.glucose.first().map(|g| g.0), p.insulin.first().map(|i| i.0), p.feed.first().map(|f| f.0)]
        .into_iter()
        .flatten()
        .min()
        .unwrap_or(OffsetDateTime::UNIX_EPOCH);
    let glucose: Vec<Observation> =
        p.glucose.iter().map(|&(t, g)| Observation { t_h: hours(origin, t), glucose_mg_dl: g }).collect();
    let feed = StepFunction { initial: 0.0, changes: p.feed.iter().map(|&(t, f, _)| (hours(origin, t), f)).collect() };
    let nutrition = StepFunction {
        initial: 0.0,
        changes: p
            .feed
            .iter()
            .map(|&(t, f, c)| {
                (hours(origin, t), nutrition_mg_dl_per_h(f, c.unwrap_or(DEFAULT_CARBS_G_PER_L), DEFAULT_WEIGHT_KG))
            })
            .collect(),
    };
    let mut out = Vec::with_capacity(evs.len() * charts.len());
    for ev in evs {
        let t = hours(origin, ev.intervention_time);
        // The insulin record as the nurse saw it just before the change.
        let insulin = StepFunction {
            initial: 0.0,
            changes: p.insulin.iter().map(|&(c, r)| (hours(origin, c), r)).filter(|&(c, _)| c < t).collect(),
        };
        for chart in charts {
            let w = Window::from_history(
                &p.patient_id,
                chart.id(),
                ev.intervention_time,
                t,
                DEFAULT_WEIGHT_KG,
                &glucose,
                &insulin,
                &nutrition,
                &feed,
            );
            if w.data.glucose.is_empty() {
                continue;
            }
            let d = decide(&w, chart, settings)?;
            let round = |x: f64| round_to_increment(x, COMPARE_INCREMENT_U_PER_H);
            let (i_real, i_protocol) = (round(ev.i_real_u_per_h), round(d.chart.rate_u_per_h));
            let (i_controller, outcome, controller_unavailable) = match &d.controller {
                Ok(a) => {
                    let l = round(a.paper_rate_u_per_h());
                    (Some(l), Some(classify(ev.event_type, l, i_protocol, i_real)), None)
                }
                Err(u) => (None, None, Some(u.code())),
            };
            let i_risk_bounded = d
                .controller
                .as_ref()
                .ok()
                .filter(|a| a.controller() == crate::control::ControllerKind::RiskBounded)
                .map(|a| round(a.rate_u_per_h));
            let outcome_risk_bounded = i_risk_bounded.map(|r| classify(ev.event_type, r, i_protocol, i_real));
            out.push(Judged {
                event: ev.clone(),
                protocol: chart.id().to_string(),
                i_real,
                i_protocol,
                i_controller,
                outcome,
                i_risk_bounded,
                outcome_risk_bounded,
                controller_unavailable,
                parameter_at_bound: !d.parameters_at_bound(settings).is_empty(),
            });
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use time::macros::datetime;

    #[test]
    fn all_thirteen_orderings_land_where_table_5_puts_them() {
        use EventType::{Hyperglycaemia as Hyper, Hypoglycaemia as Hypo};
        use Outcome::*;
        // (I_lqg, I_protocol, I_real), expected for a hypo event, expected for a hyper event.
        let cases = [
            ((2.0, 2.0, 2.0), AllEqualInappropriate, AllEqualInappropriate), // L = P = R > 0
            ((1.0, 2.0, 3.0), BothAppropriate, BothInappropriate),           // L < P < R
            ((1.0, 3.0, 2.0), LqgMoreAppropriate, ProtocolMoreAppropriate),  // L < R < P
            ((2.0, 1.0, 3.0), BothAppropriate, BothInappropriate),           // P < L < R
            ((3.0, 1.0, 2.0), ProtocolMoreAppropriate, LqgMoreAppropriate),  // P < R < L
            ((2.0, 3.0, 1.0), BothInappropriate, BothAppropriate),           // R < L < P
            ((3.0, 2.0, 1.0), BothInappropriate, BothAppropriate),           // R < P < L
            ((1.0, 1.0, 2.0), BothAppropriate, BothInappropriate),           // L = P < R
            ((2.0, 2.0, 1.0), BothInappropriate, BothAppropriate),           // L = P > R
            ((1.0, 2.0, 1.0), LqgMoreAppropriate, ProtocolMoreAppropriate),  // L = R < P
            ((2.0, 1.0, 2.0), ProtocolMoreAppropriate, LqgMoreAppropriate),  // L = R > P
            ((2.0, 1.0, 1.0), ProtocolMoreAppropriate, LqgMoreAppropriate),  // P = R < L
            ((1.0, 2.0, 2.0), LqgMoreAppropriate, ProtocolMoreAppropriate),  // P = R > L
        ];
        for ((l, p, r), hypo, hyper) in cases {
            assert_eq!(classify(Hypo, l, p, r), hypo, "hypo {l} {p} {r}");
            assert_eq!(classify(Hyper, l, p, r), hyper, "hyper {l} {p} {r}");
        }
        // All equal at 0 U/h: appropriate for a low (nothing less could be given), not for a high.
        assert_eq!(classify(Hypo, 0.0, 0.0, 0.0), AllEqualAppropriate);
        assert_eq!(classify(Hyper, 0.0, 0.0, 0.0), AllEqualInappropriate);
        // Equal means equal after rounding to 0.1 U/h.
        assert_eq!(classify(Hyper, 2.0, 2.0, 2.04), AllEqualInappropriate);
    }

    fn patient() -> PatientRecords {
        let bg = |h: u8, v: f64| (datetime!(2019-03-02 00:00 UTC) + time::Duration::hours(h.into()), v);
        PatientRecords {
            patient_id: "p".into(),
            glucose: vec![
                bg(1, 280.0),
                bg(3, 200.0),
                bg(5, 260.0),
                bg(6, 262.0),
                bg(7, 65.0),
                bg(9, 300.0),
                bg(12, 270.0),
            ],
            insulin: vec![
                (datetime!(2019-03-02 02:00 UTC), 2.0),
                (datetime!(2019-03-02 04:00 UTC), 3.0),
                (datetime!(2019-03-02 06:30 UTC), 1.0),
                (datetime!(2019-03-02 09:00 UTC), 4.0),
            ],
            feed: vec![(datetime!(2019-03-02 00:00 UTC), 50.0, Some(140.0))],
        }
    }

    #[test]
    fn events_are_taken_after_the_second_insulin_change_up_to_the_last_with_their_interventions() {
        let evs = events(&patient());
        let got: Vec<(u8, EventType, u8, f64)> = evs
            .iter()
            .map(|e| {
                let h = |t: OffsetDateTime| ((t - datetime!(2019-03-02 00:00 UTC)).whole_minutes() / 60) as u8;
                (h(e.event_time), e.event_type, h(e.intervention_time), e.i_real_u_per_h)
            })
            .collect();
        // 01:00 (before the second change) and 12:00 (after the last) are skipped; 09:00 is at
        // the last change and counts, with the change before it; 05:00 and 06:00 share one.
        assert_eq!(
            got,
            [
                (5, EventType::Hyperglycaemia, 4, 3.0),
                (6, EventType::Hyperglycaemia, 4, 3.0),
                (7, EventType::Hypoglycaemia, 6, 1.0),
                (9, EventType::Hyperglycaemia, 6, 1.0),
            ]
        );
        let mut short = patient();
        short.insulin.truncate(1);
        assert!(events(&short).is_empty(), "one insulin change: nothing to learn from");
    }

    #[test]
    fn the_suggestions_never_see_the_change_made_at_the_intervention() {
        let charts = crate::protocol::Charts::shipped();
        let a = charts.get("A").unwrap();
        let mut p = patient();
        let judged = judge_patient(&p, &[a], &AdviceSettings::default()).unwrap();
        // Changing only the rate set at 04:00 changes I_real but neither suggestion for the
        // events it answers.
        p.insulin[1].1 = 9.0;
        let changed = judge_patient(&p, &[a], &AdviceSettings::default()).unwrap();
        for (x, y) in judged.iter().zip(&changed).take(2) {
            assert!((x.i_real - 3.0).abs() < 1e-9 && (y.i_real - 9.0).abs() < 1e-9);
            assert_eq!((x.i_protocol, x.i_controller), (y.i_protocol, y.i_controller));
        }
        assert_eq!(judged.len(), 4, "two events sharing an intervention are both counted");
    }
}
