//! What the envelope's rules read of the window, read once per decision: the last fall, the
//! last low, a cut in nutrition, a jump of the latest reading, and the chart's safety action.
//! The rules see these facts and never the records.

use crate::control::guard::ChartSafety;
use crate::model::{Observation, StepFunction};
use crate::protocol::{Chart, ChartAdvice, Hold, Interruption};
use crate::units::glucose_volume_dl;
use crate::window::{ImplausibleRecord, NutritionRoute, RecordKind, Window, jumps};

/// The rate of change is measured over at least this long (h): the latest reading against the
/// last one at least this long and at most [`CHANGE_MAX_GAP_H`] before it; so that one reading's
/// error among dense readings is not read as a fall (`docs/design/clinical-rules.md`, "A fall
/// is measured over 30 min").
pub const CHANGE_MIN_GAP_H: f64 = 0.5;
/// ... at most this long before it (h).
pub const CHANGE_MAX_GAP_H: f64 = 3.0;
/// With readings denser than every 30 min, at least [`CHANGE_DENSE_READINGS`] in the last this
/// long (h) up to the latest, the change is their least-squares slope instead.
pub const CHANGE_LOOKBACK_H: f64 = 1.0;
/// ... (readings).
pub const CHANGE_DENSE_READINGS: usize = 4;
/// After a low, BG is back with a reading of at least this (mg/dL) ... (S2)
pub const RECOVERED_MG_DL: f64 = 100.0;
/// ... taken at least this long after the low (h).
pub const RECOVERY_AFTER_H: f64 = 0.5;
/// The restart limit lasts this long after the low (h).
pub const LOW_LASTS_H: f64 = 4.0;
/// A nutrition cut counts this long after it (h) (S3).
pub const NUTRITION_LOOKBACK_H: f64 = 2.0;
/// A fall of nutrition smaller than this share of its rate is not a cut.
const NUTRITION_CUT_SHARE: f64 = 0.05;
/// A latest reading that jumped from one this recent (h) is to be repeated (S5).
pub const JUMP_WITHIN_H: f64 = 1.0;

/// A stop of carbohydrate counts this long after it (h) ...
pub const CARBOHYDRATE_STOP_LOOKBACK_H: f64 = 2.0;
/// ... or when planned at most this long ahead (h).
pub const CARBOHYDRATE_STOP_AHEAD_H: f64 = 1.0;
/// A stop is a source of carbohydrate (a feed, parenteral nutrition, a dextrose infusion) that
/// stopped, taking at least this away (g/h).
pub const CARBOHYDRATE_STOP_G_PER_H: f64 = 5.0;
/// BG at or above this (mg/dL) at the last two checks, not falling, is a need that rose: the
/// chart is then the model's floor.
pub const HIGH_NEED_MG_DL: f64 = 250.0;
/// BG at or above this (mg/dL) at three checks in a row, or for [`PERSISTENT_HIGH_H`], is
/// persistent hyperglycaemia: the physician is called.
pub const PERSISTENT_HIGH_MG_DL: f64 = 300.0;
/// ... (h).
pub const PERSISTENT_HIGH_H: f64 = 4.0;

/// A patient is steady when nothing has changed for this long before the decision (h): the
/// insulin rate, the feed, no bolus, no subcutaneous dose, no dextrose.
pub const STEADY_H: f64 = 6.0;
/// ... with at least this many readings in that time,
pub const STEADY_READINGS: usize = 3;
/// ... from the first to the last at least this far apart (h), the last at most
/// [`STEADY_LAST_READING_H`] old,
pub const STEADY_SPAN_H: f64 = 4.0;
/// ... (h),
pub const STEADY_LAST_READING_H: f64 = 2.0;
/// ... and all within this many mg/dL of each other: a trend inside the target is not steady
/// (hourly readings of a patient at one level spread over about 15 mg/dL).
pub const STEADY_SPREAD_MG_DL: f64 = 25.0;

/// A steady stretch before the decision ([`STEADY_H`]): what it read.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Steady {
    /// The lowest reading in it (mg/dL).
    pub low_mg_dl: f64,
    /// The highest (mg/dL).
    pub high_mg_dl: f64,
    /// How many readings.
    pub readings: usize,
}

/// The change of BG up to the latest reading: the first reading it was measured from, the
/// latest, and the slope.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Change {
    /// The earliest reading the slope was measured from.
    pub from: Observation,
    /// The latest reading.
    pub to: Observation,
    /// mg/dL per hour (negative: falling).
    pub slope_mg_dl_per_h: f64,
}

impl Change {
    /// The change between two readings.
    pub fn between(from: Observation, to: Observation) -> Change {
        Change { from, to, slope_mg_dl_per_h: (to.glucose_mg_dl - from.glucose_mg_dl) / (to.t_h - from.t_h) }
    }

    /// The change up to the latest of `glucose` (sorted by time): the least-squares slope of
    /// the readings of the last [`CHANGE_LOOKBACK_H`] when there are [`CHANGE_DENSE_READINGS`] or
    /// more, else the latest against the last reading [`CHANGE_MIN_GAP_H`] to
    /// [`CHANGE_MAX_GAP_H`] before it; none when there is no such reading.
    pub fn up_to_latest(glucose: &[Observation]) -> Option<Change> {
        let to = *glucose.last()?;
        let recent: Vec<Observation> =
            glucose.iter().copied().filter(|o| to.t_h - o.t_h <= CHANGE_LOOKBACK_H + 1e-9).collect();
        if recent.len() >= CHANGE_DENSE_READINGS && to.t_h - recent[0].t_h >= CHANGE_MIN_GAP_H - 1e-9 {
            let n = recent.len() as f64;
            let mean_t = recent.iter().map(|o| o.t_h).sum::<f64>() / n;
            let mean_g = recent.iter().map(|o| o.glucose_mg_dl).sum::<f64>() / n;
            let sxy: f64 = recent.iter().map(|o| (o.t_h - mean_t) * (o.glucose_mg_dl - mean_g)).sum();
            let sxx: f64 = recent.iter().map(|o| (o.t_h - mean_t).powi(2)).sum();
            return Some(Change { from: recent[0], to, slope_mg_dl_per_h: sxy / sxx });
        }
        let from = glucose.iter().rev().find(|o| to.t_h - o.t_h >= CHANGE_MIN_GAP_H - 1e-9)?;
        (to.t_h - from.t_h <= CHANGE_MAX_GAP_H + 1e-9).then(|| Change::between(*from, to))
    }

    /// mg/dL per hour (negative: falling).
    pub fn per_h(&self) -> f64 {
        self.slope_mg_dl_per_h
    }
}

/// The last low of the window.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Low {
    /// The reading.
    pub at: Observation,
    /// A reading of at least [`RECOVERED_MG_DL`] came [`RECOVERY_AFTER_H`] or more after it.
    pub recovered: bool,
    /// The chart's restart rate after it (U/h): its resume rule on the rate before the low.
    pub restart_u_per_h: f64,
}

/// A stop or fall of nutrition, done in the last 2 h or planned.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NutritionCut {
    /// When (h from the decision; positive for a plan).
    pub t_h: f64,
    /// The share of the rate before it that is left (0 for a stop).
    pub remaining_share: f64,
    /// A recorded plan.
    pub planned: bool,
}

/// A latest reading far from the one before it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Jump {
    /// The reading before.
    pub previous: Observation,
    /// The latest.
    pub latest: Observation,
}

/// Carbohydrate that stopped (a feed, parenteral nutrition or a dextrose infusion), in the last
/// 2 h or planned within the hour.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CarbohydrateStop {
    /// When (h from the decision; positive for a plan).
    pub t_h: f64,
    /// What stopped, when the window says (the trial's histories do not).
    pub route: Option<NutritionRoute>,
    /// A recorded plan.
    pub planned: bool,
    /// Carbohydrate before the stop (g/h).
    pub before_g_per_h: f64,
}

/// BG high at the last checks: the need for insulin rose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HighNeed {
    /// The latest reading (mg/dL).
    pub latest_mg_dl: f64,
    /// BG was at or above [`PERSISTENT_HIGH_MG_DL`] at three checks in a row or for 4 h: since
    /// this time (h from the decision).
    pub persistent_since_t_h: Option<f64>,
    /// The insulin rate in force (U/h).
    pub rate_u_per_h: f64,
}

/// What the chart does at this decision, as the rules need it.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ChartFacts {
    /// The chart's rate now (U/h).
    pub rate_u_per_h: f64,
    /// The chart's rate once a timed hold ends, else its rate now (U/h).
    pub later_rate_u_per_h: f64,
    /// The chart's strongest safety action, if any.
    pub safety: Option<ChartSafety>,
    /// A low is below this (mg/dL).
    pub hypoglycaemia_mg_dl: f64,
    /// The drip was interrupted (off with no low): the chart resumed the rate before the stop.
    pub interruption: Option<Interruption>,
    /// After an interruption, the most the model restarts at (U/h): the rate before the stop
    /// and one of the chart's steps.
    pub restart_limit_u_per_h: f64,
}

/// Everything the rules read of the window.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct History {
    /// The change of BG up to the latest reading, measured over at least 30 min.
    pub change: Option<Change>,
    /// The last reading below the chart's hypoglycaemia threshold.
    pub last_low: Option<Low>,
    /// A cut of nutrition in the last 2 h, or planned.
    pub nutrition_cut: Option<NutritionCut>,
    /// A jump of the latest reading from one within the hour.
    pub latest_jump: Option<Jump>,
    /// The chart's action.
    pub chart: ChartFacts,
    /// The last [`STEADY_H`] unchanged, with its readings' range, when they were.
    pub steady: Option<Steady>,
    /// A record that cannot be right, left out of the inputs: the first insulin one, else the
    /// first other.
    pub implausible: Option<ImplausibleRecord>,
    /// Carbohydrate that stopped.
    pub carbohydrate_stop: Option<CarbohydrateStop>,
    /// BG high at the last two checks and not falling.
    pub high_need: Option<HighNeed>,
    /// The fit follows a rise of basal glucose within the window (set by the advice after the
    /// fit): the bound that lifts the rate for a high may not pass the step limit on it.
    pub basal_followed: bool,
}

impl History {
    /// Reads the window under its chart's advice. Every reading counts for the change and
    /// the low; `excluded` (indices of readings left out of the fit, S5) are skipped when the
    /// latest reading is compared with the one before it, so a spike that came back is not a
    /// jump of the reading after it.
    pub fn read(window: &Window, chart: &Chart, advice: &ChartAdvice, excluded: &[usize]) -> History {
        let glucose = &window.data.glucose;
        let insulin = &window.data.insulin_u_per_h;
        let hypo = chart.hypoglycaemia_mg_dl();
        let latest = glucose.last().copied();
        let change = Change::up_to_latest(glucose);
        let last_low = glucose.iter().rposition(|o| o.glucose_mg_dl < hypo).map(|k| {
            let at = glucose[k];
            let recovered = glucose[k + 1..]
                .iter()
                .any(|o| o.glucose_mg_dl >= RECOVERED_MG_DL && o.t_h - at.t_h >= RECOVERY_AFTER_H - 1e-9);
            let before = last_nonzero_at_or_before(insulin, at.t_h);
            Low { at, recovered, restart_u_per_h: chart.restart_rate_u_per_h(before, at.glucose_mg_dl) }
        });
        let latest_jump = latest.and_then(|l| {
            let n = glucose.len();
            let p = (0..n.saturating_sub(1)).rev().find(|k| !excluded.contains(k)).map(|k| glucose[k])?;
            let treated = window.dextrose_given_h.iter().any(|&t| t >= p.t_h && t <= l.t_h);
            // A jump down to a low is doubted too (the chart treats it meanwhile); a rise from a
            // low, or after dextrose, is what treatment does.
            let suspicious = l.t_h - p.t_h <= JUMP_WITHIN_H + 1e-9
                && jumps(l.glucose_mg_dl, p.glucose_mg_dl)
                && p.glucose_mg_dl >= hypo
                && !treated;
            suspicious.then_some(Jump { previous: p, latest: l })
        });
        let later_rate = match advice.hold {
            Some(Hold::Timed { then_rate_u_per_h, .. }) => then_rate_u_per_h,
            _ => advice.rate_u_per_h,
        };
        // A stop or hold is the chart's action on a running drip. With the drip already at 0
        // (held at an earlier check), the chart's "hold 30 min more, then restart" is its
        // restart plan, not a new hold: evaluated at each of the model's checks it would hold
        // the model at 0 for good, where the chart's own pump restarts by itself.
        let running = advice.rate_in_force_u_per_h > 0.0;
        let safety = match advice.hold {
            Some(Hold::Timed { minutes, .. }) if running => {
                Some(ChartSafety::Holds { minutes: minutes.round() as u32 })
            }
            _ if running && advice.stops_insulin() => Some(ChartSafety::Stops),
            _ if advice.dextrose_g.is_some() => Some(ChartSafety::GivesDextrose),
            _ if advice.call_physician => Some(ChartSafety::CallsPhysician),
            _ => None,
        };
        let implausible = window
            .implausible_records
            .iter()
            .find(|r| r.kind == RecordKind::InsulinRate)
            .or(window.implausible_records.first())
            .copied();
        let restart_limit = advice
            .interruption
            .map_or(f64::INFINITY, |i| i.last_rate_u_per_h + chart.step_u_per_h(i.last_rate_u_per_h).unwrap_or(0.0));
        History {
            change,
            last_low,
            nutrition_cut: nutrition_cut(&window.sustained_nutrition_mg_dl_per_h),
            latest_jump,
            steady: steady(window),
            implausible,
            carbohydrate_stop: carbohydrate_stop(window),
            high_need: high_need(glucose, insulin.value_at(0.0)),
            basal_followed: false,
            chart: ChartFacts {
                rate_u_per_h: advice.rate_u_per_h,
                later_rate_u_per_h: later_rate,
                safety,
                hypoglycaemia_mg_dl: hypo,
                interruption: advice.interruption,
                restart_limit_u_per_h: restart_limit,
            },
        }
    }
}

/// The last [`STEADY_H`] before the decision (from -6 h to 0 on the window's axis, both ends
/// included), when nothing changed in it and nothing is planned: no new value of the insulin
/// rate or the feed (a rate charted again unchanged is none; a planned change is one), no
/// bolus, no subcutaneous dose acting, no dextrose; the window reaching back to its start; and
/// its readings steady: at least [`STEADY_READINGS`], spanning [`STEADY_SPAN_H`], the last at
/// most [`STEADY_LAST_READING_H`] old, all within [`STEADY_SPREAD_MG_DL`].
fn steady(window: &Window) -> Option<Steady> {
    let since = -STEADY_H - 1e-9;
    let changed = |f: &StepFunction| {
        let mut value = f.initial;
        f.changes.iter().any(|&(t, v)| {
            let new = (v - value).abs() > 1e-9;
            value = v;
            new && t >= since
        })
    };
    let glucose = &window.data.glucose;
    let quiet = !changed(&window.data.insulin_u_per_h)
        && !changed(&window.sustained_nutrition_mg_dl_per_h)
        && !window.insulin_boluses.iter().any(|b| b.t_h >= since)
        && !window.subcutaneous_insulin.iter().any(|d| d.t_h + d.kind.acting_h() >= since)
        && !window.dextrose_given_h.iter().any(|&t| t >= since)
        && glucose.first().is_some_and(|o| o.t_h <= since + 2e-9);
    let recent: Vec<&Observation> = glucose.iter().filter(|o| o.t_h >= since).collect();
    let (first, last) = (recent.first()?, recent.last()?);
    let low = recent.iter().map(|o| o.glucose_mg_dl).fold(f64::INFINITY, f64::min);
    let high = recent.iter().map(|o| o.glucose_mg_dl).fold(f64::NEG_INFINITY, f64::max);
    let readings_steady = recent.len() >= STEADY_READINGS
        && last.t_h - first.t_h >= STEADY_SPAN_H - 1e-9
        && -last.t_h <= STEADY_LAST_READING_H + 1e-9
        && high - low <= STEADY_SPREAD_MG_DL + 1e-9;
    (quiet && readings_steady).then_some(Steady { low_mg_dl: low, high_mg_dl: high, readings: recent.len() })
}

/// The last non-zero rate in force at or before `t_h` (0 when none): the rate before a low,
/// whether the stop was charted before or after the low's reading.
fn last_nonzero_at_or_before(insulin: &StepFunction, t_h: f64) -> f64 {
    let now = insulin.value_at(t_h);
    if now > 0.0 {
        return now;
    }
    let k = insulin.changes.partition_point(|&(t, _)| t <= t_h);
    insulin.changes[..k]
        .iter()
        .rev()
        .map(|&(_, v)| v)
        .chain(std::iter::once(insulin.initial))
        .find(|&v| v > 0.0)
        .unwrap_or(0.0)
}

/// The latest stop of carbohydrate in the last [`CARBOHYDRATE_STOP_LOOKBACK_H`], else the first
/// planned within [`CARBOHYDRATE_STOP_AHEAD_H`]: a source that stopped (all carbohydrate, a
/// dextrose infusion that ended, the feed set to 0) taking at least [`CARBOHYDRATE_STOP_G_PER_H`]
/// away, while it is still down.
fn carbohydrate_stop(window: &Window) -> Option<CarbohydrateStop> {
    let n = &window.sustained_nutrition_mg_dl_per_h;
    let g_per_h = |mg_dl_per_h: f64| mg_dl_per_h * glucose_volume_dl(window.weight_kg) / 1000.0;
    // A source stopped: all carbohydrate, a dextrose infusion that ended, or the feed at 0.
    let source_stopped = |t: f64, after: f64| {
        after <= 1e-9
            || window.dextrose_infusion_ends_h.iter().any(|&e| (e - t).abs() < 1.0 / 60.0)
            || window.feed_ml_per_h.value_at(t) <= 1e-9
    };
    let stops = |t: f64, before: f64, after: f64| {
        g_per_h(before - after) >= CARBOHYDRATE_STOP_G_PER_H - 1e-9 && source_stopped(t, after)
    };
    let route = |t: f64| {
        if window.dextrose_infusion_ends_h.iter().any(|&e| (e - t).abs() < 1.0 / 60.0) {
            return Some(NutritionRoute::Dextrose);
        }
        // The route of the feed that ran before the change.
        window.nutrition_routes.iter().rev().find(|r| r.0 < t - 1e-9).or(window.nutrition_routes.first()).map(|r| r.1)
    };
    let now = n.value_at(0.0);
    let mut before = n.value_at(-CARBOHYDRATE_STOP_LOOKBACK_H);
    let mut past = None;
    for &(t, v) in n.changes.iter().filter(|c| c.0 > -CARBOHYDRATE_STOP_LOOKBACK_H && c.0 <= 0.0) {
        if stops(t, before, v) && g_per_h(before - now) >= CARBOHYDRATE_STOP_G_PER_H - 1e-9 {
            past = Some(CarbohydrateStop { t_h: t, route: route(t), planned: false, before_g_per_h: g_per_h(before) });
        }
        before = v;
    }
    past.or_else(|| {
        n.changes
            .iter()
            .filter(|c| c.0 > 0.0 && c.0 <= CARBOHYDRATE_STOP_AHEAD_H + 1e-9)
            .find(|c| stops(c.0, now, c.1))
            .map(|&(t, _)| CarbohydrateStop { t_h: t, route: route(t), planned: true, before_g_per_h: g_per_h(now) })
    })
}

/// BG at or above [`HIGH_NEED_MG_DL`] at the last two readings, the latest not below the one
/// before; with the time since when BG has been at or above [`PERSISTENT_HIGH_MG_DL`], when it
/// has been for three readings in a row or [`PERSISTENT_HIGH_H`].
fn high_need(glucose: &[Observation], rate_u_per_h: f64) -> Option<HighNeed> {
    let n = glucose.len();
    let (previous, latest) = (glucose.get(n.checked_sub(2)?)?, glucose[n - 1]);
    let high = previous.glucose_mg_dl >= HIGH_NEED_MG_DL
        && latest.glucose_mg_dl >= HIGH_NEED_MG_DL
        && latest.glucose_mg_dl >= previous.glucose_mg_dl - 1e-9;
    if !high {
        return None;
    }
    let run = glucose.iter().rev().take_while(|o| o.glucose_mg_dl >= PERSISTENT_HIGH_MG_DL).count();
    let persistent_since_t_h = (run > 0)
        .then(|| glucose[n - run].t_h)
        .filter(|&since| run >= 3 || latest.t_h - since >= PERSISTENT_HIGH_H - 1e-9);
    Some(HighNeed { latest_mg_dl: latest.glucose_mg_dl, persistent_since_t_h, rate_u_per_h })
}

/// The most recent cut of nutrition in the last 2 h, else the first planned one.
fn nutrition_cut(n: &StepFunction) -> Option<NutritionCut> {
    let is_cut = |before: f64, after: f64| before > 0.0 && after < before * (1.0 - NUTRITION_CUT_SHARE);
    // A cut counts while nutrition is still below the rate before it (a feed stopped and
    // restarted is no longer cut).
    let now = n.value_at(0.0);
    let mut past = None;
    let mut before = n.value_at(-NUTRITION_LOOKBACK_H);
    for &(t, v) in n.changes.iter().filter(|c| c.0 > -NUTRITION_LOOKBACK_H && c.0 <= 0.0) {
        if is_cut(before, v) && is_cut(before, now) {
            past = Some(NutritionCut { t_h: t, remaining_share: now / before, planned: false });
        }
        before = v;
    }
    if past.is_some() {
        return past;
    }
    n.changes.iter().filter(|c| c.0 > 0.0).find(|c| is_cut(now, c.1)).map(|&(t, v)| NutritionCut {
        t_h: t,
        remaining_share: v / now,
        planned: true,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_fall_is_read_over_30_min_and_dense_readings_by_their_slope_over_the_hour() {
        let obs = |v: &[(f64, f64)]| -> Vec<Observation> {
            v.iter().map(|&(m, g)| Observation { t_h: -m / 60.0, glucose_mg_dl: g }).collect()
        };
        // 15-min readings with a 12 mg/dL dip at the end: slope over the last hour's five
        // readings, by hand -5.5 / 0.625 = -8.8 mg/dL/h.
        let dip = obs(&[
            (90.0, 150.0),
            (75.0, 151.0),
            (60.0, 149.0),
            (45.0, 150.0),
            (30.0, 152.0),
            (15.0, 150.0),
            (0.0, 138.0),
        ]);
        let c = Change::up_to_latest(&dip).unwrap();
        assert!((c.per_h() + 8.8).abs() < 1e-9, "{}", c.per_h());
        assert!((c.from.t_h + 1.0).abs() < 1e-12);
        // 20-min readings: three in the hour, so the latest against the one 40 min before.
        let sparse = obs(&[(40.0, 160.0), (20.0, 150.0), (0.0, 140.0)]);
        assert!((Change::up_to_latest(&sparse).unwrap().per_h() + 30.0).abs() < 1e-9);
        // Two readings 20 min apart: no change is read (under 30 min).
        assert!(Change::up_to_latest(&obs(&[(20.0, 150.0), (0.0, 140.0)])).is_none());
        // Over 3 h apart: none either.
        assert!(Change::up_to_latest(&obs(&[(200.0, 150.0), (0.0, 140.0)])).is_none());
    }

    #[test]
    fn the_rate_before_a_low_is_found_whether_the_stop_was_charted_before_or_after_it() {
        let stop_before = StepFunction { initial: 5.0, changes: vec![(-0.6, 0.0)] };
        let stop_after = StepFunction { initial: 5.0, changes: vec![(-0.55, 0.0)] };
        assert!((last_nonzero_at_or_before(&stop_before, -0.58) - 5.0).abs() < 1e-12);
        assert!((last_nonzero_at_or_before(&stop_after, -0.58) - 5.0).abs() < 1e-12);
        assert!(last_nonzero_at_or_before(&StepFunction::constant(0.0), 0.0).abs() < 1e-12);
    }

    #[test]
    fn a_stop_in_the_last_two_hours_and_a_planned_one_are_cuts_a_rise_and_an_old_stop_are_not() {
        let stopped = StepFunction { initial: 50.0, changes: vec![(-0.5, 0.0)] };
        let cut = nutrition_cut(&stopped).unwrap();
        assert!(!cut.planned && cut.remaining_share.abs() < 1e-12 && (cut.t_h + 0.5).abs() < 1e-12);
        let planned = StepFunction { initial: 50.0, changes: vec![(0.5, 25.0)] };
        let plan = nutrition_cut(&planned).unwrap();
        assert!(plan.planned && (plan.remaining_share - 0.5).abs() < 1e-12);
        assert!(nutrition_cut(&StepFunction { initial: 20.0, changes: vec![(-1.0, 50.0)] }).is_none());
        assert!(nutrition_cut(&StepFunction { initial: 50.0, changes: vec![(-3.0, 0.0)] }).is_none());
        assert!(nutrition_cut(&StepFunction::constant(0.0)).is_none());
        let restarted = StepFunction { initial: 50.0, changes: vec![(-1.5, 0.0), (-1.0, 50.0)] };
        assert!(nutrition_cut(&restarted).is_none());
    }
}
