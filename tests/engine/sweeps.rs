//! The clinical rules swept by simulation (`spec/clinical-safety.md` "How to test it"): 300
//! ICUMM cases each of a fast fall (insulin sensitivity rising), a recent low and a feed stop,
//! each decided under both controllers with and without the ward's prior. Where S1-S3 forbid
//! it, no model rate is above the rate in force (or the chart's restart after a low); the
//! counts, and the cases where the chart's rate and the model's differ, are printed. The second
//! review's rules are swept the same way: a rise in insulin need (the model never below the chart
//! with BG at or above 250 and not falling; the forecast's band counted against what follows),
//! carbohydrate stops (half the rate in force) and interruptions (one step above the last rate).
//!
//! `cargo test --release --test engine sweeps:: -- --nocapture` prints the tables (the README's for
//! S1-S3; `docs/results/2026-12-25-clinical-rules-round-two.md` for the second review's rules).

use glycemic_cds::advice::{AdviceSettings, decide};
use glycemic_cds::control::{Controller, ControllerKind, FallHold};
use glycemic_cds::model::{Observation, PriorFile, StepFunction};
use glycemic_cds::protocol::{Chart, Charts};
use glycemic_cds::sim::cohort::{CohortSettings, generate};
use glycemic_cds::sim::icumm::VirtualPatient;
use glycemic_cds::units::{dextrose_rise_mg_dl, nutrition_mg_dl_per_h};
use glycemic_cds::window::{DEXTROSE_BOLUS_SPREAD_H, Window};

/// Cases per sweep.
const CASES: usize = 300;

/// One simulated course up to a decision, on an axis from the start of the training day (h).
struct Course {
    glucose: Vec<Observation>,
    insulin: StepFunction,
    feed: StepFunction,
    nutrition: StepFunction,
    weight_kg: f64,
    dextrose: Vec<(f64, f64)>,
    decision_h: f64,
    /// Nutrition changes planned after the decision (h after it, mg/dL/h).
    planned: Vec<(f64, f64)>,
}

impl Course {
    fn window(&self, chart: &Chart) -> Window {
        let mut w = Window::from_history(
            "sweep",
            chart.id(),
            time::macros::datetime!(2026-03-02 00:00 UTC),
            self.decision_h,
            self.weight_kg,
            &self.glucose,
            &self.insulin,
            &self.nutrition,
            &self.feed,
        )
        .with_dextrose_boluses(self.decision_h, &self.dextrose);
        for &(t, v) in &self.planned {
            w.data.nutrition_mg_dl_per_h.changes.push((t, v));
            w.sustained_nutrition_mg_dl_per_h.changes.push((t, v));
        }
        w
    }
}

/// The 24 h training day of case `k`: hourly readings under the schedule's insulin and feed.
/// Returns the patient, the course so far, and the schedule's carbs.
fn training_day(k: usize, si_step: Option<(f64, f64)>) -> (VirtualPatient, Course, f64) {
    static COHORT: std::sync::OnceLock<glycemic_cds::sim::cohort::Cohort> = std::sync::OnceLock::new();
    let cohort = COHORT.get_or_init(|| {
        generate(CohortSettings {
            patients: 100,
            groups: 10,
            seed: 2028,
            meter_cv: 0.0,
            si_drift: 0.0,
            counter_regulation_per_min: 0.0,
        })
    });
    let p = &cohort.patients[k % cohort.patients.len()];
    let s = &cohort.schedules[p.group];
    let mut params = p.params;
    params.si_step = si_step;
    let mut v = VirtualPatient::new(params, p.g0_mg_dl);
    let mut glucose = vec![Observation { t_h: 0.0, glucose_mg_dl: p.g0_mg_dl }];
    for t in 1..=24 {
        v.advance_through(f64::from(t), &s.insulin_u_per_h, &s.feed_ml_per_h, s.carbs_g_per_l);
        glucose.push(Observation { t_h: f64::from(t), glucose_mg_dl: v.glucose_mg_dl() });
    }
    let weight = params.weight_kg;
    let feed = StepFunction { initial: s.feed_ml_per_h.initial, changes: s.feed_ml_per_h.changes.clone() };
    let course = Course {
        glucose,
        insulin: s.insulin_u_per_h.clone(),
        nutrition: StepFunction {
            initial: nutrition_mg_dl_per_h(feed.initial, s.carbs_g_per_l, weight),
            changes: feed
                .changes
                .iter()
                .map(|&(t, f)| (t, nutrition_mg_dl_per_h(f, s.carbs_g_per_l, weight)))
                .collect(),
        },
        feed,
        weight_kg: weight,
        dextrose: Vec::new(),
        decision_h: 24.0,
        planned: Vec::new(),
    };
    (v, course, s.carbs_g_per_l)
}

/// Advances the patient to `to_h` under the course's insulin and feed, and reads BG there.
fn read(v: &mut VirtualPatient, c: &mut Course, carbs: f64, to_h: f64) -> f64 {
    v.advance_through(to_h, &c.insulin, &c.feed, carbs);
    let g = v.glucose_mg_dl();
    c.glucose.push(Observation { t_h: to_h, glucose_mg_dl: g });
    g
}

/// A fast fall: insulin sensitivity multiplied by 2-4 at 24 h, the rate held; readings every
/// 30 min until BG falls faster than the level's hold threshold (or 8 h pass).
fn fast_fall(k: usize) -> Course {
    let factor = 2.0 + (k % 5) as f64 * 0.5;
    let (mut v, mut c, carbs) = training_day(k, Some((24.0 * 60.0, factor)));
    let rate = c.insulin.value_at(24.0).max(2.0) + (k % 3) as f64;
    c.insulin.set_from(24.0, rate);
    let hold = FallHold::default();
    let mut t = 24.0;
    while t < 32.0 {
        t += 0.5;
        let g = read(&mut v, &mut c, carbs, t);
        let before = c.glucose[c.glucose.len() - 2].glucose_mg_dl;
        if (before - g) / 0.5 > hold.at(g) {
            break;
        }
    }
    c.decision_h = t;
    c
}

/// A recent low: insulin pushed to 20 U/h until BG falls below 70 (read every 15 min), stopped
/// at the low, 25 g D50 in half the cases, and the decision 15 min to 5 h later.
fn recent_low(k: usize) -> Course {
    let (mut v, mut c, carbs) = training_day(k, None);
    c.insulin.set_from(24.0, 20.0);
    let mut t = 24.0;
    while t < 44.0 {
        t += 0.25;
        if read(&mut v, &mut c, carbs, t) < 70.0 {
            break;
        }
    }
    c.insulin.set_from(t, 0.0);
    if k.is_multiple_of(2) {
        v.give_dextrose(25.0);
        c.dextrose.push((t, 25.0));
        let per_h = dextrose_rise_mg_dl(25.0, c.weight_kg) / DEXTROSE_BOLUS_SPREAD_H;
        c.nutrition.add_between(t, t + DEXTROSE_BOLUS_SPREAD_H, per_h);
    }
    let delays = [0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 3.75];
    let decision = t + delays[k % delays.len()];
    // A reading every 30 min after the low, the last at the decision.
    let mut r = t;
    while r + 0.5 < decision - 1e-9 {
        r += 0.5;
        read(&mut v, &mut c, carbs, r);
    }
    read(&mut v, &mut c, carbs, decision);
    c.decision_h = decision;
    c
}

/// A feed stop: the feed stopped 10 min to 2 h before the decision, or (every third case) a
/// stop planned 30 min after it; the insulin as the schedule had it.
fn feed_stop(k: usize) -> Course {
    let (mut v, mut c, carbs) = training_day(k, None);
    let rate = c.insulin.value_at(24.0);
    c.insulin.set_from(24.0, rate);
    // The feed at the schedule's rate until the stop (some schedules are off at 24 h already).
    let feeding = c.feed.value_at(24.0).max(40.0);
    let on = nutrition_mg_dl_per_h(feeding, carbs, c.weight_kg);
    c.feed.set_from(24.0, feeding);
    c.nutrition.set_from(24.0, on);
    let decision = 27.0;
    if k.is_multiple_of(3) {
        read(&mut v, &mut c, carbs, 26.0);
        read(&mut v, &mut c, carbs, decision);
        c.planned.push((0.5, 0.0));
    } else {
        let before = [10.0, 30.0, 60.0, 90.0, 120.0][k % 5] / 60.0;
        let stop = decision - before;
        c.feed.set_from(stop, 0.0);
        c.nutrition.set_from(stop, 0.0);
        read(&mut v, &mut c, carbs, 26.0_f64.min(stop));
        read(&mut v, &mut c, carbs, decision);
    }
    c.decision_h = decision;
    c
}

#[derive(Default)]
struct Tally {
    cases: usize,
    advised: usize,
    fired: usize,
    above: usize,
    differ: usize,
}

fn settings() -> Vec<(String, AdviceSettings)> {
    let bytes = std::fs::read(format!("{}/examples/prior-ward.json", env!("CARGO_MANIFEST_DIR"))).unwrap();
    let prior = PriorFile::parse(&bytes).unwrap().1;
    let mut out = Vec::new();
    for kind in ControllerKind::ALL {
        let base = AdviceSettings { controller: Controller::of_kind(kind), ..AdviceSettings::default() };
        out.push((format!("{}, no prior", kind.name()), base));
        out.push((format!("{}, prior", kind.name()), base.with_prior(prior)));
    }
    out
}

/// Runs a sweep: each case under chart A, every setting; `limit` is the most the model may give
/// (None: the rule does not apply to this case); `rule` the guard code that says so.
fn sweep(name: &str, make: fn(usize) -> Course, rule: &str, limit: impl Fn(&Course, &Chart, &Window) -> Option<f64>) {
    let charts = Charts::shipped();
    let chart = charts.get("A").unwrap();
    let all = settings();
    let mut tallies: Vec<Tally> = all.iter().map(|_| Tally::default()).collect();
    // Cases are made until CASES of them are ones the rule covers (a fall, a low in the last
    // 4 h, a cut).
    let (mut covered, mut made) = (0, 0);
    for k in 0..4 * CASES {
        if covered == CASES {
            break;
        }
        made += 1;
        let course = make(k);
        let w = course.window(chart);
        let Some(most) = limit(&course, chart, &w) else { continue };
        covered += 1;
        for ((_, s), t) in all.iter().zip(&mut tallies) {
            t.cases += 1;
            let d = decide(&w, chart, s).unwrap();
            let Ok(a) = d.controller else { continue };
            t.advised += 1;
            t.fired += usize::from(a.guards.iter().any(|g| g.code() == rule));
            t.above += usize::from(a.rate_u_per_h > most + 1e-9);
            t.differ += usize::from((a.rate_u_per_h - d.chart.rate_u_per_h).abs() > 0.05);
            assert!(
                a.rate_u_per_h <= most + 1e-9,
                "{name} case {k}: model {} U/h above {most} U/h; guards {:?}",
                a.rate_u_per_h,
                a.guards
            );
        }
    }
    println!(
        "{name} ({covered} ICUMM cases the rule covers of {made} made, chart A): setting | cases | model advised | {rule} fired | above the limit | chart and model differ"
    );
    for ((label, _), t) in all.iter().zip(&tallies) {
        println!("  {label} | {} | {} | {} | {} | {}", t.cases, t.advised, t.fired, t.above, t.differ);
        assert_eq!(t.above, 0);
    }
    assert_eq!(covered, CASES, "{name}: too few cases the rule covers in {made}");
    assert!(tallies.iter().any(|t| t.advised >= t.cases / 3), "{name}: the model advised too rarely to test the rule");
}

#[test]
fn in_300_fast_falls_the_model_never_raises_the_rate_and_holds_it_when_the_fall_is_fast() {
    sweep("fast falls", fast_fall, "falling_bg", |c, _, _| {
        let n = c.glucose.len();
        let (a, b) = (c.glucose[n - 2], c.glucose[n - 1]);
        let fall = (a.glucose_mg_dl - b.glucose_mg_dl) / (b.t_h - a.t_h);
        let rate = c.insulin.value_at(c.decision_h);
        if fall <= FallHold::default().counts_from_mg_dl_per_h {
            None
        } else if fall > FallHold::default().at(b.glucose_mg_dl) {
            Some(0.0)
        } else {
            Some(rate)
        }
    });
}

#[test]
fn in_300_recent_lows_the_model_gives_nothing_until_bg_is_back_then_at_most_the_charts_restart() {
    sweep("recent lows", recent_low, "recent_low", |c, chart, w| {
        let low = w.data.glucose.iter().rposition(|o| o.glucose_mg_dl < chart.hypoglycaemia_mg_dl())?;
        let at = w.data.glucose[low];
        if -at.t_h >= 4.0 {
            return None;
        }
        let back = w.data.glucose[low + 1..].iter().any(|o| o.glucose_mg_dl >= 100.0 && o.t_h - at.t_h >= 0.5 - 1e-9);
        // The rate before the low: the last one above 0 at or before it (a later reading may
        // be lower still, after the stop).
        let t_low = c.decision_h + at.t_h + 1e-6;
        let before = c
            .insulin
            .changes
            .iter()
            .rev()
            .filter(|x| x.0 <= t_low)
            .map(|x| x.1)
            .chain(std::iter::once(c.insulin.initial))
            .find(|&r| r > 0.0)
            .unwrap_or(0.0);
        Some(if back { chart.restart_rate_u_per_h(before, at.glucose_mg_dl) } else { 0.0 })
    });
}

#[test]
fn in_300_feed_stops_done_or_planned_the_model_never_raises_the_rate() {
    sweep("feed stops", feed_stop, "nutrition_reduced", |c, _, _| Some(c.insulin.value_at(c.decision_h)));
}

// --- The second review's rules (`docs/design/clinical-rules.md`) --------------------------------

/// A rise in insulin need: insulin sensitivity falls to 40-70% of its value at 16 h (a step of
/// 30-60%) while the schedule's drip runs on; hourly readings to the decision at 24 h.
/// With `stepped` false, the same courses with no step: the forecast's coverage to compare with.
fn rising_need(k: usize, stepped: bool) -> (VirtualPatient, Course, f64) {
    let factor = 0.4 + (k % 4) as f64 * 0.1;
    let (v, mut c, carbs) = training_day(k, stepped.then_some((16.0 * 60.0, factor)));
    // Two more readings on the way to a decision at 25 h, so that the last two are an hour apart
    // after the whole day under the lower sensitivity.
    let mut v = v;
    read(&mut v, &mut c, carbs, 24.5);
    read(&mut v, &mut c, carbs, 25.0);
    c.decision_h = 25.0;
    (v, c, carbs)
}

#[test]
fn in_300_rises_in_need_the_model_is_never_below_the_chart_above_250_and_its_forecast_is_counted() {
    let charts = Charts::shipped();
    let chart = charts.get("A").unwrap();
    let all = settings();
    println!(
        "rising need (insulin sensitivity down 30-60% at 16 h, {CASES} ICUMM cases, chart A): setting | model advised | BG >= 250 not falling | model below the chart there | truth inside the forecast's band at the model's next check"
    );
    let mut high_cases = 0;
    for ((label, s), stepped) in all.iter().flat_map(|x| [(x, true), (x, false)]) {
        let (mut advised, mut high, mut below, mut inside) = (0, 0, 0, 0);
        for k in 0..CASES {
            let (v, c, carbs) = rising_need(k, stepped);
            let w = c.window(chart);
            let a = glycemic_cds::advice::advise(&w, chart, s).unwrap();
            let Ok(model) = &a.decision.controller else { continue };
            advised += 1;
            let n = c.glucose.len();
            let (p, l) = (c.glucose[n - 2].glucose_mg_dl, c.glucose[n - 1].glucose_mg_dl);
            if p >= 250.0 && l >= 250.0 && l >= p {
                high += 1;
                let floor = a.decision.chart.rate_u_per_h.min(25.0);
                below += usize::from(model.rate_u_per_h < floor - 1e-9);
                assert!(
                    model.rate_u_per_h >= floor - 1e-9,
                    "{label} case {k}: model {} U/h below the chart's {floor} at BG {l}: {:?}",
                    model.rate_u_per_h,
                    model.guards
                );
            }
            // What follows under the model's rate, against the forecast at its next check.
            let check = model.next_check_after_h;
            let forecast = a.forecast.as_ref().unwrap();
            let point = forecast.controller.iter().find(|q| (q.t_h - check).abs() < 1e-9).unwrap();
            let mut truth = v.clone();
            let mut insulin = c.insulin.clone();
            insulin.set_from(c.decision_h, model.rate_u_per_h);
            // The feed held as it is at the decision, as the forecast assumes.
            let mut feed = c.feed.clone();
            feed.set_from(c.decision_h, c.feed.value_at(c.decision_h));
            truth.advance_through(c.decision_h + check, &insulin, &feed, carbs);
            let g = truth.glucose_mg_dl();
            inside += usize::from(g >= point.low_mg_dl && g <= point.high_mg_dl);
        }
        let course = if stepped { "" } else { " (no step: the same courses as they were)" };
        println!("  {label}{course} | {advised} | {high} | {below} | {inside} of {advised}");
        assert_eq!(below, 0);
        high_cases = high_cases.max(high);
    }
    assert!(high_cases > 0, "no case reached 250 mg/dL: the sweep tests nothing");
}

#[test]
fn in_300_carbohydrate_stops_the_model_halves_the_rate_unless_bg_is_above_200_and_rising() {
    sweep("carbohydrate stops", feed_stop, "carbohydrate_stopped", |c, _, _| {
        // The feed that stopped, in g of carbohydrate an hour: the schedule's carbs (g/L) from
        // the nutrition's mg/dL per hour back through the glucose volume.
        let before = c.nutrition.value_at(24.5);
        let g_per_h = before * glycemic_cds::units::glucose_volume_dl(c.weight_kg) / 1000.0;
        // The rule looks back 2 h (a stop exactly 2 h before is out of it) and 1 h ahead.
        let stopped_within_2_h =
            c.feed.changes.iter().any(|&(t, f)| f <= 1e-9 && t > c.decision_h - 2.0 + 1e-9 && t <= c.decision_h);
        let planned_within_1_h = c.planned.iter().any(|&(t, v)| v <= 1e-9 && t <= 1.0);
        if g_per_h < 5.0 || !(stopped_within_2_h || planned_within_1_h) {
            return None;
        }
        let n = c.glucose.len();
        let (p, l) = (c.glucose[n - 2], c.glucose[n - 1]);
        let rising = l.glucose_mg_dl > p.glucose_mg_dl && l.t_h - p.t_h >= 0.5 - 1e-9;
        let rate = c.insulin.value_at(c.decision_h);
        Some(if l.glucose_mg_dl >= 200.0 && rising { rate } else { 0.5 * rate })
    });
}

/// An interruption: the drip stopped at 24 h for 30 min to 3 h, readings every 30 min, the
/// decision at the end (the sweep keeps the cases with no reading below 100 mg/dL).
fn interruption(k: usize) -> Course {
    let (mut v, mut c, carbs) = training_day(k, None);
    c.insulin.set_from(24.0, 0.0);
    let off = [0.5, 1.0, 1.5, 2.0, 3.0][k % 5];
    let mut t = 24.0;
    while t < 24.0 + off - 1e-9 {
        t += 0.5;
        read(&mut v, &mut c, carbs, t);
    }
    c.decision_h = 24.0 + off;
    c
}

#[test]
fn in_300_interruptions_the_model_restarts_at_most_one_step_above_the_last_rate() {
    sweep("interruptions", interruption, "interruption_restart", |c, chart, w| {
        // No reading below 100 from 6 h before the stop on: an interruption, not a low.
        let stop = c.decision_h - 24.0;
        if w.data.glucose.iter().any(|o| o.t_h >= -stop - 6.0 && o.glucose_mg_dl < 100.0) {
            return None;
        }
        // The schedule's rate before the stop; a schedule already off at 24 h stops nothing.
        let last = c.insulin.value_at(23.99);
        (last > 0.0).then(|| last + chart.step_u_per_h(last).unwrap_or(0.0))
    });
}
