//! The whole recommendation, window JSON in: both advices, the guards and every case in which
//! the LQG advice is unavailable (the protocol's advice is still given in each).

use approx::assert_abs_diff_eq;
use glycemic_cds::advice::AdviceSettings;
use glycemic_cds::control::Controller;
use glycemic_cds::model::FitSettings;
use glycemic_cds::protocol::Charts;
use glycemic_cds::service::{self, Engine};
use glycemic_cds::wire::{LqgSection, Recommendation};
use serde_json::{Value, json};

fn example(name: &str) -> Value {
    let path = format!("{}/examples/{name}", env!("CARGO_MANIFEST_DIR"));
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn recommend_with(v: &Value, settings: &AdviceSettings) -> Recommendation {
    let engine = Engine::new(Charts::shipped(), *settings);
    service::advise(&engine, v.to_string().as_bytes(), None).expect("recommendation").recommendation
}

fn recommend(v: &Value) -> Recommendation {
    recommend_with(v, &AdviceSettings::default())
}

/// Under the paper's controller.
fn recommend_paper(v: &Value) -> Recommendation {
    let settings = AdviceSettings { controller: Controller::named("paper").unwrap(), ..AdviceSettings::default() };
    recommend_with(v, &settings)
}

fn unavailable_reason(r: &Recommendation) -> &str {
    match &r.lqg {
        LqgSection::Unavailable { reason, .. } => reason,
        LqgSection::Available { .. } => panic!("LQG unexpectedly available"),
    }
}

fn lqg(r: &Recommendation) -> (f64, f64, bool, Vec<&str>) {
    match &r.lqg {
        LqgSection::Available { rate_u_per_h, raw_rate_u_per_h, capped, guards, .. } => {
            (*rate_u_per_h, *raw_rate_u_per_h, *capped, guards.iter().map(|g| g.code.as_str()).collect())
        }
        LqgSection::Unavailable { reason, .. } => panic!("LQG unavailable: {reason}"),
    }
}

fn assert_protocol_given(r: &Recommendation) {
    assert!(!r.protocol.rule.is_empty());
    assert!(r.protocol.rate_u_per_h >= 0.0);
    assert!(r.next_check_at > r.decision_time);
}

#[test]
fn a_typical_window_gets_both_advices_and_forecasts_over_two_hours() {
    let r = recommend_paper(&example("window-typical.json"));
    let (rate, raw, capped, guards) = lqg(&r);
    assert!((0.0..=25.0).contains(&rate) && !capped && guards.is_empty());
    assert!((rate - raw).abs() <= 0.05 + 1e-9, "rounded to 0.1 U/h");
    let model = r.model.as_ref().unwrap();
    assert!(model.converged && model.bg_values_used == 19);
    assert_eq!(r.forecast.lqg.len(), 4); // 30, 60, 90, 120 min
    assert_eq!(r.forecast.protocol.len(), 4);
    for p in r.forecast.lqg.iter().chain(&r.forecast.protocol) {
        assert!(p.low_mg_dl < p.mean_mg_dl && p.mean_mg_dl < p.high_mg_dl);
    }
    // The band widens with the horizon.
    let width = |k: usize| r.forecast.lqg[k].high_mg_dl - r.forecast.lqg[k].low_mg_dl;
    assert!(width(3) > width(0));
    assert_protocol_given(&r);
}

#[test]
fn no_insulin_in_the_window_makes_the_lqg_unavailable_and_the_chart_starts_insulin() {
    let r = recommend(&example("window-no-insulin.json"));
    assert_eq!(unavailable_reason(&r), "no_insulin_in_window");
    assert!(r.protocol.rate_u_per_h > 0.0 && r.protocol.rule.contains("start"));
    assert!(r.forecast.lqg.is_empty() && r.forecast.protocol.is_empty());
    assert!(r.warnings.iter().any(|w| w.code == "forecast_unavailable"));
    assert!(r.model.as_ref().unwrap().warnings.iter().any(|w| w.code == "beta_not_identifiable"));
}

#[test]
fn fewer_than_three_glucose_values_make_the_lqg_unavailable() {
    let mut v = example("window-typical.json");
    let g = v["glucose"].as_array_mut().unwrap();
    g.drain(..g.len() - 2);
    let r = recommend(&v);
    assert_eq!(unavailable_reason(&r), "too_few_glucose_values");
    assert_protocol_given(&r);
    v["glucose"].as_array_mut().unwrap().remove(0);
    let r = recommend(&v);
    assert_eq!(unavailable_reason(&r), "too_few_glucose_values");
    assert!(r.model.is_none(), "one value cannot be fitted");
    assert_protocol_given(&r);
}

#[test]
fn a_last_glucose_older_than_4_h_makes_the_lqg_unavailable_and_bg_is_measured_now() {
    let mut v = example("window-typical.json");
    let g = v["glucose"].as_array_mut().unwrap();
    g.retain(|r| r["time"].as_str().unwrap() < "2026-03-02T09:59:00Z");
    let r = recommend(&v);
    assert_eq!(unavailable_reason(&r), "stale_glucose");
    assert!(!r.protocol.rule.is_empty());
    // Too old to act on: the chart's next check is now, and its action says so first.
    assert_eq!(r.next_check_at, r.decision_time);
    assert!(r.protocol.action.as_deref().unwrap().starts_with("Measure BG now: the last reading is "));
    assert!(r.warnings.iter().any(|w| w.code == "stale_glucose"));
}

#[test]
fn a_fit_that_did_not_converge_makes_the_lqg_unavailable() {
    let settings =
        AdviceSettings { fit: FitSettings { max_refine_iters: 1, ..Default::default() }, ..Default::default() };
    let r = recommend_with(&example("window-typical.json"), &settings);
    assert_eq!(unavailable_reason(&r), "fit_not_converged");
    assert!(!r.model.as_ref().unwrap().converged);
    assert_protocol_given(&r);
}

#[test]
fn when_several_reasons_apply_the_first_in_the_spec_order_is_reported() {
    // No insulin and only two values, both stale.
    let v = json!({
        "patient_id": "p", "decision_time": "2026-03-02T14:00:00Z", "protocol": "B",
        "glucose": [
            { "time": "2026-03-02T07:00:00Z", "value": 200, "unit": "mg/dL" },
            { "time": "2026-03-02T08:00:00Z", "value": 210, "unit": "mg/dL" }
        ]
    });
    assert_eq!(unavailable_reason(&recommend(&v)), "no_insulin_in_window");
}

#[test]
fn a_low_bg_gives_zero_lqg_insulin_and_the_guard_is_listed() {
    let r = recommend(&example("window-low.json"));
    let (rate, raw, _, guards) = lqg(&r);
    assert!(rate.abs() < 1e-12);
    assert!(raw.is_finite());
    assert!(guards.contains(&"hypoglycaemia_guard"));
    assert!(r.protocol.rate_u_per_h.abs() < 1e-12 && r.protocol.rule.contains("stop"));
}

#[test]
fn a_chart_dextrose_rescue_is_carried_by_the_lqg_and_raises_the_forecast() {
    let mut v = example("window-low.json");
    let last = v["glucose"].as_array().unwrap().len() - 1;
    v["glucose"][last]["value"] = json!(60);
    let r = recommend(&v);
    assert_eq!(r.protocol.dextrose_g, Some(12.5));
    let (rate, _, _, guards) = lqg(&r);
    assert!(rate.abs() < 1e-12);
    assert!(guards.contains(&"hypoglycaemia_guard") && guards.contains(&"dextrose_from_protocol"), "{guards:?}");
    match &r.lqg {
        LqgSection::Available { dextrose_g, state_estimate_mg_dl, .. } => {
            assert_eq!(*dextrose_g, Some(12.5));
            // 12.5 g over 1.6 dL/kg x 82 kg lifts the starting mean by about 95 mg/dL.
            assert!(r.forecast.lqg[0].mean_mg_dl > *state_estimate_mg_dl + 40.0);
        }
        LqgSection::Unavailable { .. } => unreachable!(),
    }
    // BG 60 is below 90: recheck in 15 min; the first forecast point is the next check.
    assert_eq!(r.next_check_at, r.decision_time + time::Duration::minutes(15));
    assert_eq!(r.forecast.lqg[0].time, r.next_check_at);
}

#[test]
fn a_very_high_bg_with_little_insulin_effect_is_capped_at_25_u_per_h() {
    // Rising to 450 mg/dL under a steep feed, with insulin that barely moved BG.
    let mut v = example("window-typical.json");
    let n = v["glucose"].as_array().unwrap().len();
    for (k, g) in v["glucose"].as_array_mut().unwrap().iter_mut().enumerate() {
        g["value"] = json!(220.0 + 230.0 * k as f64 / (n - 1) as f64);
    }
    v["nutrition"] = json!([{ "time": "2026-03-01T00:00:00Z", "rate_ml_per_h": 120, "carbs_g_per_l": 216 }]);
    let r = recommend_paper(&v);
    let (rate, raw, capped, guards) = lqg(&r);
    assert!(raw > 25.0, "raw {raw}");
    assert!((rate - 25.0).abs() < 1e-12 && capped && guards.contains(&"capped_at_max_rate"));
    // The risk-bounded controller on the same window: the step limit over the rate in force
    // holds the LQG's rise, the hyperglycaemia floor may pass it (R5), and then BG is checked
    // within the hour; it says which bounds acted.
    let r = recommend(&v);
    let in_force = v["insulin"].as_array().unwrap().last().unwrap()["rate_u_per_h"].as_f64().unwrap();
    let (rate, _, _, guards) = lqg(&r);
    println!("risk-bounded: {rate} U/h after {in_force} U/h, guards {guards:?}");
    assert!(guards.contains(&"step_limit"), "{rate} {guards:?}");
    if rate > in_force + 3.0f64.max(0.5 * in_force) + 1e-9 {
        assert!(guards.contains(&"hyperglycaemia_floor"), "{guards:?}");
        let LqgSection::Available { next_check_at: Some(next), .. } = &r.lqg else { panic!("no next check") };
        let decided = r.decision_time;
        assert!(*next - decided <= time::Duration::hours(1), "past the step limit: a check within the hour");
    }
}

#[test]
fn the_risk_bounded_advice_carries_its_bounds_risk_and_next_check() {
    let v = example("window-typical.json");
    let r = recommend(&v);
    let paper = recommend_paper(&v);
    let LqgSection::Available {
        controller,
        rate_u_per_h,
        paper_rate_u_per_h,
        next_check_at,
        guards,
        risk,
        target_mg_dl,
        ..
    } = &r.lqg
    else {
        panic!("unavailable")
    };
    println!("{}", serde_json::to_string_pretty(&r.lqg).unwrap());
    assert_eq!(controller.as_deref(), Some("risk-bounded"));
    // Mid-range of Protocol A's 120-150, not its top.
    assert_abs_diff_eq!(*target_mg_dl, 135.0);
    // The paper's rate is reported beside it and equals the paper controller's own advice.
    let (paper_rate, ..) = lqg(&paper);
    assert_abs_diff_eq!(paper_rate_u_per_h.unwrap(), paper_rate);
    // Every bound that moved the rate is listed with its value; exactly one set it.
    assert_eq!(guards.iter().filter(|g| g.binding).count(), 1, "{guards:?}");
    let binding = guards.iter().find(|g| g.binding).unwrap();
    assert!(binding.value_u_per_h.is_some());
    assert!(*rate_u_per_h <= binding.value_u_per_h.unwrap() + 1e-9, "rounded down to the binding bound");
    // The next check is the chart's or earlier.
    assert!(next_check_at.unwrap() <= r.next_check_at);
    // The risk figures: the advised rate keeps the chance constraint, and the two rates' risks
    // are ordered as the rates are. (With the first build's wide spread this case advised less
    // than the paper's rate; with the calibrated one, R3, it advises more: 6.2 against 5.3 U/h.)
    let risk = risk.unwrap();
    let LqgSection::Available { risk: paper_risk, .. } = &paper.lqg else { unreachable!() };
    assert!(risk.lqg.p_below_80_before_next_check <= 0.05 + 1e-3, "{risk:?}");
    assert!(risk.lqg.p_below_70_before_next_check <= risk.lqg.p_below_80_before_next_check);
    let (ours, theirs) = (risk.lqg.p_below_80_before_next_check, paper_risk.unwrap().lqg.p_below_80_before_next_check);
    // The paper's figures run to the chart's check; here the risk-bounded check is the same.
    assert_eq!(next_check_at.unwrap(), paper.next_check_at);
    assert!(*rate_u_per_h > paper_rate);
    assert!(ours >= theirs, "more insulin, no less risk: {ours} vs {theirs}");
    // Both controllers report the chart's rate's risk the same way when the next check is the same.
    if next_check_at == &paper_next_check(&paper) {
        assert_eq!(risk.protocol, paper_risk.unwrap().protocol);
    }
}

fn paper_next_check(r: &Recommendation) -> Option<time::OffsetDateTime> {
    match &r.lqg {
        LqgSection::Available { next_check_at, .. } => *next_check_at,
        LqgSection::Unavailable { .. } => None,
    }
}

#[test]
fn a_patient_specific_target_moves_the_lqg_aim_but_not_the_chart() {
    let base = recommend_paper(&example("window-typical.json"));
    let mut v = example("window-typical.json");
    v["target_mg_dl"] = json!({ "low": 100, "high": 130 });
    let r = recommend_paper(&v);
    let aim = |r: &Recommendation| match r.lqg {
        LqgSection::Available { target_mg_dl, raw_rate_u_per_h, .. } => (target_mg_dl, raw_rate_u_per_h),
        _ => unreachable!(),
    };
    assert_abs_diff_eq!(aim(&base).0, 150.0);
    assert_abs_diff_eq!(aim(&r).0, 130.0);
    assert!(aim(&r).1 > aim(&base).1, "a lower aim asks for more insulin");
    assert_abs_diff_eq!(r.protocol.rate_u_per_h, base.protocol.rate_u_per_h);
    assert_abs_diff_eq!(r.protocol.target_mg_dl.high, 150.0);
}

#[test]
fn a_timed_hold_restarts_in_the_protocol_forecast() {
    // BG falling fast through 130: Protocol A holds 30 min, then two steps down.
    let mut v = example("window-typical.json");
    let n = v["glucose"].as_array().unwrap().len();
    v["glucose"][n - 2]["value"] = json!(190);
    v["glucose"][n - 1]["value"] = json!(130);
    let r = recommend(&v);
    let hold = serde_json::to_value(&r.protocol.hold).unwrap();
    assert_eq!(hold["kind"], "timed");
    assert_eq!(hold["minutes"], 30.0);
    assert_eq!(hold["restart_at"], "2026-03-02T14:30:00Z");
    assert_eq!(r.next_check_at, r.decision_time + time::Duration::hours(1));
}

#[test]
fn the_recommendation_has_the_documented_shape_and_units() {
    let v = serde_json::to_value(recommend(&example("window-typical.json"))).unwrap();
    for key in [
        "patient_id",
        "decision_time",
        "engine_version",
        "protocol",
        "lqg",
        "model",
        "forecast",
        "next_check_at",
        "warnings",
    ] {
        assert!(v.get(key).is_some(), "missing {key}");
    }
    for key in [
        "id",
        "version",
        "target_mg_dl",
        "rate_u_per_h",
        "next_check_at",
        "hold",
        "dextrose_g",
        "rule",
        "call_physician",
    ] {
        assert!(v["protocol"].get(key).is_some(), "missing protocol.{key}");
    }
    for key in [
        "status",
        "rate_u_per_h",
        "raw_rate_u_per_h",
        "capped",
        "target_mg_dl",
        "state_estimate_mg_dl",
        "steady_state_rate_u_per_h",
        "gain",
        "hold_interval_h",
        "guards",
        "controller",
        "paper_rate_u_per_h",
        "next_check_at",
        "risk",
    ] {
        assert!(v["lqg"].get(key).is_some(), "missing lqg.{key}");
    }
    for arm in ["lqg", "protocol"] {
        for key in ["p_below_70_before_next_check", "p_below_80_before_next_check", "p_above_250_at_next_check"] {
            let p = v["lqg"]["risk"][arm][key].as_f64().unwrap_or(-1.0);
            assert!((0.0..=1.0).contains(&p), "lqg.risk.{arm}.{key} = {p}");
        }
    }
    for key in ["basal_glucose_mg_dl", "gamma_per_h", "sigma_mg_dl", "beta_mg_dl_per_u"] {
        assert!(v["model"]["params"][key].is_f64(), "missing model.params.{key}");
    }
    assert_eq!(v["lqg"]["status"], "available");
    assert_eq!(v["engine_version"], "glycemic-cds 0.1.0 (msg-lqg 10)");
}

/// The typical example cut to its last `hours` of BG.
fn last_hours(hours: f64) -> Value {
    let mut w = example("window-typical.json");
    let parse = |s: &str| time::OffsetDateTime::parse(s, &time::format_description::well_known::Rfc3339).unwrap();
    let decision = parse(w["decision_time"].as_str().unwrap());
    let kept: Vec<Value> = w["glucose"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|g| (decision - parse(g["time"].as_str().unwrap())).as_seconds_f64() <= hours * 3600.0)
        .cloned()
        .collect();
    w["glucose"] = Value::Array(kept);
    w
}

/// With the ward's prior the model advises from 4 h and 3 BG values on, and not below; the
/// limits without a prior are unchanged (12 h, 6 values).
#[test]
fn with_a_prior_too_little_data_means_under_4_hours_or_3_values() {
    let (_, prior) = glycemic_cds::model::PriorFile::parse(
        &std::fs::read(format!("{}/examples/prior-ward.json", env!("CARGO_MANIFEST_DIR"))).unwrap(),
    )
    .unwrap();
    let with_prior = AdviceSettings::default().with_prior(prior);
    let reason = |r: &Recommendation| match &r.lqg {
        LqgSection::Unavailable { reason, .. } => reason.clone(),
        LqgSection::Available { .. } => "available".to_string(),
    };
    for (hours, plain, prior) in [
        (3.0, "too_little_data", "too_little_data"),
        (5.0, "too_little_data", "available"),
        (11.0, "too_little_data", "available"),
        (24.0, "available", "available"),
    ] {
        let w = last_hours(hours);
        let (a, b) = (recommend(&w), recommend_with(&w, &with_prior));
        assert_eq!(reason(&a), plain, "{hours} h without a prior");
        assert_eq!(reason(&b), prior, "{hours} h with the prior");
        assert!(a.model.as_ref().unwrap().prior.is_none());
        assert!(b.model.as_ref().unwrap().prior.is_some());
    }
    // Two values over 5 h: too few, prior or not.
    let mut w = last_hours(5.0);
    let g = w["glucose"].as_array().unwrap().clone();
    w["glucose"] = Value::Array(vec![g[0].clone(), g[g.len() - 1].clone()]);
    assert_eq!(reason(&recommend_with(&w, &with_prior)), "too_few_glucose_values");
    let message = match &recommend_with(&last_hours(3.0), &with_prior).lqg {
        LqgSection::Unavailable { message, .. } => message.clone(),
        LqgSection::Available { .. } => unreachable!(),
    };
    assert!(message.contains("under 4 h") && message.contains("fewer than 3"), "{message}");
}
