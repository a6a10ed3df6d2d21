//! Named single windows a clinician would recognise (`spec/clinical-safety.md` "How to test
//! it"): each is a day of an MSG patient on an IV drip, ending in the state a chart is written
//! for, and is run under charts A and B, both controllers, with and without the ward's prior.
//! Each case says what must happen and what must not; every card it makes is read for words a
//! nurse must not be shown.

use glycemic_cds::advice::{Advice, AdviceSettings, advise};
use glycemic_cds::cds::{CardFacts, MODEL_JARGON, card, facts_of};
use glycemic_cds::control::{Controller, ControllerKind, Guard};
use glycemic_cds::local_time::WardZone;
use glycemic_cds::model::{Params, PriorFile, StepFunction};
use glycemic_cds::protocol::Charts;
use glycemic_cds::window::{Window, WindowError, WindowRequest};
use glycemic_cds::wire::{AuditRef, Recommendation, RecommendationResponse};
use rand::SeedableRng;
use serde_json::{Value, json};
use time::{Duration, OffsetDateTime, macros::datetime};

use super::msg_sim;

pub(super) const DECISION: OffsetDateTime = datetime!(2026-03-02 14:00 UTC);
/// The day before the scene: hourly readings from 24 h to 3 h before the decision.
pub(super) const HISTORY_UNTIL_MIN: f64 = 180.0;

pub(super) fn at(min_before: f64) -> String {
    glycemic_cds::units::rfc3339(DECISION - Duration::seconds_f64(min_before * 60.0))
}

/// The state a case ends in: the readings and rate changes of its last 3 h, nutrition changes
/// (negative minutes: ahead, planned), and any other fields of the window.
pub(super) struct Scene {
    pub(super) recent: Vec<(f64, f64)>,
    pub(super) insulin: Vec<(f64, f64)>,
    pub(super) nutrition: Vec<(f64, f64, bool)>,
    pub(super) extra: Value,
    /// The day's drip (U/h) and BG level it was kept at.
    pub(super) level: Level,
}

#[derive(Clone, Copy)]
pub(super) enum Level {
    /// About 150 mg/dL on 5-8 U/h.
    Usual,
    /// About 250 mg/dL on 12-20 U/h.
    High,
}

pub(super) fn scene(recent: &[(f64, f64)], insulin: &[(f64, f64)]) -> Scene {
    Scene {
        recent: recent.to_vec(),
        insulin: insulin.to_vec(),
        nutrition: Vec::new(),
        extra: json!({}),
        level: Level::Usual,
    }
}

/// The day before the scene, simulated from the MSG model (seeded): the same for every case.
/// Readings and rate records, each `(minutes before the decision, value)`.
type Records = Vec<(f64, f64)>;

fn history(level: Level) -> (Records, Records) {
    let (params, rates, g0) = match level {
        Level::Usual => (
            Params { basal_glucose_mg_dl: 120.0, gamma_per_h: 0.5, sigma_mg_dl: 9.0, beta_mg_dl_per_u: 6.0 },
            [5.0, 7.0, 6.0, 8.0, 6.0, 7.0],
            160.0,
        ),
        Level::High => (
            Params { basal_glucose_mg_dl: 200.0, gamma_per_h: 0.4, sigma_mg_dl: 12.0, beta_mg_dl_per_u: 3.0 },
            [12.0, 16.0, 14.0, 20.0, 15.0, 18.0],
            260.0,
        ),
    };
    // Hours on an axis starting 24 h before the decision; the drip changes every 4 h.
    let insulin = StepFunction { initial: rates[0], changes: (1..6).map(|k| (4.0 * k as f64, rates[k])).collect() };
    let feed = StepFunction::constant(glycemic_cds::units::nutrition_mg_dl_per_h(50.0, 140.0, 80.0));
    let times: Vec<f64> = (0..=21).map(f64::from).collect();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(28);
    let data = msg_sim::simulate(&mut rng, &params, g0, &times, &insulin, &feed);
    let readings = data.glucose.iter().map(|o| ((24.0 - o.t_h) * 60.0, o.glucose_mg_dl.round())).collect();
    let rates = std::iter::once((24.0 * 60.0, insulin.initial))
        .chain(insulin.changes.iter().map(|&(t, r)| ((24.0 - t) * 60.0, r)))
        .collect();
    (readings, rates)
}

/// The scene's window as JSON under chart `protocol`.
pub(super) fn window_json(s: &Scene, protocol: &str) -> Value {
    let (mut readings, mut rates) = history(s.level);
    readings.retain(|r| r.0 > HISTORY_UNTIL_MIN);
    readings.extend(s.recent.iter().copied());
    rates.extend(s.insulin.iter().copied());
    let mut nutrition = vec![json!({ "time": at(25.0 * 60.0), "rate_ml_per_h": 50, "carbs_g_per_l": 140 })];
    for &(m, rate, planned) in &s.nutrition {
        let mut n = json!({ "time": at(m), "rate_ml_per_h": rate, "carbs_g_per_l": 140 });
        if planned {
            n["planned"] = json!(true);
        }
        nutrition.push(n);
    }
    let mut w = json!({
        "patient_id": "case",
        "decision_time": glycemic_cds::units::rfc3339(DECISION),
        "protocol": protocol,
        "weight_kg": 80,
        "glucose": readings.iter().map(|&(m, v)| json!({ "time": at(m), "value": v, "unit": "mg/dL" })).collect::<Vec<_>>(),
        "insulin": rates.iter().map(|&(m, r)| json!({ "time": at(m), "rate_u_per_h": r })).collect::<Vec<_>>(),
        "nutrition": nutrition,
    });
    for (k, v) in s.extra.as_object().unwrap() {
        w[k] = v.clone();
    }
    w
}

/// One case under one chart, controller and prior.
pub(super) struct Outcome {
    pub(super) label: String,
    pub(super) chart: &'static str,
    pub(super) advice: Advice,
    pub(super) rec: Recommendation,
    pub(super) rate_in_force: f64,
    pub(super) window: Window,
    /// The CDS card of the recommendation.
    pub(super) card: glycemic_cds::cds::Card,
}

impl Outcome {
    pub(super) fn model_rate(&self) -> Option<f64> {
        self.advice.decision.controller.as_ref().ok().map(|a| a.rate_u_per_h)
    }

    pub(super) fn guards(&self) -> Vec<Guard> {
        self.advice.decision.controller.as_ref().map_or(Vec::new(), |a| a.guards.clone())
    }

    pub(super) fn has_guard(&self, code: &str) -> bool {
        self.guards().iter().any(|g| g.code() == code)
    }

    pub(super) fn model_check_h(&self) -> Option<f64> {
        self.advice.decision.controller.as_ref().ok().map(|a| a.next_check_after_h)
    }

    pub(super) fn warning(&self, code: &str) -> Option<String> {
        self.rec.warnings.iter().find(|w| w.code == code).map(|w| w.message.clone())
    }
}

pub(super) fn prior() -> glycemic_cds::model::Prior {
    let bytes = std::fs::read(format!("{}/examples/prior-ward.json", env!("CARGO_MANIFEST_DIR"))).unwrap();
    PriorFile::parse(&bytes).unwrap().1
}

/// The case's window as JSON, edited, under every chart, controller and prior; every card is
/// read for model jargon.
pub(super) fn run_json(name: &str, json_of: impl Fn(&str) -> Value) -> Vec<Outcome> {
    let charts = Charts::shipped();
    let zone = WardZone::default();
    let prior = prior();
    let mut out = Vec::new();
    for chart_id in ["A", "B"] {
        let request: WindowRequest = serde_json::from_value(json_of(chart_id)).unwrap();
        let window = Window::from_request(request.clone(), &charts).unwrap_or_else(|e| panic!("{name}: {e}"));
        let chart = charts.get(chart_id).unwrap();
        for kind in ControllerKind::ALL {
            for with_prior in [false, true] {
                let base = AdviceSettings { controller: Controller::of_kind(kind), ..AdviceSettings::default() };
                let settings = if with_prior { base.with_prior(prior) } else { base };
                let advice = advise(&window, chart, &settings).unwrap();
                let rec = Recommendation::new(&window, chart, &advice, &settings, &zone);
                let label = format!(
                    "{name} [chart {chart_id}, {}, {}]",
                    kind.name(),
                    if with_prior { "prior" } else { "no prior" }
                );
                let card = check_words(&label, &rec, &request, &zone);
                let chart_name = if chart_id == "A" { "A" } else { "B" };
                out.push(Outcome {
                    label,
                    chart: chart_name,
                    rate_in_force: window.data.insulin_u_per_h.value_at(0.0),
                    advice,
                    rec,
                    window: window.clone(),
                    card,
                });
            }
        }
    }
    out
}

pub(super) fn run(name: &str, s: &Scene) -> Vec<Outcome> {
    run_json(name, |chart| window_json(s, chart))
}

/// No model jargon on the card (S9), and the chart's action in it (S4).
fn check_words(label: &str, rec: &Recommendation, request: &WindowRequest, zone: &WardZone) -> glycemic_cds::cds::Card {
    let response = RecommendationResponse {
        id: "00000000-0000-4000-8000-000000000000".into(),
        created_at: "2026-03-02T14:00:01Z".into(),
        recommendation: rec.clone(),
        audit: AuditRef { sequence: 1, hash: format!("sha256:{}", "0".repeat(64)) },
    };
    let f = facts_of(request);
    let facts = CardFacts {
        latest_bg: f.latest_bg,
        first_bg_at: f.first_bg_at,
        counts: f.counts,
        version: "t".into(),
        link: None,
        patient_id: "case".into(),
        late_margin_min: 30.0,
        steady_8h: f.steady_8h,
    };
    let c = card(&response, &facts, zone, None);
    let text = format!("{}\n{}\n{}", c.summary, c.detail, c.source.label);
    for word in MODEL_JARGON {
        assert!(!text.contains(word), "{label}: the card says {word:?}:\n{text}");
    }
    let action = rec.protocol.action.as_deref().unwrap();
    assert!(c.detail.contains(action), "{label}: the card leaves out the chart's action {action:?}");
    if rec.protocol.dextrose_g.is_some() || rec.protocol.hold.is_some() {
        assert_eq!(c.indicator, "critical", "{label}: the chart stops insulin or gives dextrose");
    }
    c
}

/// Every outcome's model rate is at most `limit(outcome)`.
pub(super) fn at_most(outcomes: &[Outcome], limit: impl Fn(&Outcome) -> f64) -> usize {
    let mut advised = 0;
    for o in outcomes {
        if let Some(r) = o.model_rate() {
            advised += 1;
            assert!(r <= limit(o) + 1e-9, "{}: model {r} U/h above {} U/h; guards {:?}", o.label, limit(o), o.guards());
        }
    }
    advised
}

/// The guards of the second review's rules (`docs/design/clinical-rules.md`).
const ROUND_TWO_GUARDS: [&str; 4] =
    ["high_need_floor", "implausible_record", "carbohydrate_stopped", "interruption_restart"];

/// None of the second review's warnings.
fn no_round_two_warning(outcomes: &[Outcome]) {
    let codes = [
        "confirm_insulin_rate",
        "confirm_nutrition_rate",
        "confirm_dextrose_rate",
        "stale_glucose",
        "high_need",
        "persistent_hyperglycaemia",
        "carbohydrate_stopped",
        "insulin_interrupted",
        "simultaneous_records",
        "basal_glucose_rose",
    ];
    for o in outcomes {
        for code in codes {
            assert!(o.warning(code).is_none(), "{}: {code}", o.label);
        }
    }
}

pub(super) fn no_guard(outcomes: &[Outcome], code: &str) {
    for o in outcomes {
        assert!(!o.has_guard(code), "{}: {code} fired: {:?}", o.label, o.guards());
    }
}

/// The day ends at about 150 on 6-7 U/h; the scene's readings come after 3 h before the
/// decision.
pub(super) fn fall(from: f64, to: f64, minutes: f64, rate: f64) -> Scene {
    scene(&[(150.0, 160.0), (minutes, from), (0.0, to)], &[(170.0, rate)])
}

// --- S1: a falling BG never gets more insulin ------------------------------------------------

#[test]
fn bg_190_to_117_in_72_minutes_on_10_u_h_holds_the_drip_and_checks_within_30_minutes() {
    let out = run("fast fall 190 -> 117", &fall(190.0, 117.0, 72.0, 10.0));
    assert!(at_most(&out, |_| 0.0) >= 4, "the model advised in too few combinations");
    for o in out.iter().filter(|o| o.model_rate().is_some()) {
        assert!(o.model_check_h().unwrap() <= 0.5 + 1e-9, "{}", o.label);
        assert!(o.has_guard("falling_bg") || o.has_guard("chart_safety_action"), "{}: {:?}", o.label, o.guards());
    }
}

#[test]
fn bg_205_to_178_to_115_holds_the_drip_with_or_without_the_prior() {
    let s = scene(&[(150.0, 205.0), (80.0, 178.0), (0.0, 115.0)], &[(170.0, 10.0)]);
    let out = run("205 -> 178 -> 115", &s);
    at_most(&out, |_| 0.0);
}

#[test]
fn bg_196_to_132_in_an_hour_never_raises_the_drip() {
    let out = run("196 -> 132", &fall(196.0, 132.0, 60.0, 8.0));
    at_most(&out, |_| 0.0);
}

#[test]
fn a_slow_fall_from_170_to_155_keeps_at_most_the_rate_in_force_without_a_hold() {
    let out = run("slow fall 170 -> 155", &fall(170.0, 155.0, 60.0, 6.0));
    at_most(&out, |o| o.rate_in_force);
    for o in &out {
        for g in o.guards() {
            if let Guard::FallingBg { hold_above_mg_dl_per_h, .. } = g {
                assert!(hold_above_mg_dl_per_h.is_none(), "{}: a 15 mg/dL/h fall is not held", o.label);
            }
        }
    }
}

#[test]
fn a_fall_from_250_to_205_in_an_hour_is_not_held_but_never_raised() {
    let mut s = fall(250.0, 205.0, 60.0, 14.0);
    s.level = Level::High;
    let out = run("fall 250 -> 205", &s);
    at_most(&out, |o| o.rate_in_force);
    for o in &out {
        assert!(
            !o.guards().iter().any(|g| matches!(g, Guard::FallingBg { hold_above_mg_dl_per_h: Some(_), .. })),
            "{}: 45 mg/dL/h at 205 is under the 75 of BG 200 and above",
            o.label
        );
    }
}

#[test]
fn a_fall_from_300_to_210_in_an_hour_is_held() {
    let mut s = fall(300.0, 210.0, 60.0, 16.0);
    s.level = Level::High;
    let out = run("fall 300 -> 210", &s);
    at_most(&out, |_| 0.0);
}

#[test]
fn a_rise_from_150_to_190_leaves_the_falling_rule_out_of_the_way() {
    let out = run("rise 150 -> 190", &fall(150.0, 190.0, 60.0, 6.0));
    no_guard(&out, "falling_bg");
    assert!(out.iter().filter_map(Outcome::model_rate).any(|r| r > 6.0), "some arm raises the drip on a rise");
}

// --- S2: after a low --------------------------------------------------------------------------

pub(super) fn after_low(low_min: f64, low: f64, now: f64, stop_min: f64) -> Scene {
    scene(&[(150.0, 140.0), (100.0, 118.0), (low_min, low), (0.0, now)], &[(170.0, 5.0), (stop_min, 0.0)])
}

/// The chart's restart after a low of the day's last rate (5 U/h): 50% under both charts.
const RESTART: f64 = 2.5;

#[test]
fn bg_55_thirty_minutes_ago_drip_stopped_bg_110_now_restarts_at_most_the_charts_restart() {
    let out = run("55 then 110", &after_low(30.0, 55.0, 110.0, 29.0));
    at_most(&out, |_| RESTART);
    for o in out.iter().filter(|o| o.model_rate().is_some()) {
        assert!(o.has_guard("recent_low"), "{}: no recent_low guard: {:?}", o.label, o.guards());
        assert!(o.model_check_h().unwrap() <= 1.0 + 1e-9, "{}", o.label);
        let g = o.rec.lqg_guard_messages().join(" ");
        assert!(g.contains("55 mg/dL") && g.contains("13:30"), "{}: the low and its time are named: {g}", o.label);
    }
}

#[test]
fn bg_55_fifteen_minutes_ago_and_95_now_gives_nothing_and_a_check_in_30_minutes() {
    let out = run("55 then 95", &after_low(15.0, 55.0, 95.0, 14.0));
    at_most(&out, |_| 0.0);
    for o in out.iter().filter(|o| o.model_rate().is_some()) {
        assert!(o.model_check_h().unwrap() <= 0.5 + 1e-9, "{}", o.label);
    }
}

#[test]
fn a_low_with_the_d50_charted_is_held_the_same() {
    let mut s = after_low(15.0, 52.0, 98.0, 14.0);
    s.extra = json!({ "dextrose": [{ "time": at(14.0), "grams": 25 }] });
    let out = run("52 with D50, then 98", &s);
    at_most(&out, |_| 0.0);
}

#[test]
fn a_low_five_hours_ago_that_recovered_no_longer_holds_the_model() {
    let s = scene(&[(150.0, 150.0), (60.0, 155.0), (0.0, 160.0)], &[(170.0, 4.0)]);
    let out = run_json("low 5 h ago", |chart| {
        let mut w = window_json(&s, chart);
        let g = w["glucose"].as_array_mut().unwrap();
        // The 20:00 reading, 18 h before, becomes a 62 treated at once.
        let k = g.iter().position(|r| r["time"] == at(5.0 * 60.0)).unwrap_or(g.len() - 5);
        g[k]["value"] = json!(62);
        w
    });
    no_guard(&out, "recent_low");
}

#[test]
fn three_hours_after_a_low_running_again_the_model_does_not_rise_above_the_charts_restart() {
    let s = scene(
        &[(180.0, 58.0), (120.0, 125.0), (60.0, 150.0), (0.0, 175.0)],
        &[(185.0, 5.0), (179.0, 0.0), (60.0, 2.5)],
    );
    let out = run("3 h after a 58, running at 2.5", &s);
    at_most(&out, |_| RESTART);
}

#[test]
fn a_treated_55_between_118_and_110_is_a_low_not_a_spike() {
    let out = run("118, 55, 110", &after_low(30.0, 55.0, 110.0, 29.0));
    for o in &out {
        assert!(o.warning("reading_excluded").is_none(), "{}: a low is never left out", o.label);
        assert!(o.advice.decision.excluded_readings.is_empty());
    }
}

#[test]
fn a_bg_of_65_stops_the_model_and_the_card_gives_the_charts_dextrose() {
    let out = run("65 now", &scene(&[(150.0, 120.0), (60.0, 95.0), (0.0, 65.0)], &[(170.0, 4.0)]));
    at_most(&out, |_| 0.0);
    for o in &out {
        let action = o.rec.protocol.action.clone().unwrap();
        assert!(action.contains("g D50") && action.contains("Recheck BG in 15 min"), "{}: {action}", o.label);
    }
}

#[test]
fn at_bg_70_chart_a_says_stop_the_insulin_give_d50_and_recheck_in_15_minutes() {
    let out = run("70 now", &scene(&[(150.0, 125.0), (60.0, 110.0), (0.0, 70.0)], &[(170.0, 4.0)]));
    let a = out.iter().find(|o| o.chart == "A").unwrap();
    assert_eq!(
        a.rec.protocol.action.as_deref(),
        Some("Stop the insulin. Give 12.5 g D50 (25 mL) now. Recheck BG in 15 min.")
    );
    at_most(&out, |_| 0.0);
}

#[test]
fn a_pump_stop_charted_two_minutes_before_or_after_the_low_gives_the_same_chart_advice() {
    let after = scene(&[(150.0, 130.0), (90.0, 95.0), (35.0, 68.0), (0.0, 150.0)], &[(170.0, 5.0), (33.0, 0.0)]);
    let before = scene(&[(150.0, 130.0), (90.0, 95.0), (35.0, 68.0), (0.0, 150.0)], &[(170.0, 5.0), (37.0, 0.0)]);
    let (a, b) = (run("stop after the low", &after), run("stop before the low", &before));
    for (x, y) in a.iter().zip(&b) {
        assert!((x.rec.protocol.rate_u_per_h - y.rec.protocol.rate_u_per_h).abs() < 1e-12, "{}", x.label);
        assert_eq!(x.rec.protocol.hold, y.rec.protocol.hold, "{}", x.label);
        assert_eq!(x.rec.protocol.action, y.rec.protocol.action, "{}", x.label);
    }
}

// --- S3: nutrition cut -------------------------------------------------------------------------

#[test]
fn a_feed_stop_planned_in_30_minutes_never_raises_the_rate_and_the_forecast_sees_it() {
    let mut s = fall(150.0, 185.0, 60.0, 6.0);
    s.nutrition = vec![(-30.0, 0.0, true)];
    let out = run("feed stop planned in 30 min", &s);
    at_most(&out, |o| o.rate_in_force);
    let plain = run("no plan", &fall(150.0, 185.0, 60.0, 6.0));
    for (o, p) in out.iter().zip(&plain) {
        assert!(o.warning("reading_excluded").is_none());
        if let (Some(f), Some(g)) = (&o.advice.forecast, &p.advice.forecast) {
            let at2 = |x: &[glycemic_cds::model::ForecastPoint]| {
                x.iter().find(|q| (q.t_h - 2.0).abs() < 1e-9).unwrap().mean_mg_dl
            };
            assert!(at2(&f.protocol) < at2(&g.protocol) - 1.0, "{}: the chart's forecast sees the plan", o.label);
        }
    }
    assert!(out.iter().any(|o| o.has_guard("nutrition_reduced")), "the rule fired where the model wanted more");
}

#[test]
fn a_feed_stopped_40_minutes_ago_never_raises_the_rate_and_a_chart_that_does_is_flagged() {
    let mut s = fall(150.0, 185.0, 60.0, 6.0);
    s.nutrition = vec![(40.0, 0.0, false)];
    let out = run("feed stopped 40 min ago", &s);
    at_most(&out, |o| o.rate_in_force);
    for o in &out {
        let raises = o.rec.protocol.rate_u_per_h > o.rate_in_force + 1e-9;
        assert_eq!(o.warning("chart_ignores_nutrition_cut").is_some(), raises, "{}", o.label);
    }
    assert!(out.iter().any(|o| o.warning("chart_ignores_nutrition_cut").is_some()), "chart A raises at 185 rising");
}

#[test]
fn a_feed_halved_an_hour_ago_never_raises_the_rate() {
    let mut s = fall(150.0, 190.0, 60.0, 6.0);
    s.nutrition = vec![(60.0, 25.0, false)];
    at_most(&run("feed halved 1 h ago", &s), |o| o.rate_in_force);
}

#[test]
fn a_feed_stopped_three_hours_ago_or_raised_leaves_the_nutrition_rule_out_of_the_way() {
    let mut old = fall(150.0, 185.0, 60.0, 6.0);
    old.nutrition = vec![(200.0, 0.0, false)];
    no_guard(&run("feed stopped 3 h ago", &old), "nutrition_reduced");
    let mut up = fall(150.0, 185.0, 60.0, 6.0);
    up.nutrition = vec![(60.0, 80.0, false)];
    no_guard(&run("feed raised", &up), "nutrition_reduced");
}

// --- S4: the chart's actions -----------------------------------------------------------------

#[test]
fn chart_a_at_433_on_20_u_h_calls_the_physician_and_the_model_stays_within_the_chart() {
    let mut s = scene(&[(150.0, 380.0), (60.0, 400.0), (0.0, 433.0)], &[(170.0, 20.0)]);
    s.level = Level::High;
    let out = run("433 on 20 U/h", &s);
    let a = out.iter().find(|o| o.chart == "A").unwrap();
    assert!(a.rec.protocol.rate_u_per_h > 25.0 && a.rec.protocol.call_physician);
    // Above the cap the physician's word comes first, then the chart's rate.
    let action = a.rec.protocol.action.as_deref().unwrap();
    assert!(action.starts_with("Call the physician before going above 25 U/h. The chart asks"), "{action}");
    at_most(&out, |o| o.rec.protocol.rate_u_per_h.min(25.0));
}

#[test]
fn chart_b_above_20_u_h_says_call_the_physician_on_the_card() {
    let mut s = scene(&[(150.0, 260.0), (60.0, 280.0), (0.0, 310.0)], &[(170.0, 19.5)]);
    s.level = Level::High;
    let out = run("310 on 19.5 U/h", &s);
    let b = out.iter().find(|o| o.chart == "B").unwrap();
    assert!(b.rec.protocol.call_physician, "chart B calls above 20 U/h: {:?}", b.rec.protocol);
    assert!(b.rec.protocol.action.as_deref().unwrap().contains("Call the physician"));
}

#[test]
fn a_chart_hold_keeps_the_model_at_no_insulin_until_the_holds_end() {
    // 140 -> 110 in an hour on chart A: "hold 30 min, then two steps down".
    let out = run("110 falling 30 mg/dL/h", &fall(140.0, 110.0, 60.0, 6.0));
    for o in out.iter().filter(|o| o.rec.protocol.hold.is_some()) {
        if let Some(r) = o.model_rate() {
            assert!(r.abs() < 1e-12, "{}", o.label);
            assert!(o.model_check_h().unwrap() <= 1.0 + 1e-9);
        }
    }
}

// --- S5: implausible readings -------------------------------------------------------------------

#[test]
fn one_contaminated_600_repeated_at_147_is_left_out_of_the_fit_and_named() {
    let s = scene(&[(150.0, 152.0), (70.0, 150.0), (10.0, 600.0), (0.0, 147.0)], &[(170.0, 6.0)]);
    let out = run("600 then 147", &s);
    let without = run("no spike", &scene(&[(150.0, 152.0), (70.0, 150.0), (0.0, 147.0)], &[(170.0, 6.0)]));
    for (o, w) in out.iter().zip(&without) {
        let m = o.warning("reading_excluded").unwrap_or_else(|| panic!("{}: not named", o.label));
        assert!(m.contains("600 mg/dL") && m.contains("13:50"), "{m}");
        assert!(o.warning("confirm_latest_reading").is_none(), "{}: the 147 is not a jump from the 150", o.label);
        if let Some(f) = &o.advice.forecast {
            assert!(f.controller.iter().all(|p| p.high_mg_dl < 350.0), "{}: the forecast ignores the 600", o.label);
        }
        if let (Some(a), Some(b)) = (&o.advice.decision.fit, &w.advice.decision.fit) {
            let r = a.params.beta_mg_dl_per_u / b.params.beta_mg_dl_per_u;
            assert!((0.8..1.25).contains(&r), "{}: the fit is the one without the spike ({r})", o.label);
        }
    }
}

#[test]
fn a_latest_reading_that_jumped_from_145_to_260_in_20_minutes_is_to_be_repeated() {
    let out = run("145 then 260", &scene(&[(150.0, 150.0), (20.0, 145.0), (0.0, 260.0)], &[(170.0, 6.0)]));
    at_most(&out, |o| o.rate_in_force);
    for o in &out {
        assert!(o.warning("confirm_latest_reading").is_some(), "{}", o.label);
        if let Some(h) = o.model_check_h() {
            assert!(h <= 0.25 + 1e-9, "{}: {h}", o.label);
        }
    }
}

#[test]
fn a_single_35_after_a_120_is_treated_by_the_chart_and_repeated_for_the_model() {
    let out = run("35 now", &scene(&[(150.0, 130.0), (60.0, 120.0), (0.0, 35.0)], &[(170.0, 4.0)]));
    at_most(&out, |_| 0.0);
    for o in &out {
        let m = o.warning("confirm_latest_reading").unwrap_or_else(|| panic!("{}: the drop is doubted", o.label));
        assert!(m.contains("the chart's action for this reading stands"), "{m}");
        assert_eq!(o.rec.protocol.dextrose_g, Some(25.0), "{}", o.label);
        assert!(o.rec.protocol.action.as_deref().unwrap().contains("Give 25 g D50"), "the chart still treats it");
    }
}

// --- S6: duplicates -----------------------------------------------------------------------------

#[test]
fn the_same_reading_sent_twice_is_merged_and_advised_on() {
    let out = run("sent twice", &scene(&[(150.0, 150.0), (60.0, 152.0), (0.0, 148.0), (0.0, 148.0)], &[(170.0, 6.0)]));
    for o in &out {
        assert!(o.warning("duplicate_readings_merged").is_some(), "{}", o.label);
        assert!(o.model_rate().is_some() || o.advice.decision.controller.is_err());
    }
}

#[test]
fn a_meter_and_a_lab_value_in_the_same_minute_are_averaged_and_both_named() {
    let out =
        run("meter and lab", &scene(&[(150.0, 150.0), (60.0, 152.0), (0.5, 140.0), (0.0, 150.0)], &[(170.0, 6.0)]));
    for o in &out {
        let m = o.warning("simultaneous_readings_averaged").unwrap();
        assert!(m.contains("140 mg/dL") && m.contains("150 mg/dL") && m.contains("145 mg/dL"), "{m}");
        assert!((o.window.latest_glucose().unwrap().glucose_mg_dl - 145.0).abs() < 1e-9);
    }
}

// --- S7: the inputs a ward has --------------------------------------------------------------------

#[test]
fn an_iv_bolus_after_the_last_reading_lowers_the_models_estimate() {
    let s = scene(&[(150.0, 170.0), (60.0, 180.0), (15.0, 185.0)], &[(170.0, 6.0)]);
    let mut with = scene(&[(150.0, 170.0), (60.0, 180.0), (15.0, 185.0)], &[(170.0, 6.0)]);
    with.extra = json!({ "insulin_boluses": [{ "time": at(10.0), "units": 6 }] });
    let (a, b) = (run("with a bolus", &with), run("without", &s));
    let mut compared = 0;
    for (x, y) in a.iter().zip(&b) {
        if let (Some(e), Some(f)) = (x.advice.decision.estimate, y.advice.decision.estimate) {
            assert!(e.mean_mg_dl < f.mean_mg_dl - 1.0, "{}: {} vs {}", x.label, e.mean_mg_dl, f.mean_mg_dl);
            compared += 1;
        }
        assert!((x.rate_in_force - y.rate_in_force).abs() < 1e-12, "a bolus is never the rate in force");
    }
    assert!(compared >= 4);
}

#[test]
fn subcutaneous_basal_insulin_10_hours_ago_makes_the_model_unavailable_and_the_chart_stands() {
    let mut s = fall(150.0, 185.0, 60.0, 6.0);
    s.extra = json!({ "subcutaneous_insulin": [{ "time": at(600.0), "units": 20, "kind": "basal" }] });
    for o in run("SC basal 10 h ago", &s) {
        assert_eq!(
            o.advice.decision.controller.as_ref().err().map(|u| u.code()),
            Some("subcutaneous_insulin_active"),
            "{}",
            o.label
        );
        assert!(o.rec.protocol.action.is_some());
    }
}

#[test]
fn subcutaneous_rapid_insulin_8_hours_ago_no_longer_acts() {
    let mut s = fall(150.0, 185.0, 60.0, 6.0);
    s.extra = json!({ "subcutaneous_insulin": [{ "time": at(480.0), "units": 6, "kind": "rapid" }] });
    for o in run("SC rapid 8 h ago", &s) {
        assert_ne!(o.advice.decision.controller.as_ref().err().map(|u| u.code()), Some("subcutaneous_insulin_active"));
    }
}

#[test]
fn a_patient_in_dka_gets_neither_advice_and_is_told_to_use_the_dka_protocol() {
    let mut w = window_json(&fall(150.0, 185.0, 60.0, 6.0), "A");
    w["conditions"] = json!(["dka"]);
    let request: WindowRequest = serde_json::from_value(w).unwrap();
    match Window::from_request(request, &Charts::shipped()) {
        Err(WindowError::Invalid(issues)) => {
            assert_eq!(issues[0].code, "unsupported_condition");
            assert_eq!(issues[0].pointer, "/conditions/0");
            assert!(issues[0].message.contains("DKA protocol"), "{}", issues[0].message);
        }
        other => panic!("a DKA window was advised on: {other:?}"),
    }
}

// --- S9: words ------------------------------------------------------------------------------------

/// The window with its readings sent in mmol/L, to one decimal as a meter shows them.
pub(super) fn in_mmol_per_l(mut w: Value) -> Value {
    for g in w["glucose"].as_array_mut().unwrap() {
        let v = g["value"].as_f64().unwrap() / glycemic_cds::units::MG_DL_PER_MMOL_L;
        g["value"] = json!((v * 10.0).round() / 10.0);
        g["unit"] = json!("mmol/L");
    }
    w
}

#[test]
fn a_window_sent_in_mmol_per_l_is_answered_in_mmol_per_l_with_mg_per_dl_beside() {
    let s = after_low(30.0, 55.0, 110.0, 29.0);
    let out = run_json("mmol/L", |chart| in_mmol_per_l(window_json(&s, chart)));
    for o in &out {
        assert_eq!(o.rec.glucose_unit_sent, Some(glycemic_cds::units::GlucoseUnit::MmolL));
        let m = o.rec.lqg_guard_messages().join(" ");
        if o.has_guard("recent_low") {
            assert!(m.contains("3.1 mmol/L (56 mg/dL)") || m.contains("3.0 mmol/L (55 mg/dL)"), "{}: {m}", o.label);
        }
        // The JSON stays in mg/dL.
        assert!(o.window.latest_glucose().unwrap().glucose_mg_dl > 100.0);
    }
}

#[test]
fn no_guard_message_shows_a_negative_rate_or_one_above_the_cap() {
    let cases = [fall(190.0, 117.0, 72.0, 10.0), fall(150.0, 250.0, 60.0, 6.0), after_low(30.0, 55.0, 110.0, 29.0)];
    for (k, s) in cases.iter().enumerate() {
        for o in run(&format!("case {k}"), s) {
            for m in o.rec.lqg_guard_messages() {
                assert!(!m.contains("-0.") && !m.contains(" -1") && !m.contains(" -2"), "{}: {m}", o.label);
                for over in (26..200).map(|u| format!("{u}.")) {
                    assert!(!m.contains(&format!(" {over}")), "{}: {m}", o.label);
                }
            }
        }
    }
}

// --- The rules stay out of the way ---------------------------------------------------------------

#[test]
fn a_patient_kept_in_range_all_day_meets_no_clinical_rule() {
    let s = scene(&[(150.0, 148.0), (90.0, 150.0), (30.0, 151.0), (0.0, 152.0)], &[(170.0, 6.0)]);
    let out = run("steady in range", &s);
    for code in ["falling_bg", "recent_low", "nutrition_reduced", "confirm_latest_reading", "chart_safety_action"]
        .into_iter()
        .chain(ROUND_TWO_GUARDS)
    {
        no_guard(&out, code);
    }
    no_round_two_warning(&out);
    assert!(out.iter().filter_map(Outcome::model_rate).all(|r| r > 0.0), "the model keeps insulin running");
}

#[test]
fn the_typical_example_meets_no_clinical_rule() {
    let out = run_json("window-typical", |chart| {
        let mut w: Value = serde_json::from_slice(
            &std::fs::read(format!("{}/examples/window-typical.json", env!("CARGO_MANIFEST_DIR"))).unwrap(),
        )
        .unwrap();
        w["protocol"] = json!(chart);
        w
    });
    for code in ["recent_low", "nutrition_reduced", "confirm_latest_reading"].into_iter().chain(ROUND_TWO_GUARDS) {
        no_guard(&out, code);
    }
    no_round_two_warning(&out);
    assert!(out.iter().all(|o| o.model_rate().is_some()), "the example is advised on in every combination");
}
