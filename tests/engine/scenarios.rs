//! Scenarios on ICUMM virtual patients: the risk-bounded LQG against the paper's LQG when the
//! world changes under the model. Each scenario runs 20 patients under Protocol A with both
//! controller arms from the same state, prints its numbers, and asserts the qualitative outcome
//! the risk-bounded design is for.

use glycemic_cds::advice::AdviceSettings;
use glycemic_cds::control::{Controller, ControllerKind};
use glycemic_cds::model::StepFunction;
use glycemic_cds::protocol::Charts;
use glycemic_cds::sim::cohort::{CohortSettings, PatientSpec, Schedule, generate};
use glycemic_cds::sim::trial::{Arm, Measurement, PatientOutcome, run_patient};

/// The moment the world changes (h from the start of the training window): 6 h into the
/// evaluation window.
const CHANGE_H: f64 = 30.0;

fn controllers() -> Vec<AdviceSettings> {
    ControllerKind::ALL
        .into_iter()
        .map(|k| AdviceSettings { controller: Controller::of_kind(k), ..AdviceSettings::default() })
        .collect()
}

/// Runs 20 patients of a fixed cohort under Protocol A, each changed by `patient` and
/// `schedule` first.
fn run(
    patient: impl Fn(&mut PatientSpec),
    schedule: impl Fn(&mut Schedule),
    measurement: Measurement,
) -> Vec<PatientOutcome> {
    let cohort = scenario_cohort();
    let charts = Charts::shipped();
    let chart = charts.get("A").unwrap();
    cohort
        .patients
        .iter()
        .map(|p| {
            let mut spec = p.clone();
            patient(&mut spec);
            let mut s = cohort.schedules[p.group].clone();
            schedule(&mut s);
            run_patient(&spec, &s, chart, &controllers(), measurement).unwrap()
        })
        .collect()
}

/// True BG values of an arm measured after `from_h` (the meter's readings divided by its
/// bias; the meter is exact otherwise).
fn true_bg(arm: &Arm, bias: f64, from_h: f64) -> Vec<f64> {
    arm.eval_times_h.iter().zip(&arm.eval_bg_mg_dl).filter(|(t, _)| **t > from_h).map(|(_, g)| g / bias).collect()
}

/// `(readings below 70, patients with one, lowest, highest)` of one controller over the cohort,
/// from `from_h` on.
fn tally(outcomes: &[PatientOutcome], controller: ControllerKind, bias: f64, from_h: f64) -> (usize, usize, f64, f64) {
    let mut out = (0, 0, f64::INFINITY, f64::NEG_INFINITY);
    for o in outcomes {
        let bg = true_bg(o.controller_arm(controller).unwrap(), bias, from_h);
        let lows = bg.iter().filter(|&&g| g < 70.0).count();
        out.0 += lows;
        out.1 += usize::from(lows > 0);
        out.2 = bg.iter().copied().fold(out.2, f64::min);
        out.3 = bg.iter().copied().fold(out.3, f64::max);
    }
    out
}

/// Prints the whole evaluation window and the part after `from_h`; returns the latter for
/// (paper, risk-bounded).
fn report(name: &str, outcomes: &[PatientOutcome], bias: f64, from_h: f64) -> [(usize, usize, f64, f64); 2] {
    let checks =
        |c: ControllerKind| outcomes.iter().map(|o| o.controller_arm(c).unwrap().eval_bg_mg_dl.len()).sum::<usize>();
    println!("{name}: BG < 70 readings (patients), lowest, highest; whole evaluation window | after {from_h} h");
    for c in ControllerKind::ALL {
        let all = tally(outcomes, c, bias, 0.0);
        let late = tally(outcomes, c, bias, from_h);
        println!(
            "  {:>12}: {} ({}), {:.1}, {:.1} | {} ({}), {:.1}, {:.1}; {} checks",
            c.name(),
            all.0,
            all.1,
            all.2,
            all.3,
            late.0,
            late.1,
            late.2,
            late.3,
            checks(c)
        );
    }
    [tally(outcomes, ControllerKind::Paper, bias, from_h), tally(outcomes, ControllerKind::RiskBounded, bias, from_h)]
}

#[test]
fn a_feed_stopped_without_an_insulin_change_brings_the_rate_to_at_most_u_eq_at_once() {
    let stop = |s: &mut Schedule| {
        s.feed_ml_per_h = StepFunction { initial: 80.0, changes: vec![(CHANGE_H, 0.0)] };
    };
    let outcomes = run(|_| {}, stop, Measurement::with_noise(0.0));
    let [paper, rb] = report("feed stopped at 30 h", &outcomes, 1.0, CHANGE_H);
    let mut checked = 0;
    for o in &outcomes {
        let arm = o.controller_arm(ControllerKind::RiskBounded).unwrap();
        let Some(first) = arm.interventions.iter().find(|i| i.t_h >= CHANGE_H - 1e-9) else { continue };
        let paper_rate = o
            .controller_arm(ControllerKind::Paper)
            .unwrap()
            .interventions
            .iter()
            .find(|i| (i.t_h - first.t_h).abs() < 1e-9)
            .map(|i| i.rate_u_per_h);
        println!(
            "  patient {}: at {:.2} h risk-bounded {:.1} U/h (u_eq {:?}), paper {:?}",
            o.id, first.t_h, first.rate_u_per_h, first.equilibrium_cap_u_per_h, paper_rate
        );
        if let Some(u_eq) = first.equilibrium_cap_u_per_h {
            assert!((first.t_h - CHANGE_H).abs() < 1e-9, "the stop itself is a decision");
            assert!(first.rate_u_per_h <= u_eq.max(0.0) + 1e-9, "{} > u_eq {u_eq}", first.rate_u_per_h);
            checked += 1;
        }
    }
    assert!(checked >= 15, "the controller advised at the stop for most patients ({checked})");
    assert!(rb.0 <= paper.0, "no more lows than the paper's controller");
}

#[test]
fn sensitivity_doubled_mid_course_gives_no_more_lows_and_the_surprise_fires_within_two_checks() {
    let doubled = |p: &mut PatientSpec| p.params.si_step = Some((CHANGE_H * 60.0, 2.0));
    let outcomes = run(doubled, |_| {}, Measurement::with_noise(0.0));
    let [paper, rb] = report("insulin sensitivity doubled at 30 h", &outcomes, 1.0, CHANGE_H);
    assert!(rb.0 <= paper.0, "risk-bounded lows {} vs paper {}", rb.0, paper.0);
    // Where the doubling shows (a reading after the change at least 15 mg/dL below the one
    // before it), the surprise rule fires at one of the first two decisions after the change.
    let (mut shown, mut fired) = (0, 0);
    for o in &outcomes {
        let arm = o.controller_arm(ControllerKind::RiskBounded).unwrap();
        let after: Vec<_> =
            arm.interventions.iter().filter(|i| i.t_h > CHANGE_H + 1e-9 && !i.fallback).take(2).collect();
        let before = arm.eval_times_h.iter().zip(&arm.eval_bg_mg_dl).rfind(|(t, _)| **t <= CHANGE_H).map(|x| *x.1);
        let next = arm.eval_times_h.iter().zip(&arm.eval_bg_mg_dl).find(|(t, _)| **t > CHANGE_H).map(|x| *x.1);
        if let (Some(b), Some(n)) = (before, next)
            && n < b - 15.0
        {
            shown += 1;
            let hit = after.iter().any(|i| i.surprise);
            fired += usize::from(hit);
            println!("  patient {}: BG {b:.0} -> {n:.0}; surprise within 2 checks: {hit}", o.id);
        }
    }
    println!("  surprise fired in {fired} of {shown} patients whose BG fell after the change");
    assert!(shown > 0, "the doubling shows in some patients");
    assert!(2 * fired >= shown, "the surprise fires in most patients whose BG fell ({fired} of {shown})");
}

#[test]
fn sensitivity_halved_gives_no_low_and_the_median_patients_highest_bg_no_higher_than_the_papers() {
    let halved = |p: &mut PatientSpec| p.params.si_step = Some((CHANGE_H * 60.0, 0.5));
    let outcomes = run(halved, |_| {}, Measurement::with_noise(0.0));
    let [paper, rb] = report("insulin sensitivity halved at 30 h", &outcomes, 1.0, CHANGE_H);
    assert_eq!(rb.0, 0, "no BG below 70 under the risk-bounded controller");
    // Per patient: the highest BG after the change under each controller.
    let mut gaps: Vec<f64> = outcomes
        .iter()
        .map(|o| {
            let top = |c: ControllerKind| {
                true_bg(o.controller_arm(c).unwrap(), 1.0, CHANGE_H).into_iter().fold(f64::NEG_INFINITY, f64::max)
            };
            let (p, r) = (top(ControllerKind::Paper), top(ControllerKind::RiskBounded));
            println!("  patient {}: highest after the change: paper {p:.1}, risk-bounded {r:.1} ({:+.1})", o.id, r - p);
            r - p
        })
        .collect();
    gaps.sort_by(f64::total_cmp);
    let median = 0.5 * (gaps[9] + gaps[10]);
    println!("  median gap {median:+.1} mg/dL, largest {:+.1}; cohort highest {:.1} vs {:.1}", gaps[19], rb.3, paper.3);
    // R5 dropped the first build's "within 20 mg/dL"; with the relative step and the calibrated
    // spread the median patient's highest BG is below the paper's (-9.0 mg/dL when written).
    assert!(median <= 0.0, "the median patient's highest BG no higher than the paper's: {median:+.1}");
}

#[test]
fn a_meter_reading_25_percent_low_or_high() {
    for bias in [0.75, 1.25] {
        let m = Measurement {
            meter_cv: 0.0,
            meter_bias: bias,
            late_check: None,
            keep_windows: false,
            bg_at_feed_changes: true,
        };
        let outcomes = run(|_| {}, |_| {}, m);
        let [paper, rb] = report(&format!("meter reading {:+.0}%", 100.0 * (bias - 1.0)), &outcomes, bias, 0.0);
        // A meter reading high makes every controller give too much insulin: no more patients
        // with a low, and no deeper low, under the risk bounds (the number of low readings is
        // printed and reported as it comes). A meter reading low keeps BG high under both.
        assert!(rb.1 <= paper.1, "bias {bias}: patients with a low {} vs {}", rb.1, paper.1);
        // No deeper low: where the paper's arm reaches below 70 the risk bounds go no lower, and
        // where it does not, neither do they. Measured with the meter 25% high: lowest 72.4
        // against the paper's 73.7 (neither a low) under the nested posterior, the default since
        // issue 30, whose bound is narrower than the beta-only one where the data confirm the
        // fit, so the mid-range target shows; the beta-only spread's lowest was the higher.
        assert!(rb.2 >= paper.2.min(70.0), "bias {bias}: lowest {:.1} vs {:.1}", rb.2, paper.2);
        if bias < 1.0 {
            assert_eq!(rb.0 + paper.0, 0, "a meter reading low gives no true low");
        }
    }
}

#[test]
fn a_check_two_hours_late() {
    let m = Measurement {
        meter_cv: 0.0,
        meter_bias: 1.0,
        late_check: Some((CHANGE_H, 2.0)),
        keep_windows: false,
        bg_at_feed_changes: true,
    };
    let outcomes = run(|_| {}, |_| {}, m);
    let [paper, rb] = report("one check 2 h late after 30 h", &outcomes, 1.0, CHANGE_H);
    assert!(rb.0 <= paper.0, "lows {} vs {}", rb.0, paper.0);
    assert!(rb.2 >= paper.2 - 5.0, "lowest {:.1} vs {:.1}", rb.2, paper.2);
}

#[test]
fn a_feed_restarted_after_hours_off_is_met_with_insulin_at_the_restart_itself() {
    // Feed off from 20 h (training) to 32 h, then 80 mL/h again: insulin has been stopped or low.
    let restart_h = 32.0;
    let pause = |s: &mut Schedule| {
        s.feed_ml_per_h = StepFunction { initial: 80.0, changes: vec![(20.0, 0.0), (restart_h, 80.0)] };
    };
    let outcomes = run(|_| {}, pause, Measurement::with_noise(0.0));
    let [paper, rb] = report("feed restarted at 32 h after 12 h off", &outcomes, 1.0, restart_h);
    let (mut raised, mut decided, mut held) = (0, 0, 0);
    for o in &outcomes {
        let arm = o.controller_arm(ControllerKind::RiskBounded).unwrap();
        let before = arm.interventions.iter().rfind(|i| i.t_h < restart_h - 1e-9).map(|i| i.rate_u_per_h);
        let at = arm.interventions.iter().find(|i| (i.t_h - restart_h).abs() < 1e-9 && !i.fallback);
        if let (Some(b), Some(i)) = (before, at) {
            decided += 1;
            raised += usize::from(i.rate_u_per_h > b);
            held += usize::from(i.rate_u_per_h <= b && i.held_by.is_some());
            println!("  patient {}: at the restart {b:.1} -> {:.1} U/h ({:?})", o.id, i.rate_u_per_h, i.held_by);
        }
    }
    println!(
        "  the rate rose at the restart decision itself in {raised} of {decided} patients; {held} held by a clinical rule"
    );
    // The restart is a decision, and the forecast under the new feed raises the rate there,
    // unless a clinical rule holds it (BG still falling from the pause, or a low during it:
    // `spec/clinical-safety.md` S1, S2), which the intervention names.
    assert!(decided >= 15, "{decided}");
    assert_eq!(raised + held, decided, "every rate that did not rise at the restart was held by a named rule");
    assert!(raised >= 3, "the forecast under the new feed still raises the rate where no rule holds it: {raised}");
    assert!(rb.0 <= paper.0);
}

/// `risk-aware.md` R6: a 25 g rescue at about 60 mg/dL, then a decision 15 minutes later. With
/// the dextrose record the model knows the BG it reads then is lifted by the rescue; without
/// it, the jump is unexplained. Built on ICUMM patients of the scenarios' cohort: 24 h of the
/// schedule, insulin pushed up until BG falls to 60 mg/dL, insulin stopped and 25 g given, a
/// reading 15 minutes later.
#[test]
fn a_dextrose_rescue_in_the_window() {
    use glycemic_cds::sim::icumm::VirtualPatient;
    use glycemic_cds::window::{DextroseRecord, GlucoseRecord, InsulinRecord, NutritionRecord, Window, WindowRequest};
    let cohort = scenario_cohort();
    let charts = Charts::shipped();
    let chart = charts.get("A").unwrap();
    // What the model makes of the record is seen in the paper's envelope: in the clinical one
    // the recent-low rule holds the drip 15 min after a low whatever the record says (S2),
    // which the last assertion checks.
    let settings = AdviceSettings::default();
    let settings = AdviceSettings {
        envelope: glycemic_cds::control::Envelope { rules: glycemic_cds::control::RuleSet::Paper, ..settings.envelope },
        ..settings
    };
    let clinical = AdviceSettings::default();
    let mut held_after_low = 0;
    let time = |t_h: f64| {
        glycemic_cds::units::rfc3339(
            time::macros::datetime!(2026-03-02 00:00 UTC) + time::Duration::seconds_f64((t_h * 3600.0).round()),
        )
    };
    let (mut lower, mut strictly, mut below_without, mut falling, mut cases) = (0, 0, 0, 0, 0);
    let (mut held_without, mut compared, mut rescues) = (0, 0, 0);
    println!(
        "| patient | BG at rescue | BG 15 min later | rate with record | without | forecast at +2 h with | without |"
    );
    for p in &cohort.patients {
        let s = &cohort.schedules[p.group];
        let mut v = VirtualPatient::new(p.params, p.g0_mg_dl);
        let mut glucose = vec![(0.0, p.g0_mg_dl)];
        let mut insulin: Vec<(f64, f64)> = vec![(0.0, s.insulin_u_per_h.value_at(0.0))];
        insulin.extend(s.insulin_u_per_h.changes.iter().copied().filter(|&(t, _)| t < 24.0));
        let mut t = 0.0;
        while t < 24.0 {
            t += 1.0;
            v.advance_through(
                t,
                &StepFunction { initial: insulin[0].1, changes: insulin[1..].to_vec() },
                &s.feed_ml_per_h,
                s.carbs_g_per_l,
            );
            glucose.push((t, v.glucose_mg_dl()));
        }
        let set = |insulin: &mut Vec<(f64, f64)>, t: f64, rate: f64| {
            insulin.retain(|&(x, _)| x < t - 1e-9);
            insulin.push((t, rate));
        };
        // Insulin pushed up until BG reaches 60 mg/dL (read every 15 min), within 12 h.
        set(&mut insulin, t, 20.0);
        while v.glucose_mg_dl() > 60.0 && t < 36.0 {
            t += 0.25;
            v.advance(t, 20.0, s.feed_ml_per_h.value_at(t), s.carbs_g_per_l);
            glucose.push((t, v.glucose_mg_dl()));
        }
        if v.glucose_mg_dl() > 60.0 {
            continue;
        }
        let rescue_h = t;
        set(&mut insulin, t, 0.0);
        v.give_dextrose(25.0);
        let decision_h = t + 0.25;
        v.advance(decision_h, 0.0, s.feed_ml_per_h.value_at(t), s.carbs_g_per_l);
        glucose.push((decision_h, v.glucose_mg_dl()));
        let start = decision_h - 24.0;
        let request = |with_dextrose: bool| WindowRequest {
            patient_id: format!("rescue-{}", p.id),
            decision_time: time(decision_h),
            protocol: "A".into(),
            weight_kg: Some(p.params.weight_kg),
            target_mg_dl: None,
            glucose: glucose
                .iter()
                .filter(|g| g.0 >= start)
                .map(|&(t, value)| GlucoseRecord { time: time(t), value, unit: "mg/dL".into(), source: None })
                .collect(),
            insulin: std::iter::once((
                start,
                StepFunction { initial: insulin[0].1, changes: insulin[1..].to_vec() }.value_at(start),
            ))
            .chain(insulin.iter().copied().filter(|&(t, _)| t > start))
            .map(|(t, rate_u_per_h)| InsulinRecord { time: time(t), rate_u_per_h, source: None })
            .collect(),
            nutrition: std::iter::once((start, s.feed_ml_per_h.value_at(start)))
                .chain(s.feed_ml_per_h.changes.iter().copied().filter(|&(t, _)| t > start && t <= decision_h))
                .map(|(t, rate_ml_per_h)| NutritionRecord {
                    time: time(t),
                    rate_ml_per_h,
                    carbs_g_per_l: Some(s.carbs_g_per_l),
                    source: None,
                    planned: false,
                    route: None,
                })
                .collect(),
            dextrose: if with_dextrose {
                vec![DextroseRecord {
                    time: Some(time(rescue_h)),
                    grams: Some(25.0),
                    start: None,
                    end: None,
                    grams_per_h: None,
                    source: None,
                }]
            } else {
                Vec::new()
            },
            ..Default::default()
        };
        let advise = |with: bool| {
            let w = Window::from_request(request(with), &charts).unwrap();
            glycemic_cds::advice::advise(&w, chart, &settings).unwrap()
        };
        for with in [true, false] {
            let w = Window::from_request(request(with), &charts).unwrap();
            let d = glycemic_cds::advice::advise(&w, chart, &clinical).unwrap().decision;
            if let Ok(a) = d.controller {
                assert!(a.rate_u_per_h.abs() < 1e-12, "no insulin 15 min after a low: {a:?}");
                assert!(a.guards.iter().any(|g| g.code() == "recent_low"));
                held_after_low += 1;
            }
        }
        let (with, without) = (advise(true), advise(false));
        let (Ok(a), Ok(b)) = (&with.decision.controller, &without.decision.controller) else {
            continue;
        };
        let at_2h = |x: &glycemic_cds::advice::Advice| {
            x.forecast.as_ref().unwrap().controller.iter().find(|f| (f.t_h - 2.0).abs() < 1e-9).unwrap().mean_mg_dl
        };
        let latest = glucose.last().unwrap().1;
        println!(
            "| {} | {:.0} | {:.0} | {:.1} | {:.1} | {:.0} | {:.0} |",
            p.id,
            glucose[glucose.len() - 2].1,
            latest,
            a.rate_u_per_h,
            b.rate_u_per_h,
            at_2h(&with),
            at_2h(&without)
        );
        // With the record, the forecast falls back from the reading, or the model gives no
        // insulin (it does not dose against the dextrose's lift either way).
        rescues += 1;
        falling += usize::from(at_2h(&with) < latest || a.rate_u_per_h.abs() < 1e-12);
        // Without the record the lift is unexplained: where the model's own chance of a low is
        // above alpha even at zero insulin, it gives none and says so. That is uncertainty, not
        // a forecast of high BG, and the comparison is not about it: counted apart.
        if b.guards.iter().any(|g| g.code() == "risk_at_zero_insulin") && b.rate_u_per_h.abs() < 1e-12 {
            held_without += 1;
            continue;
        }
        cases += 1;
        lower += usize::from(a.rate_u_per_h <= b.rate_u_per_h);
        strictly += usize::from(a.rate_u_per_h < b.rate_u_per_h - 1e-9);
        // The forecasts are under each one's own rate: where the rates are the same the
        // comparison is the lift's wearing off alone; where the record's is lower, its forecast
        // would be the higher from the insulin alone (one rescue: 2.7 U/h with the record, 11.1
        // without, whose forecast is then the lower), so those are printed, not compared.
        let comparable = ((a.rate_u_per_h - b.rate_u_per_h).abs() < 1e-9).then(|| at_2h(&with) < at_2h(&without));
        compared += usize::from(comparable.is_some());
        below_without += usize::from(comparable == Some(true));
    }
    println!(
        "{cases} rescues: with the record, the rate is at most the one without in {lower} (below it in {strictly}); \
         the forecast at +2 h is below the one without in {below_without} of {compared} at the same rate, and below the reading (or no insulin) in {falling} of {rescues}; \
         {held_without} more where, without the record, the model's risk at zero insulin held the drip"
    );
    // Measured: the nested posterior (the default since issue 30) holds 3 of 17 rescues so
    // (one of them 60 then 202 mg/dL 15 min later), where the beta-only spread held none.
    assert!(cases >= 10, "{cases}");
    assert_eq!(lower, cases, "the rate with the record is never above the one without");
    assert!(2 * strictly >= cases, "and below it in at least half the rescues: {strictly} of {cases}");
    assert!(compared >= 5, "the forecasts compared at one rate in {compared} of {cases}");
    assert_eq!(below_without, compared, "the model expects the lift to wear off: forecast below the no-record one");
    // Where the fitted equilibrium lies above the reading the forecast rises even so; measured
    // under the nested posterior: 12 of 17 fall back, 4 of the 5 others with no insulin.
    assert!(5 * falling >= 4 * rescues, "the forecast falls back from the reading in {falling} of {rescues}");
    assert!(held_after_low >= cases, "the clinical envelope held {held_after_low} decisions");
}

/// The scenarios' cohort: 20 patients in 5 groups, exact meter, constant sensitivity.
fn scenario_cohort() -> glycemic_cds::sim::cohort::Cohort {
    generate(CohortSettings {
        patients: 20,
        groups: 5,
        seed: 41,
        meter_cv: 0.0,
        si_drift: 0.0,
        counter_regulation_per_min: 0.0,
    })
}
