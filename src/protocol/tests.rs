//! Tests of the shipped charts, cell by cell, and of the chart loader's refusals.

use approx::assert_abs_diff_eq;
use proptest::prelude::*;

use super::*;
use crate::model::Observation;

fn chart(id: &str) -> Chart {
    Charts::shipped().get(id).unwrap().clone()
}

/// Running at `rate`, current BG `bg` now, previous BG `prev` one hour before.
fn running(rate: f64, bg: f64, prev: Option<f64>) -> ChartInput {
    ChartInput {
        current: Observation { t_h: 0.0, glucose_mg_dl: bg },
        previous: prev.map(|p| Observation { t_h: -1.0, glucose_mg_dl: p }),
        rate_u_per_h: rate,
        state: InfusionState::Running,
        last_nonzero_rate_u_per_h: Some(rate),
        lowest_bg_since_stop_mg_dl: None,
        bolus_in_last_hour: false,
    }
}

fn not_on_insulin(bg: f64) -> ChartInput {
    ChartInput {
        rate_u_per_h: 0.0,
        state: InfusionState::NotOnInsulin,
        last_nonzero_rate_u_per_h: None,
        ..running(0.0, bg, None)
    }
}

fn in_hold(bg: f64, last_rate: f64, lowest: f64) -> ChartInput {
    ChartInput {
        rate_u_per_h: 0.0,
        state: InfusionState::InHold,
        last_nonzero_rate_u_per_h: Some(last_rate),
        lowest_bg_since_stop_mg_dl: Some(lowest),
        ..running(0.0, bg, None)
    }
}

fn rate(c: &Chart, input: ChartInput) -> f64 {
    c.advise(&input).unwrap().rate_u_per_h
}

fn timed_then(c: &Chart, input: ChartInput) -> f64 {
    let a = c.advise(&input).unwrap();
    assert_abs_diff_eq!(a.rate_u_per_h, 0.0);
    match a.hold {
        Some(Hold::Timed { minutes, then_rate_u_per_h }) => {
            assert_abs_diff_eq!(minutes, 30.0);
            assert_abs_diff_eq!(a.next_check_after_h, 1.0);
            then_rate_u_per_h
        }
        other => panic!("expected a timed hold, got {other:?} ({})", a.rule),
    }
}

// ---------------------------------------------------------------- Protocol A

#[test]
fn protocol_a_bg_100_to_119_column_by_column() {
    let a = chart("A");
    // Current rate 4 U/h: one step is 1 U/h.
    assert_abs_diff_eq!(rate(&a, running(4.0, 110.0, Some(105.0))), 4.0); // rising: no change
    assert_abs_diff_eq!(rate(&a, running(4.0, 110.0, Some(110.0))), 3.0); // c = 0: -1 step
    assert_abs_diff_eq!(rate(&a, running(4.0, 110.0, Some(130.0))), 3.0); // c = -20: -1 step
    assert_abs_diff_eq!(timed_then(&a, running(4.0, 110.0, Some(131.0))), 2.0); // c < -20: hold, -2 steps
    assert_abs_diff_eq!(rate(&a, running(4.0, 100.0, Some(95.0))), 4.0); // 100 is in this band
    assert_abs_diff_eq!(rate(&a, running(4.0, 119.9, Some(119.9))), 3.0);
}

#[test]
fn protocol_a_target_band_column_by_column() {
    let a = chart("A");
    assert_abs_diff_eq!(rate(&a, running(4.0, 135.0, Some(90.0))), 5.0); // c = +45: +1
    assert_abs_diff_eq!(rate(&a, running(4.0, 135.0, Some(95.0))), 4.0); // c = +40: no change
    assert_abs_diff_eq!(rate(&a, running(4.0, 135.0, Some(155.0))), 4.0); // c = -20: no change
    assert_abs_diff_eq!(rate(&a, running(4.0, 135.0, Some(156.0))), 3.0); // c = -21: -1
    assert_abs_diff_eq!(rate(&a, running(4.0, 135.0, Some(175.0))), 3.0); // c = -40: -1
    assert_abs_diff_eq!(timed_then(&a, running(4.0, 135.0, Some(176.0))), 2.0); // c = -41
    assert_abs_diff_eq!(rate(&a, running(4.0, 120.0, Some(120.0))), 4.0); // 120 and 150 are target
    assert_abs_diff_eq!(rate(&a, running(4.0, 150.0, Some(150.0))), 4.0);
}

#[test]
fn protocol_a_bg_151_to_199_column_by_column() {
    let a = chart("A");
    assert_abs_diff_eq!(rate(&a, running(4.0, 175.0, Some(114.0))), 6.0); // c = +61: +2
    assert_abs_diff_eq!(rate(&a, running(4.0, 175.0, Some(115.0))), 5.0); // c = +60: +1
    assert_abs_diff_eq!(rate(&a, running(4.0, 175.0, Some(175.0))), 5.0); // c = 0: +1
    assert_abs_diff_eq!(rate(&a, running(4.0, 175.0, Some(176.0))), 4.0); // c = -1: no change
    assert_abs_diff_eq!(rate(&a, running(4.0, 175.0, Some(215.0))), 4.0); // c = -40: no change
    assert_abs_diff_eq!(rate(&a, running(4.0, 175.0, Some(216.0))), 3.0); // c = -41: -1
    assert_abs_diff_eq!(rate(&a, running(4.0, 175.0, Some(235.0))), 3.0); // c = -60: -1
    assert_abs_diff_eq!(timed_then(&a, running(4.0, 175.0, Some(236.0))), 2.0); // c = -61
    assert_abs_diff_eq!(rate(&a, running(4.0, 150.5, Some(150.5))), 5.0); // just above 150
    assert_abs_diff_eq!(rate(&a, running(4.0, 199.9, Some(199.9))), 5.0);
}

#[test]
fn protocol_a_bg_200_and_above_column_by_column() {
    let a = chart("A");
    assert_abs_diff_eq!(rate(&a, running(4.0, 250.0, Some(249.0))), 6.0); // rising: +2
    assert_abs_diff_eq!(rate(&a, running(4.0, 250.0, Some(250.0))), 5.0); // c = 0: +1
    assert_abs_diff_eq!(rate(&a, running(4.0, 250.0, Some(270.0))), 5.0); // c = -20: +1
    assert_abs_diff_eq!(rate(&a, running(4.0, 250.0, Some(271.0))), 4.0); // c = -21: no change
    assert_abs_diff_eq!(rate(&a, running(4.0, 250.0, Some(310.0))), 4.0); // c = -60: no change
    assert_abs_diff_eq!(rate(&a, running(4.0, 250.0, Some(311.0))), 3.0); // c = -61: -1
    assert_abs_diff_eq!(rate(&a, running(4.0, 250.0, Some(330.0))), 3.0); // c = -80: -1
    assert_abs_diff_eq!(timed_then(&a, running(4.0, 250.0, Some(331.0))), 2.0); // c = -81
    assert_abs_diff_eq!(rate(&a, running(4.0, 200.0, Some(200.0))), 5.0); // 200 is in this band
}

#[test]
fn protocol_a_step_sizes_follow_the_current_rate() {
    let a = chart("A");
    // BG 175 steady: one step up from each rate.
    for (r, expected) in
        [(2.5, 3.0), (3.0, 4.0), (6.0, 7.0), (6.5, 8.0), (10.0, 12.0), (15.0, 18.0), (20.0, 24.0), (25.0, 30.0)]
    {
        let advice = a.advise(&running(r, 175.0, Some(175.0))).unwrap();
        assert_abs_diff_eq!(advice.rate_u_per_h, expected);
        assert_eq!(advice.call_physician, r >= 25.0, "rate {r}");
    }
}

#[test]
fn protocol_a_stops_below_100_and_gives_dextrose_for_lows() {
    let a = chart("A");
    for (bg, dextrose) in
        [(99.9, None), (80.0, None), (75.0, None), (74.9, Some(12.5)), (50.0, Some(12.5)), (49.9, Some(25.0))]
    {
        let advice = a.advise(&running(4.0, bg, Some(120.0))).unwrap();
        assert_abs_diff_eq!(advice.rate_u_per_h, 0.0);
        assert_eq!(advice.hold, Some(Hold::Stopped));
        assert_eq!(advice.dextrose_g, dextrose, "BG {bg}");
    }
}

#[test]
fn protocol_a_starts_at_180_with_a_bolus_rounded_to_half_units() {
    let a = chart("A");
    let advice = a.advise(&not_on_insulin(180.0)).unwrap();
    assert_abs_diff_eq!(advice.rate_u_per_h, 2.0); // 1.8 -> 2.0
    assert_eq!(advice.bolus_u, Some(2.0));
    assert_abs_diff_eq!(rate(&a, not_on_insulin(225.0)), 2.5); // 2.25: halves go up
    assert_abs_diff_eq!(rate(&a, not_on_insulin(320.0)), 3.0); // 3.2 -> 3.0
    let advice = a.advise(&not_on_insulin(179.0)).unwrap();
    assert_abs_diff_eq!(advice.rate_u_per_h, 0.0);
    assert_eq!(advice.bolus_u, None);
    assert!(advice.rule.contains("no insulin"));
}

#[test]
fn protocol_a_holds_until_140_then_restarts_at_75_or_50_percent() {
    let a = chart("A");
    let advice = a.advise(&in_hold(130.0, 4.0, 95.0)).unwrap();
    assert_abs_diff_eq!(advice.rate_u_per_h, 0.0);
    assert_eq!(advice.hold, None);
    assert_abs_diff_eq!(timed_then(&a, in_hold(140.0, 4.0, 80.0)), 3.0); // 75% of 4
    assert_abs_diff_eq!(timed_then(&a, in_hold(150.0, 4.0, 75.0)), 3.0); // 75 is not "below 75"
    assert_abs_diff_eq!(timed_then(&a, in_hold(150.0, 4.0, 74.0)), 2.0); // 50% of 4
    assert_abs_diff_eq!(timed_then(&a, in_hold(150.0, 3.0, 60.0)), 1.5);
}

#[test]
fn protocol_a_next_check_rules() {
    let a = chart("A");
    let next = |input: ChartInput| a.advise(&input).unwrap().next_check_after_h;
    assert_abs_diff_eq!(next(in_hold(85.0, 4.0, 85.0)), 0.25); // below 90: 15 min
    assert_abs_diff_eq!(next(in_hold(89.9, 4.0, 85.0)), 0.25);
    assert_abs_diff_eq!(next(in_hold(90.0, 4.0, 85.0)), 1.0); // from 90: hourly
    // In a hold, two in-target readings still give hourly checks: the 2 h rule is for a
    // running infusion only.
    let mut held = in_hold(130.0, 4.0, 95.0);
    held.previous = running(4.0, 0.0, Some(125.0)).previous;
    assert!(held.previous.is_some());
    assert_abs_diff_eq!(next(held), 1.0);
    assert_abs_diff_eq!(next(running(4.0, 135.0, Some(125.0))), 2.0); // both in target: 2 h
    assert_abs_diff_eq!(next(running(4.0, 135.0, Some(155.0))), 1.0); // previous out of target
    assert_abs_diff_eq!(next(running(4.0, 135.0, None)), 1.0); // no previous BG
    assert_abs_diff_eq!(next(running(4.0, 135.0, Some(190.0))), 1.0); // a timed hold: 1 h
    assert_abs_diff_eq!(next(running(4.0, 175.0, Some(170.0))), 1.0); // otherwise 1 h
}

#[test]
fn protocol_a_takes_the_change_as_zero_with_a_single_bg() {
    let a = chart("A");
    let advice = a.advise(&running(4.0, 175.0, None)).unwrap();
    assert_abs_diff_eq!(advice.change_mg_dl_per_h, 0.0);
    assert_abs_diff_eq!(advice.rate_u_per_h, 5.0);
}

#[test]
fn protocol_a_rates_stay_on_the_half_unit_grid_and_never_go_below_zero() {
    let a = chart("A");
    assert_abs_diff_eq!(rate(&a, running(1.3, 175.0, Some(175.0))), 2.0); // 1.8 -> 2.0
    assert_abs_diff_eq!(timed_then(&a, running(0.5, 110.0, Some(140.0))), 0.0); // 0.5 - 1.0 -> 0
}

// ---------------------------------------------------------------- Protocol B

#[test]
fn protocol_b_holds_at_100_and_below_with_dextrose_at_70_and_below() {
    let b = chart("B");
    for (bg, dextrose) in
        [(100.0, None), (85.0, None), (70.5, None), (70.0, Some(12.5)), (50.0, Some(12.5)), (49.0, Some(25.0))]
    {
        let advice = b.advise(&running(4.0, bg, Some(120.0))).unwrap();
        assert_abs_diff_eq!(advice.rate_u_per_h, 0.0);
        assert_eq!(advice.hold, Some(Hold::Stopped), "BG {bg}");
        assert_eq!(advice.dextrose_g, dextrose, "BG {bg}");
        assert_abs_diff_eq!(advice.next_check_after_h, 0.25);
    }
}

#[test]
fn protocol_b_bg_101_to_140_by_previous_bg() {
    let b = chart("B");
    assert_abs_diff_eq!(rate(&b, running(8.0, 120.0, Some(95.0))), 7.0); // prev < 100: -1
    assert_abs_diff_eq!(rate(&b, running(8.0, 120.0, Some(100.0))), 6.0); // prev 100-140: -max(25%, 0.5)
    assert_abs_diff_eq!(rate(&b, running(1.0, 120.0, Some(140.0))), 0.5); // -max(0.25, 0.5)
    assert_abs_diff_eq!(rate(&b, running(8.0, 120.0, Some(141.0))), 4.0); // prev 141-300: -max(50%, 2)
    assert_abs_diff_eq!(rate(&b, running(3.0, 120.0, Some(300.0))), 1.0); // -max(1.5, 2)
    assert_abs_diff_eq!(rate(&b, running(8.0, 120.0, Some(301.0))), 2.4); // prev > 300: -max(70%, 2)
    assert_abs_diff_eq!(rate(&b, running(1.0, 120.0, Some(200.0))), 0.0); // never below 0
    assert_abs_diff_eq!(rate(&b, running(8.0, 140.0, Some(100.0))), 6.0); // 140 is in this band
    assert_abs_diff_eq!(b.advise(&running(8.0, 120.0, Some(100.0))).unwrap().next_check_after_h, 0.5);
}

#[test]
fn protocol_b_target_band_by_previous_bg() {
    let b = chart("B");
    assert_abs_diff_eq!(rate(&b, running(8.0, 160.0, Some(201.0))), 4.0); // prev > 200: -max(50%, 2)
    assert_abs_diff_eq!(rate(&b, running(3.0, 160.0, Some(250.0))), 1.0); // -max(1.5, 2)
    assert_abs_diff_eq!(rate(&b, running(8.0, 160.0, Some(200.0))), 8.0); // otherwise no change
    assert_abs_diff_eq!(rate(&b, running(8.0, 140.5, Some(90.0))), 8.0);
    assert_abs_diff_eq!(rate(&b, running(8.0, 180.0, Some(180.0))), 8.0); // 180 is target
    assert_abs_diff_eq!(b.advise(&running(8.0, 160.0, Some(160.0))).unwrap().next_check_after_h, 1.0);
}

#[test]
fn protocol_b_bg_181_to_200_by_previous_bg() {
    let b = chart("B");
    assert_abs_diff_eq!(rate(&b, running(8.0, 190.0, Some(99.0))), 9.0); // prev < 100: +1
    assert_abs_diff_eq!(rate(&b, running(8.0, 190.0, Some(100.0))), 8.5); // prev 100-180: +0.5
    assert_abs_diff_eq!(rate(&b, running(8.0, 190.0, Some(180.0))), 8.5);
    assert_abs_diff_eq!(rate(&b, running(8.0, 190.0, Some(181.0))), 10.0); // prev 181-200: +max(25%, 1)
    assert_abs_diff_eq!(rate(&b, running(2.0, 190.0, Some(200.0))), 3.0); // +max(0.5, 1)
    assert_abs_diff_eq!(rate(&b, running(8.0, 190.0, Some(201.0))), 8.0); // prev 201-250: no change
    assert_abs_diff_eq!(rate(&b, running(8.0, 190.0, Some(250.0))), 8.0);
    assert_abs_diff_eq!(rate(&b, running(12.0, 190.0, Some(251.0))), 9.0); // prev > 250: -max(25%, 2)
    assert_abs_diff_eq!(rate(&b, running(4.0, 190.0, Some(300.0))), 2.0); // -max(1, 2)
    assert_abs_diff_eq!(rate(&b, running(8.0, 200.0, Some(150.0))), 8.5); // 200 is in this band
}

#[test]
fn protocol_b_bg_201_to_250_by_previous_bg() {
    let b = chart("B");
    // Rate 6: 25% is 1.5.
    assert_abs_diff_eq!(rate(&b, running(6.0, 230.0, Some(180.0))), 8.0); // prev <= 180: +max(25%, 2)
    assert_abs_diff_eq!(rate(&b, running(6.0, 230.0, Some(181.0))), 7.5); // prev 181-300: +max(25%, 1)
    assert_abs_diff_eq!(rate(&b, running(2.0, 230.0, Some(300.0))), 3.0); // +max(0.5, 1)
    assert_abs_diff_eq!(rate(&b, running(6.0, 230.0, Some(301.0))), 7.0); // prev 301-400: +1
    assert_abs_diff_eq!(rate(&b, running(6.0, 230.0, Some(400.0))), 7.0);
    assert_abs_diff_eq!(rate(&b, running(6.0, 230.0, Some(401.0))), 6.0); // prev > 400: no change
    assert_abs_diff_eq!(rate(&b, running(6.0, 250.0, Some(180.0))), 8.0); // 250 is in this band
}

#[test]
fn protocol_b_bg_251_to_300_by_previous_bg() {
    let b = chart("B");
    // Rate 2: 25% is 0.5, so the minimum change decides.
    assert_abs_diff_eq!(rate(&b, running(2.0, 280.0, Some(140.0))), 4.5); // prev <= 140: 2.5
    assert_abs_diff_eq!(rate(&b, running(2.0, 280.0, Some(141.0))), 3.5); // prev 141-180: 1.5
    assert_abs_diff_eq!(rate(&b, running(2.0, 280.0, Some(181.0))), 3.0); // prev 181-250: 1
    assert_abs_diff_eq!(rate(&b, running(2.0, 280.0, Some(251.0))), 3.5); // prev 251-300: 1.5
    assert_abs_diff_eq!(rate(&b, running(2.0, 280.0, Some(301.0))), 4.0); // prev 301-400: 2
    assert_abs_diff_eq!(rate(&b, running(2.0, 280.0, Some(401.0))), 2.0); // prev > 400: no change
    assert_abs_diff_eq!(rate(&b, running(16.0, 280.0, Some(140.0))), 20.0); // 25% of 16 beats 2.5
    assert_abs_diff_eq!(rate(&b, running(2.0, 300.0, Some(300.0))), 3.5); // 300 is in this band
}

#[test]
fn protocol_b_bg_above_300() {
    let b = chart("B");
    assert_abs_diff_eq!(rate(&b, running(10.0, 350.0, Some(350.0))), 14.0); // +max(40%, 3)
    assert_abs_diff_eq!(rate(&b, running(5.0, 400.0, Some(350.0))), 8.0); // +max(2, 3)
    let advice = b.advise(&running(10.0, 450.0, Some(350.0))).unwrap();
    assert_abs_diff_eq!(advice.rate_u_per_h, 15.0); // +max(50%, 4)
    assert!(advice.call_physician);
    assert_abs_diff_eq!(rate(&b, running(4.0, 401.0, Some(350.0))), 8.0); // +max(2, 4)
}

#[test]
fn protocol_b_calls_the_physician_above_20_u_per_h() {
    let b = chart("B");
    assert!(b.advise(&running(16.0, 350.0, Some(350.0))).unwrap().call_physician); // 22.4
    assert!(!b.advise(&running(14.0, 350.0, Some(350.0))).unwrap().call_physician); // 19.6
}

#[test]
fn protocol_b_starts_above_180_and_resumes_at_half_the_last_rate() {
    let b = chart("B");
    assert_abs_diff_eq!(rate(&b, not_on_insulin(200.0)), 2.8); // (200 - 60) x 0.02
    assert_abs_diff_eq!(rate(&b, not_on_insulin(181.0)), 2.4); // 2.42 -> 2.4
    assert_abs_diff_eq!(rate(&b, not_on_insulin(180.0)), 0.0);
    assert_eq!(b.advise(&not_on_insulin(200.0)).unwrap().bolus_u, None);
    assert_abs_diff_eq!(rate(&b, in_hold(150.0, 8.0, 90.0)), 4.0);
    assert_abs_diff_eq!(rate(&b, in_hold(140.0, 3.3, 90.0)), 1.7); // 1.65 -> 1.7
    assert_abs_diff_eq!(rate(&b, in_hold(139.0, 8.0, 90.0)), 0.0);
}

#[test]
fn protocol_b_next_check_rules() {
    let b = chart("B");
    let next = |input: ChartInput| b.advise(&input).unwrap().next_check_after_h;
    assert_abs_diff_eq!(next(in_hold(100.0, 4.0, 90.0)), 0.25);
    assert_abs_diff_eq!(next(in_hold(100.5, 4.0, 90.0)), 0.5);
    assert_abs_diff_eq!(next(in_hold(139.0, 4.0, 90.0)), 0.5);
    assert_abs_diff_eq!(next(running(4.0, 140.0, Some(140.0))), 0.5);
    assert_abs_diff_eq!(next(running(4.0, 141.0, Some(140.0))), 1.0);
    assert_abs_diff_eq!(next(running(4.0, 300.0, Some(280.0))), 1.0);
}

#[test]
fn protocol_b_takes_previous_as_current_with_a_single_bg() {
    let b = chart("B");
    // BG 190 alone: prev = 190, in 181-200: +max(25%, 1).
    assert_abs_diff_eq!(rate(&b, running(8.0, 190.0, None)), 10.0);
}

// ---------------------------------------------------------------- reading the history

#[test]
fn the_chart_input_reads_state_last_rate_and_lowest_bg_since_the_stop() {
    let glucose = [
        Observation { t_h: -5.0, glucose_mg_dl: 160.0 },
        Observation { t_h: -3.0, glucose_mg_dl: 95.0 },
        Observation { t_h: -2.0, glucose_mg_dl: 70.0 },
        Observation { t_h: -0.1, glucose_mg_dl: 150.0 },
    ];
    let insulin = crate::model::StepFunction { initial: 3.0, changes: vec![(-4.0, 5.0), (-3.0, 0.0)] };
    let input = ChartInput::from_history(&glucose, &insulin, -24.0, 0.0).unwrap();
    assert_eq!(input.state, InfusionState::InHold);
    assert_eq!(input.last_nonzero_rate_u_per_h, Some(5.0));
    assert_eq!(input.lowest_bg_since_stop_mg_dl, Some(70.0));
    assert_eq!(input.previous.map(|o| o.glucose_mg_dl), Some(70.0));
    // Protocol A: BG 150 after a low of 70: hold 30 min, then 50% of 5 = 2.5.
    assert_abs_diff_eq!(timed_then(&chart("A"), input), 2.5);

    let never = crate::model::StepFunction::constant(0.0);
    let input = ChartInput::from_history(&glucose, &never, -24.0, 0.0).unwrap();
    assert_eq!(input.state, InfusionState::NotOnInsulin);
    let on = crate::model::StepFunction { initial: 0.0, changes: vec![(-1.0, 2.0)] };
    assert_eq!(ChartInput::from_history(&glucose, &on, -24.0, 0.0).unwrap().state, InfusionState::Running);
    assert!(ChartInput::from_history(&[], &on, -24.0, 0.0).is_none());
}

// ---------------------------------------------------------------- loading charts

fn shipped_text(id: &str) -> String {
    std::fs::read_to_string(format!("{}/protocols/{id}.toml", env!("CARGO_MANIFEST_DIR"))).unwrap()
}

fn refusal(text: &str) -> String {
    Chart::from_toml(text).unwrap_err().to_string()
}

#[test]
fn a_chart_with_a_gap_is_refused_naming_the_gap() {
    // Drop the "BG 100-119, rising" row.
    let text = shipped_text("A").replacen(
        "change_mg_dl_per_h = \"> 0\"\naction = { kind = \"keep\" }",
        "change_mg_dl_per_h = \"> 1\"\naction = { kind = \"keep\" }",
        1,
    );
    let e = refusal(&text);
    assert!(e.contains("gap") && e.contains("BG 100") && e.contains("change 0.5"), "{e}");
}

#[test]
fn a_chart_with_overlapping_rows_is_refused() {
    let text = shipped_text("B").replacen("bg_mg_dl = \"(300, 400]\"", "bg_mg_dl = \"[300, 400]\"", 1);
    let e = refusal(&text);
    assert!(e.contains("overlap") && e.contains("BG 300"), "{e}");
}

#[test]
fn broken_chart_files_are_refused_with_a_reason() {
    let a = shipped_text("A");
    let cases = [
        (a.replacen("rate_u_per_h = \"(6, 10)\"", "rate_u_per_h = \"[7, 10)\"", 1), "step_sizes"),
        (a.replacen("bg_mg_dl = \"< 100\"", "bg_mg_dl = \"below 100\"", 1), "not an interval"),
        (a.replacen("kind = \"stop\"", "kind = \"halt\"", 1), "halt"),
        (a.replacen("{ minutes = 60 },\n]", "]", 1), "otherwise"),
        (a.replacen("id = \"A\"", "id = \"A\"\ncolour = \"red\"", 1), "colour"),
        (
            a.replacen("target_mg_dl = { low = 120, high = 150 }", "target_mg_dl = { low = 150, high = 120 }", 1),
            "target",
        ),
        (a.replacen("steps = 2 }", "steps = 0 }", 1), "steps = 0"),
        (a.replacen("kind = \"resume\", percent = 50", "kind = \"resume\", percent = 0", 1), "percent"),
        (a.replace("step_sizes = [", "unused = [").replacen("unused", "step_sizes_x", 1), "step_sizes_x"),
        (
            shipped_text("B").replacen(
                "state = \"in_hold\"\nbg_mg_dl = \">= 140\"\naction = { kind = \"resume\", percent = 50 }",
                "state = \"running\"\nbg_mg_dl = \">= 140\"\naction = { kind = \"resume\", percent = 50 }",
                1,
            ),
            "resume",
        ),
        ("id = \"X\"".to_string(), "parse"),
    ];
    for (text, needle) in cases {
        let e = refusal(&text);
        assert!(e.contains(needle), "expected {needle:?} in {e}");
    }
}

#[test]
fn a_hospital_chart_loads_beside_the_shipped_ones() {
    let mut charts = Charts::shipped();
    let text = shipped_text("B").replacen("id = \"B\"", "id = \"ward-7\"", 1);
    charts.add_toml(&text).unwrap();
    assert_eq!(charts.ids(), vec!["A", "B", "ward-7"]);
}

// ---------------------------------------------------------------- invariants

fn any_input() -> impl Strategy<Value = ChartInput> {
    (
        prop_oneof![Just(InfusionState::NotOnInsulin), Just(InfusionState::InHold), Just(InfusionState::Running)],
        10.0..1500.0f64,
        proptest::option::of((10.0..1500.0f64, 0.05..12.0f64)),
        0.0..100.0f64,
        0.1..100.0f64,
        10.0..1500.0f64,
    )
        .prop_map(|(state, bg, prev, rate, last, lowest)| ChartInput {
            current: Observation { t_h: 0.0, glucose_mg_dl: bg },
            previous: prev.map(|(g, dt)| Observation { t_h: -dt, glucose_mg_dl: g }),
            rate_u_per_h: if state == InfusionState::Running { rate.max(0.1) } else { 0.0 },
            state,
            last_nonzero_rate_u_per_h: (state != InfusionState::NotOnInsulin).then_some(last),
            lowest_bg_since_stop_mg_dl: (state == InfusionState::InHold).then_some(lowest.min(bg)),
            bolus_in_last_hour: false,
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, rng_seed: proptest::test_runner::RngSeed::Fixed(11), ..ProptestConfig::default() })]

    #[test]
    fn no_chart_ever_returns_a_negative_rate(input in any_input()) {
        for chart in Charts::shipped().iter() {
            let a = chart.advise(&input).expect("validated charts cover every input");
            prop_assert!(a.rate_u_per_h >= 0.0);
            if let Some(Hold::Timed { then_rate_u_per_h, .. }) = a.hold {
                prop_assert!(then_rate_u_per_h >= 0.0);
            }
            prop_assert!(a.next_check_after_h > 0.0);
            prop_assert!(!a.rule.is_empty());
            let steps = a.rate_u_per_h / chart.rate_increment_u_per_h();
            prop_assert!((steps - steps.round()).abs() < 1e-6);
        }
    }
}

#[test]
fn every_shipped_rule_reads_in_mmol_per_l_with_each_bg_converted() {
    let zone = crate::local_time::WardZone::named("UTC").unwrap();
    let words = crate::wording::Wording::new(&zone, time::OffsetDateTime::UNIX_EPOCH, crate::units::GlucoseUnit::MmolL);
    for id in ["A", "B"] {
        for rule in chart(id).rules() {
            let mmol = words.rule(&rule.text);
            // Each BG figure is given in both units; one left in mg/dL alone would be counted once.
            let mmol = mmol.replace(" (the formula takes BG in mg/dL)", "");
            assert_eq!(mmol.matches("mg/dL").count(), mmol.matches("mmol/L").count(), "{id}: {mmol}");
            if rule.bg_mg_dl != Interval::ANY {
                assert!(mmol.contains(" mmol/L ("), "{id}: {} reads {mmol}", rule.text);
            }
        }
    }
}
