//! Named single windows of the second clinical review (`docs/design/clinical-rules.md`): records
//! that cannot be right, a need that rose, carbohydrate that stopped, a stale reading, an
//! interruption, rates charted at one minute, noise among 15-min readings and the chart's words
//! above the cap. Each is run under charts A and B, both controllers, with and without the
//! ward's prior (the helpers of `clinical_cases`), and asserts what a pharmacist would.

use glycemic_cds::wire::LqgSection;
use serde_json::{Value, json};
use time::OffsetDateTime;
use time::format_description::well_known::Rfc3339;

use super::clinical_cases::{
    DECISION, Level, Outcome, Scene, after_low, at, at_most, fall, in_mmol_per_l, no_guard, run, run_json, scene,
    window_json,
};

/// Minutes before the decision of a record's time.
fn minutes_before(time: &Value) -> f64 {
    let t = OffsetDateTime::parse(time.as_str().unwrap(), &Rfc3339).unwrap();
    (DECISION - t).as_seconds_f64() / 60.0
}

/// The window with its insulin at `rate` from `minutes` before the decision on (later records
/// of the day left out).
fn insulin_from(mut w: Value, minutes: f64, rate: f64) -> Value {
    let mut kept: Vec<Value> =
        w["insulin"].as_array().unwrap().iter().filter(|r| minutes_before(&r["time"]) > minutes).cloned().collect();
    kept.push(json!({ "time": at(minutes), "rate_u_per_h": rate }));
    w["insulin"] = json!(kept);
    w
}

/// The scene's window with every reading `edit` returns `None` for left out, and the others
/// set to what it returns.
fn with_readings(s: &Scene, chart: &str, edit: impl Fn(f64, f64) -> Option<f64>) -> Value {
    let mut w = window_json(s, chart);
    let kept: Vec<Value> = w["glucose"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|g| {
            let v = edit(minutes_before(&g["time"]), g["value"].as_f64().unwrap())?;
            let mut g = g.clone();
            g["value"] = json!(v);
            Some(g)
        })
        .collect();
    w["glucose"] = json!(kept);
    w
}

fn warned<'a>(o: &'a Outcome, code: &str) -> &'a str {
    o.rec
        .warnings
        .iter()
        .find(|w| w.code == code)
        .map(|w| w.message.as_str())
        .unwrap_or_else(|| panic!("{}: no {code}: {:?}", o.label, o.rec.warnings))
}

fn never_warned(out: &[Outcome], code: &str) {
    for o in out {
        assert!(o.warning(code).is_none(), "{}: {code}: {:?}", o.label, o.warning(code));
    }
}

// --- A record that cannot be right -------------------------------------------------------------

/// The day's drip (5-8 U/h) with one rate charted `rate` an hour ago.
fn slipped(rate: f64) -> Scene {
    scene(&[(150.0, 150.0), (60.0, 152.0), (0.0, 149.0)], &[(170.0, 4.0), (60.0, rate)])
}

#[test]
fn a_drip_charted_at_40_among_hours_of_4_is_questioned_first_and_never_followed() {
    let out = run("40 for 4.0", &slipped(40.0));
    // The day's highest plausible rate is 8 U/h; the rate in force is the 4.0 before the slip.
    at_most(&out, |_| 8.0);
    for o in &out {
        let m = warned(o, "confirm_insulin_rate");
        assert!(m.starts_with("Check the pump: the charted rate is 40 U/h (at 13:00"), "{}: {m}", o.label);
        let action = o.rec.protocol.action.as_deref().unwrap();
        assert!(!action.contains("40.0 U/h"), "{}: the chart follows the slip: {action}", o.label);
        assert!((o.rate_in_force - 4.0).abs() < 1e-12, "{}: the slip is left out of the rate in force", o.label);
        assert_eq!(o.card.indicator, "critical", "{}", o.label);
        assert!(o.card.summary.starts_with("Check the pump: the charted rate is 40 U/h"), "{}", o.card.summary);
        if let Some(f) = &o.advice.decision.estimate {
            assert!(f.mean_mg_dl > 100.0, "{}: the estimate ignores the 40 U/h ({})", o.label, f.mean_mg_dl);
        }
    }
}

#[test]
fn slips_to_25_and_to_60_are_questioned_and_a_step_from_8_to_12_is_not() {
    for rate in [25.0, 60.0] {
        for o in run(&format!("slip to {rate}"), &slipped(rate)) {
            assert!(warned(&o, "confirm_insulin_rate").contains(&format!("{rate:.0} U/h")), "{}", o.label);
        }
    }
    let stepped = scene(&[(150.0, 210.0), (60.0, 230.0), (0.0, 236.0)], &[(170.0, 8.0), (60.0, 12.0)]);
    let out = run("8 to 12", &stepped);
    never_warned(&out, "confirm_insulin_rate");
    no_guard(&out, "implausible_record");
}

#[test]
fn a_feed_charted_at_400_ml_per_h_and_dextrose_at_55_g_per_h_are_questioned() {
    let mut feed = fall(150.0, 160.0, 60.0, 6.0);
    feed.nutrition = vec![(90.0, 400.0, false)];
    for o in run("feed at 400 mL/h", &feed) {
        assert!(warned(&o, "confirm_nutrition_rate").starts_with("Check the feed pump: the charted rate is 400 mL/h"));
        assert_eq!(o.card.indicator, "critical");
        if let Some(r) = o.model_rate() {
            assert!(r <= o.rate_in_force + 1e-9, "{}", o.label);
        }
    }
    let mut dextrose = fall(150.0, 160.0, 60.0, 6.0);
    dextrose.extra = json!({ "dextrose": [{ "start": at(120.0), "grams_per_h": 55 }] });
    for o in run("dextrose at 55 g/h", &dextrose) {
        assert!(warned(&o, "confirm_dextrose_rate").contains("55 g/h"), "{}", o.label);
    }
}

// --- A need that rose ---------------------------------------------------------------------------

/// BG 305-344 for the last 7 h on 6 U/h, after a day at about 150.
fn rose_for_seven_hours(chart: &str) -> Value {
    let s = scene(&[(150.0, 330.0), (60.0, 338.0), (0.0, 344.0)], &[]);
    let w = with_readings(&s, chart, |m, v| Some(if m <= 420.0 && m > 150.0 { 305.0 + (420.0 - m) / 12.0 } else { v }));
    insulin_from(w, 480.0, 6.0)
}

#[test]
fn bg_305_to_344_for_seven_hours_on_6_u_h_is_treated_at_least_as_the_chart_and_the_physician_is_called() {
    let out = run_json("305-344 for 7 h", rose_for_seven_hours);
    assert!(out.iter().any(|o| o.advice.decision.basal_change.is_some()), "the rise is followed nowhere");
    let advised = at_most(&out, |_| 25.0);
    assert!(advised >= 4, "the model advised in too few combinations");
    for o in &out {
        if let Some(r) = o.model_rate() {
            let chart = o.rec.protocol.rate_u_per_h.min(25.0);
            assert!(r >= chart - 1e-9, "{}: model {r} U/h below the chart's {chart}: {:?}", o.label, o.guards());
        }
        let m = warned(o, "persistent_hyperglycaemia");
        assert!(m.contains("above 300 mg/dL for 7 h despite 6.0 U/h: call the physician"), "{}: {m}", o.label);
        if o.advice.decision.basal_change.is_some() {
            // The fit follows the rise from the reading it began at, 8 h before.
            let m = warned(o, "basal_glucose_rose");
            assert!(m.starts_with("BG has run far higher since 06:00"), "{}: {m}", o.label);
        }
        assert_ne!(o.card.indicator, "info", "{}", o.label);
        assert!(o.card.summary.starts_with("BG has been above 300 mg/dL for 7 h"), "{}", o.card.summary);
    }
}

#[test]
fn after_seven_hours_at_305_to_344_the_risk_bounded_fit_itself_follows_the_rise_not_only_the_floor() {
    // The rule that floors the model at the chart left out: what the fit alone gives, with one
    // basal glucose for the window and with the change followed.
    use glycemic_cds::advice::AdviceSettings;
    use glycemic_cds::control::{Controller, ControllerKind, RuleMask};
    use glycemic_cds::model::FollowChange;
    use glycemic_cds::protocol::Charts;
    use glycemic_cds::window::{Window, WindowRequest};
    let charts = Charts::shipped();
    let prior = super::clinical_cases::prior();
    let (mut higher, mut advised) = (0, 0);
    for chart_id in ["A", "B"] {
        let request: WindowRequest = serde_json::from_value(rose_for_seven_hours(chart_id)).unwrap();
        let window = Window::from_request(request, &charts).unwrap();
        let chart = charts.get(chart_id).unwrap();
        for kind in ControllerKind::ALL {
            for with_prior in [false, true] {
                let rate = |follow: FollowChange| {
                    let mut s = AdviceSettings { controller: Controller::of_kind(kind), ..AdviceSettings::default() };
                    s.envelope.without = RuleMask::of(&["high_need_floor"]).unwrap();
                    s.fit.change.follow = follow;
                    let s = if with_prior { s.with_prior(prior) } else { s };
                    let a = glycemic_cds::advice::advise(&window, chart, &s).unwrap();
                    let basal = a.decision.fit.as_ref().map(|f| f.params.basal_glucose_mg_dl);
                    (a.decision.controller.as_ref().ok().map(|c| c.rate_u_per_h), basal, a.decision.basal_change)
                };
                let (off, basal_off, none) = rate(FollowChange::Off);
                let (on, basal_on, change) = rate(FollowChange::Rise);
                let label = format!("chart {chart_id}, {}, prior {with_prior}", kind.name());
                println!(
                    "{label}: one basal {basal_off:?} mg/dL -> {off:?} U/h; followed {change:?}: basal {basal_on:?} -> {on:?} U/h"
                );
                assert!(none.is_none());
                if kind == ControllerKind::Paper {
                    // The paper's controller keeps the paper's fit.
                    assert!(change.is_none() && on == off, "{label}");
                    continue;
                }
                let (Some(off), Some(on)) = (off, on) else { continue };
                advised += 1;
                // Following never lowers the rate; it is taken where it lifts it, by at most the
                // step limit over the 6 U/h in force (6 + max(3, 3) = 9 U/h).
                assert!(on >= off - 1e-9, "{label}: following the rise lowered the rate, {off} to {on}");
                match change {
                    Some(change) => {
                        assert!(
                            (-9.0..=-5.0).contains(&change.at_h),
                            "{label}: the change is put at {} h",
                            change.at_h
                        );
                        // The basal glucose is the one BG has run at since (305-344), not the day's.
                        assert!(basal_on.unwrap() >= 300.0, "{label}: basal {basal_on:?} after the change");
                        assert!(on > off + 0.5 && on <= off.max(9.0) + 1e-9, "{label}: {off} -> {on} U/h");
                        higher += 1;
                    }
                    None => assert!((on - off).abs() < 1e-9, "{label}: {off} -> {on}"),
                }
            }
        }
    }
    // Without the prior (the one-basal fit's basal glucose at its bound, the equilibrium cap at
    // 6 U/h) the rise is followed under both charts.
    assert!(advised == 4 && higher >= 2, "the rate rose in {higher} of {advised}");
}

#[test]
fn the_same_rise_with_its_last_reading_falling_to_300_is_not_followed() {
    // BG fell from 338 to 300 at the last check: the need may be falling back, so one basal
    // glucose stands (no `basal_glucose_rose`), though the step is there to be found.
    use glycemic_cds::advice::{AdviceSettings, advise};
    use glycemic_cds::control::{Controller, ControllerKind};
    use glycemic_cds::protocol::Charts;
    use glycemic_cds::window::{Window, WindowRequest};
    let fell = |chart: &str| {
        let mut w = rose_for_seven_hours(chart);
        let glucose = w["glucose"].as_array_mut().unwrap();
        let last = glucose.len() - 1;
        glucose[last]["value"] = json!(300.0);
        w
    };
    let out = run_json("rose, then 300", fell);
    never_warned(&out, "basal_glucose_rose");
    assert!(out.iter().all(|o| o.advice.decision.basal_change.is_none()));
    // The gate is what keeps it out: without "not falling" the same window is followed.
    let charts = Charts::shipped();
    let window = Window::from_request(serde_json::from_value::<WindowRequest>(fell("A")).unwrap(), &charts).unwrap();
    let mut s =
        AdviceSettings { controller: Controller::of_kind(ControllerKind::RiskBounded), ..AdviceSettings::default() };
    s.fit.change.not_falling = false;
    let a = advise(&window, charts.get("A").unwrap(), &s).unwrap();
    assert!(a.decision.basal_change.is_some(), "the step is not found even without the gate");
}

#[test]
fn a_rise_to_280_under_chart_b_lifts_the_model_to_the_chart_without_a_physician_call() {
    let s = scene(&[(150.0, 200.0), (60.0, 262.0), (0.0, 281.0)], &[(170.0, 6.0)]);
    let out = run("rise to 281", &s);
    for o in &out {
        if let Some(r) = o.model_rate() {
            assert!(r >= o.rec.protocol.rate_u_per_h.min(25.0) - 1e-9, "{}: {r} {:?}", o.label, o.guards());
        }
        assert!(o.warning("high_need").is_some(), "{}", o.label);
        assert!(o.warning("persistent_hyperglycaemia").is_none(), "{}: two readings above 250, none 300", o.label);
    }
    assert!(out.iter().filter(|o| o.chart == "B").any(|o| o.rec.protocol.rate_u_per_h > 6.0), "chart B steps up");
}

#[test]
fn a_high_bg_that_is_falling_is_not_floored_at_the_chart() {
    let mut s = scene(&[(150.0, 330.0), (60.0, 300.0), (0.0, 262.0)], &[(170.0, 16.0)]);
    s.level = Level::High;
    let out = run("high and falling", &s);
    no_guard(&out, "high_need_floor");
    never_warned(&out, "high_need");
}

// --- Carbohydrate that stopped ------------------------------------------------------------------

#[test]
fn a_tube_feed_stopped_70_minutes_ago_on_6_u_h_halves_the_insulin_and_checks_within_the_hour() {
    let mut s = fall(150.0, 152.0, 60.0, 6.0);
    s.nutrition = vec![(70.0, 0.0, false)];
    let out = run("feed stopped 70 min ago", &s);
    assert!(at_most(&out, |_| 3.0) >= 4);
    for o in &out {
        if let Some(h) = o.model_check_h() {
            assert!(h <= 1.0 + 1e-9, "{}: {h}", o.label);
        }
        let m = warned(o, "carbohydrate_stopped");
        assert!(
            m.starts_with("Tube feed stopped at 12:50") && m.contains("the model halves the insulin"),
            "{}: {m}",
            o.label
        );
        assert!(m.contains("the chart has no rule for a stop"), "{m}");
    }
}

#[test]
fn a_feed_stop_with_bg_220_and_rising_keeps_at_most_the_rate_in_force() {
    let mut s = fall(190.0, 222.0, 60.0, 6.0);
    s.nutrition = vec![(40.0, 0.0, false)];
    let out = run("feed stop, 222 rising", &s);
    at_most(&out, |o| o.rate_in_force);
    for o in out.iter().filter(|o| o.has_guard("carbohydrate_stopped")) {
        let m = o.rec.lqg_guard_messages().join(" ");
        assert!(m.contains("is above 200 mg/dL and rising"), "{}: {m}", o.label);
    }
}

#[test]
fn d10_stopped_50_minutes_ago_on_7_u_h_halves_the_insulin() {
    let mut s = fall(150.0, 148.0, 60.0, 7.0);
    s.extra = json!({ "dextrose": [{ "start": at(600.0), "end": at(50.0), "grams_per_h": 5 }] });
    let out = run("D10 stopped", &s);
    at_most(&out, |_| 3.5);
    for o in &out {
        assert!(warned(o, "carbohydrate_stopped").starts_with("Dextrose infusion stopped at 13:10"), "{}", o.label);
    }
}

/// A day on 5 U/h at about 150 with nutrition at `ml_per_h` of `carbs` g/L by `route`, stopped
/// 30 min before the decision.
fn feed_stopped_30_minutes_ago(ml_per_h: f64, carbs: f64, route: &'static str) -> impl Fn(&str) -> Value {
    move |chart: &str| {
        let mut w = window_json(&fall(150.0, 150.0, 60.0, 5.0), chart);
        w["nutrition"] = json!([
            { "time": at(1500.0), "rate_ml_per_h": ml_per_h, "carbs_g_per_l": carbs, "route": route },
            { "time": at(30.0), "rate_ml_per_h": 0, "carbs_g_per_l": carbs, "route": route }
        ]);
        w
    }
}

#[test]
fn parenteral_nutrition_that_ran_out_is_named_and_the_insulin_halved() {
    let out = run_json("TPN ran out", feed_stopped_30_minutes_ago(80.0, 140.0, "parenteral"));
    at_most(&out, |_| 2.5);
    for o in &out {
        assert!(warned(o, "carbohydrate_stopped").starts_with("Parenteral nutrition stopped at 13:30"), "{}", o.label);
    }
}

#[test]
fn a_trickle_feed_of_1_g_per_h_that_stopped_is_not_a_carbohydrate_stop() {
    let out = run_json("trickle stopped", feed_stopped_30_minutes_ago(10.0, 100.0, "enteral"));
    no_guard(&out, "carbohydrate_stopped");
    never_warned(&out, "carbohydrate_stopped");
}

// --- A stale reading ----------------------------------------------------------------------------

/// The day's readings with none in the last `minutes`.
fn last_reading_ago(minutes: f64) -> impl Fn(&str) -> Value {
    move |chart: &str| {
        // The day's readings are hourly until 4 h before; a later last one is added.
        let recent: Vec<(f64, f64)> = if minutes < 240.0 { vec![(minutes, 152.0)] } else { Vec::new() };
        let s = scene(&recent, &[]);
        insulin_from(with_readings(&s, chart, |m, v| (m >= minutes - 1e-9).then_some(v)), 600.0, 5.0)
    }
}

#[test]
fn a_last_bg_5_hours_old_is_measured_first_and_no_advice_changes_the_rate() {
    let out = run_json("last BG 5 h old", last_reading_ago(300.0));
    for o in &out {
        let m = warned(o, "stale_glucose");
        assert!(m.starts_with("Measure BG now: the last reading is 5 h old"), "{m}");
        assert_eq!(o.rec.protocol.next_check_at, o.rec.decision_time, "{}: the chart's check is now", o.label);
        assert!(o.rec.protocol.rate_u_per_h <= o.rate_in_force + 1e-9, "{}: the chart raised", o.label);
        assert!(o.rec.protocol.action.as_deref().unwrap().starts_with("Measure BG now"), "{}", o.label);
        assert_eq!(o.advice.decision.controller.as_ref().err().map(|u| u.code()), Some("stale_glucose"));
        assert!(o.card.summary.starts_with("Measure BG now: the last reading is 5 h old"), "{}", o.card.summary);
    }
}

#[test]
fn readings_3_hours_10_minutes_old_are_stale_and_2_hours_40_minutes_old_are_not() {
    for o in run_json("3 h 10 min", last_reading_ago(190.0)) {
        assert!(o.warning("stale_glucose").is_some(), "{}", o.label);
    }
    // Chart A checks at most every 2 h: 2 h 40 min is not too old. Chart B's longest wait is
    // shorter, so the same reading is stale there.
    let out = run_json("2 h 40 min", last_reading_ago(160.0));
    let (a, b): (Vec<&Outcome>, Vec<&Outcome>) = out.iter().partition(|o| o.chart == "A");
    assert!(a.iter().all(|o| o.warning("stale_glucose").is_none()));
    assert!(a.iter().any(|o| o.model_rate().is_some()));
    assert!(b.iter().all(|o| o.warning("stale_glucose").is_some()));
}

#[test]
fn a_stale_reading_is_named_when_the_model_has_too_little_data_too() {
    let out = run_json("6 h old, little data", |chart| {
        let s = scene(&[], &[]);
        insulin_from(with_readings(&s, chart, |m, v| (360.0..=480.0).contains(&m).then_some(v)), 600.0, 5.0)
    });
    for o in &out {
        assert!(warned(o, "stale_glucose").starts_with("Measure BG now: the last reading is 6 h old"), "{}", o.label);
    }
}

// --- An interruption ---------------------------------------------------------------------------

#[test]
fn a_drip_off_2_hours_for_a_line_problem_with_bg_248_rising_resumes_and_steps_up() {
    let s = scene(&[(150.0, 190.0), (60.0, 221.0), (0.0, 248.0)], &[(170.0, 6.0), (120.0, 0.0)]);
    let out = run("line off 2 h", &s);
    // The model restarts at most at the 6.0 before the stop and one step (1 U/h under chart A
    // and B at 6 U/h).
    at_most(&out, |_| 7.0);
    for o in &out {
        let action = o.rec.protocol.action.as_deref().unwrap();
        assert!(!action.contains("Hold") && !action.contains("75%"), "{}: the after-a-low rule: {action}", o.label);
        assert!(o.rec.protocol.rate_u_per_h > 6.0, "{}: 248 and rising steps up from 6.0: {action}", o.label);
        assert!(warned(o, "insulin_interrupted").contains("the insulin was off 2 h"), "{}", o.label);
    }
}

#[test]
fn an_interruption_of_40_minutes_is_one_and_a_stop_for_a_bg_of_85_is_not() {
    let s = scene(&[(150.0, 170.0), (60.0, 176.0), (0.0, 181.0)], &[(170.0, 5.0), (40.0, 0.0)]);
    for o in run("off 40 min", &s) {
        assert!(warned(&o, "insulin_interrupted").contains("off 40 min"), "{}", o.label);
    }
    let low = scene(&[(150.0, 120.0), (45.0, 85.0), (0.0, 150.0)], &[(170.0, 5.0), (44.0, 0.0)]);
    let out = run("stopped for 85", &low);
    never_warned(&out, "insulin_interrupted");
    no_guard(&out, "interruption_restart");
}

// --- Records at one minute, noise ---------------------------------------------------------------

#[test]
fn two_drip_rates_charted_in_the_same_minute_are_advised_on_and_the_other_named() {
    let out = run_json("two rates at 13:00", |chart| {
        let mut w = window_json(&fall(150.0, 160.0, 60.0, 6.0), chart);
        let insulin = w["insulin"].as_array_mut().unwrap();
        insulin.push(json!({ "time": at(60.0), "rate_u_per_h": 4.0 }));
        insulin.push(json!({ "time": at(60.0), "rate_u_per_h": 5.0 }));
        w
    });
    for o in &out {
        assert!(warned(o, "simultaneous_records").contains("5 U/h, is taken"), "{}", o.label);
        assert!((o.rate_in_force - 5.0).abs() < 1e-12);
    }
    assert!(out.iter().any(|o| o.model_rate().is_some()));
}

#[test]
fn three_records_at_one_minute_never_block_the_advice() {
    let out = run_json("three at 13:00", |chart| {
        let mut w = window_json(&fall(150.0, 160.0, 60.0, 6.0), chart);
        let insulin = w["insulin"].as_array_mut().unwrap();
        for r in [4.0, 0.0, 5.5] {
            insulin.push(json!({ "time": at(60.0), "rate_u_per_h": r }));
        }
        w
    });
    for o in &out {
        assert!(warned(o, "simultaneous_records").starts_with("3 insulin records"), "{}", o.label);
        assert!((o.rate_in_force - 5.5).abs() < 1e-12);
    }
}

/// 15-min readings over the last 90 min: `values`, the last now.
fn quarter_hourly(values: &[f64], rate: f64) -> Scene {
    let n = values.len();
    let recent: Vec<(f64, f64)> = values.iter().enumerate().map(|(k, &v)| (15.0 * (n - 1 - k) as f64, v)).collect();
    scene(&recent, &[(170.0, rate)])
}

#[test]
fn a_12_mg_dl_dip_among_15_minute_readings_does_not_stop_the_drip() {
    let out = run("12 mg/dL dip", &quarter_hourly(&[150.0, 151.0, 149.0, 150.0, 152.0, 150.0, 138.0], 6.0));
    for o in &out {
        for g in o.guards() {
            if let glycemic_cds::control::Guard::FallingBg { hold_above_mg_dl_per_h, .. } = g {
                assert!(hold_above_mg_dl_per_h.is_none(), "{}: a dip is held: {g:?}", o.label);
            }
        }
    }
}

#[test]
fn a_real_fall_among_15_minute_readings_is_still_held() {
    let out = run("15-min fall", &quarter_hourly(&[190.0, 176.0, 162.0, 147.0, 132.0, 117.0], 10.0));
    at_most(&out, |_| 0.0);
}

// --- The chart's words -----------------------------------------------------------------------------

#[test]
fn above_the_cap_the_chart_says_to_call_the_physician_before_its_rate() {
    let mut s = scene(&[(150.0, 380.0), (60.0, 400.0), (0.0, 433.0)], &[(170.0, 20.0)]);
    s.level = Level::High;
    let out = run("433 on 20", &s);
    let a = out.iter().find(|o| o.chart == "A").unwrap();
    let action = a.rec.protocol.action.as_deref().unwrap();
    assert!(action.starts_with("Call the physician before going above 25 U/h. The chart asks"), "{action}");
    for o in &out {
        for m in o.rec.lqg_guard_messages() {
            assert!(!m.contains("gives up to more than"), "{}: {m}", o.label);
        }
    }
}

#[test]
fn a_low_after_the_drip_was_stopped_is_still_a_low_not_an_interruption() {
    let out = run("55 then 110", &after_low(30.0, 55.0, 110.0, 29.0));
    never_warned(&out, "insulin_interrupted");
    for o in out.iter().filter(|o| o.model_rate().is_some()) {
        assert!(o.has_guard("recent_low"), "{}", o.label);
    }
}

// --- No insulin talk after a low ---------------------------------------------------------------

#[test]
fn after_a_bg_of_41_no_guard_speaks_of_insulin_and_the_forecast_keeps_to_what_25_g_can_do() {
    let out = run("41 now", &scene(&[(150.0, 120.0), (60.0, 95.0), (0.0, 41.0)], &[(170.0, 4.0)]));
    at_most(&out, |_| 0.0);
    for o in &out {
        assert_eq!(o.rec.protocol.dextrose_g, Some(25.0), "{}", o.label);
        no_guard(std::slice::from_ref(o), "hyperglycaemia_floor");
        for m in o.rec.lqg_guard_messages() {
            assert!(!m.contains("would need"), "{}: {m}", o.label);
        }
        // The chance of a high is kept for the record and marked for pages not to show.
        if let LqgSection::Available { risk: Some(r), .. } = &o.rec.lqg {
            assert!(r.after_low, "{}: the risk figures are not marked as after a low", o.label);
        }
        if let (Some(f), Some(e)) = (&o.advice.forecast, o.advice.decision.estimate) {
            // 25 g raises BG by at most 100 mg/dL in the forecast (4 mg/dL a gram); in 15 min the
            // feed adds about 10 more, and insulin, held at 0, nothing.
            let at_15 = f.controller.iter().find(|p| (p.t_h - 0.25).abs() < 1e-9).unwrap();
            let rise = at_15.mean_mg_dl - e.mean_mg_dl;
            assert!((40.0..=115.0).contains(&rise), "{}: a rise of {rise} mg/dL in 15 min", o.label);
        }
    }
}

#[test]
fn without_a_low_the_model_still_says_what_a_high_would_need() {
    // The same high window as the rise to 281, with no low in it: the bound that speaks of the
    // insulin a high needs is kept wherever the model reports it.
    let s = scene(&[(150.0, 200.0), (60.0, 262.0), (0.0, 281.0)], &[(170.0, 6.0)]);
    let out = run("281, no low", &s);
    for o in &out {
        if let LqgSection::Available { risk: Some(r), .. } = &o.rec.lqg {
            assert!(!r.after_low, "{}: no low, yet the chance of a high is withheld", o.label);
        }
    }
    assert!(
        out.iter().any(|o| o.has_guard("hyperglycaemia_floor")),
        "no arm reports the high's need: {:?}",
        out.iter().map(|o| o.guards()).collect::<Vec<_>>()
    );
}

// --- The chart's words in the window's unit ------------------------------------------------------

#[test]
fn on_an_mmol_per_l_window_the_charts_rule_reads_in_mmol_per_l() {
    // BG 12.2 mmol/L (220 mg/dL) rising on 4 U/h, sent in mmol/L: the rule a nurse reads names
    // its BG in mmol/L with mg/dL beside, never a bare mg/dL figure.
    let s = scene(&[(150.0, 180.0), (60.0, 200.0), (0.0, 220.0)], &[(170.0, 4.0)]);
    let out = run_json("220 in mmol/L", |chart| in_mmol_per_l(window_json(&s, chart)));
    for o in &out {
        let rule = o.rec.protocol.rule.replace(" (the formula takes BG in mg/dL)", "");
        assert!(rule.contains("mmol/L ("), "{}: {rule}", o.label);
        assert_eq!(rule.matches("mg/dL").count(), rule.matches("mmol/L").count(), "{}: {rule}", o.label);
    }
    // The same window in mg/dL keeps the chart's own words.
    for o in run("220 in mg/dL", &s) {
        assert!(!o.rec.protocol.rule.contains("mmol/L"), "{}: {}", o.label, o.rec.protocol.rule);
    }
}
