//! A synthetic ward: ICUMM patients managed by a chart the way real wards manage them, with
//! lapses, so that adverse events happen; the stand-in for the paper's unpublished recorded
//! data. Written in the retrospective loader's format. Every value is synthetic.
//!
//! Each patient stays 3-7 days on tube feeds (the trial's nutrition model, plus unplanned stops
//! of 2-6 h on about a fifth of days), starts at 150-300 mg/dL, and is managed by Protocol A
//! or B (one each, at random). At each check the chart is read on the ward's own records; then:
//!
//! | lapse | probability |
//! |---|---|
//! | the check is late by 15-90 min | 25% |
//! | a check is skipped (the next comes one interval later) | 8% |
//! | the chart's change is not made (the rate is kept) | 15% |
//! | the new rate is rounded to a whole U/h | 10% |
//!
//! Stops and dextrose are always carried out. The meter has a 5% coefficient of variation.
//! A quarter of patients have BG recorded in mmol/L, and a third have times written with a
//! -07:00 offset, so that the loader's conversions are exercised.

use rand::Rng;
use rand_distr::{Distribution, StandardNormal};
use time::OffsetDateTime;

use rand_chacha::ChaCha8Rng;

use super::cohort::{nutrition, stream};
use super::icumm::{IcuParams, VirtualPatient};
use crate::model::{Observation, StepFunction};
use crate::protocol::{ChartInput, Charts, Hold};
use crate::units::{GLUCOSE_RANGE_MG_DL, mg_dl_to_mmol_l, mmol_l_to_mg_dl, rfc3339};
use crate::window::WINDOW_H;

/// A written record.
#[derive(Debug, Clone, PartialEq)]
pub struct WardRecord {
    /// Patient id.
    pub patient_id: String,
    /// Time.
    pub time: OffsetDateTime,
    /// `bg`, `insulin` or `feed`.
    pub kind: &'static str,
    /// Value in `unit`.
    pub value: f64,
    /// Unit.
    pub unit: &'static str,
    /// Feed rows: carbohydrate (g/L).
    pub carbs_g_per_l: Option<f64>,
}

/// The trial's nutrition model over the stay, plus unplanned stops.
fn feed_schedule(rng: &mut ChaCha8Rng, hours: f64) -> (StepFunction, f64) {
    let (mut f, carbs) = nutrition(rng, hours);
    // Unplanned stops: about one day in five, 2-6 h at 0 mL/h, with no insulin change.
    let mut day = 0.0;
    while day < hours {
        if rng.random_bool(0.2) {
            let start = ((day + rng.random_range(0.0..20.0)) * 60.0_f64).round() / 60.0;
            let end = start + rng.random_range(2.0..=6.0_f64).round();
            f.set_between(start, end, 0.0);
        }
        day += 24.0;
    }
    f.changes.retain(|&(t, _)| t > 0.0 && t < hours);
    f.changes.dedup_by(|a, b| (a.0 - b.0).abs() < 1e-9);
    (f, carbs)
}

/// The records of one ward patient.
pub fn patient(k: usize, seed: u64, charts: &Charts) -> Vec<WardRecord> {
    let mut rng = stream(seed, 3, k as u64);
    let params = IcuParams::draw(&mut rng, 0.0);
    let stay_h = f64::from(rng.random_range(3..=7) * 24);
    let (feed, carbs) = feed_schedule(&mut rng, stay_h);
    let chart = charts.get(if rng.random_bool(0.5) { "A" } else { "B" }).expect("shipped charts");
    let mmol = rng.random_bool(0.25);
    let offset = if rng.random_bool(1.0 / 3.0) {
        time::UtcOffset::from_hms(-7, 0, 0).unwrap_or(time::UtcOffset::UTC)
    } else {
        time::UtcOffset::UTC
    };
    let admitted = (OffsetDateTime::UNIX_EPOCH + time::Duration::days(20_458) + time::Duration::minutes(k as i64 * 37))
        .to_offset(offset);
    let id = format!("synthetic-{k:05}");
    let at = |h: f64| admitted + time::Duration::seconds_f64((h * 60.0).round() * 60.0);

    let mut records = Vec::new();
    let carbs_opt = if rng.random_bool(0.9) { Some(carbs) } else { None };
    for (t, v) in std::iter::once((0.0, feed.initial)).chain(feed.changes.iter().copied()) {
        records.push(WardRecord {
            patient_id: id.clone(),
            time: at(t),
            kind: "feed",
            value: v,
            unit: "mL/h",
            carbs_g_per_l: carbs_opt,
        });
    }
    let mut v = VirtualPatient::new(params, rng.random_range(150.0..=300.0));
    let mut insulin = StepFunction::constant(0.0);
    let mut glucose: Vec<Observation> = Vec::new();
    let mut t = 0.0;
    while t < stay_h {
        v.advance_through(t, &insulin, &feed, carbs);
        let z: f64 = StandardNormal.sample(&mut rng);
        let bg = (v.glucose_mg_dl() * (1.0 + 0.05 * z)).clamp(GLUCOSE_RANGE_MG_DL.0, GLUCOSE_RANGE_MG_DL.1);
        let (value, unit) =
            if mmol { ((mg_dl_to_mmol_l(bg) * 10.0).round() / 10.0, "mmol/L") } else { (bg.round(), "mg/dL") };
        let recorded = if mmol { mmol_l_to_mg_dl(value) } else { value };
        records.push(WardRecord { patient_id: id.clone(), time: at(t), kind: "bg", value, unit, carbs_g_per_l: None });
        glucose.push(Observation { t_h: t, glucose_mg_dl: recorded });
        let Some(input) = ChartInput::from_history(&glucose, &insulin, t - WINDOW_H, t) else { break };
        let Ok(advice) = chart.advise(&input) else { break };
        if let Some(g) = advice.dextrose_g {
            v.give_dextrose(g);
        }
        let current = insulin.value_at(t);
        let mut rate = advice.rate_u_per_h;
        let stop = rate.abs() < 1e-9 || advice.hold.is_some();
        if !stop && rng.random_bool(0.15) {
            rate = current;
        } else if !stop && rng.random_bool(0.10) {
            rate = rate.round();
        }
        set_rate(&mut insulin, &mut records, &id, at(t), t, rate);
        let mut next = advice.next_check_after_h;
        if let Some(Hold::Timed { minutes, then_rate_u_per_h }) = advice.hold {
            let restart = t + minutes / 60.0;
            v.advance_through(restart, &insulin, &feed, carbs);
            set_rate(&mut insulin, &mut records, &id, at(restart), restart, then_rate_u_per_h);
        }
        if rng.random_bool(0.25) {
            next += rng.random_range(15.0..=90.0_f64).round() / 60.0;
        }
        if rng.random_bool(0.08) {
            next += advice.next_check_after_h;
        }
        t = ((t + next) * 60.0).round() / 60.0;
    }
    records
}

/// Records an insulin change, when the rate really changes.
fn set_rate(
    insulin: &mut StepFunction,
    records: &mut Vec<WardRecord>,
    id: &str,
    time: OffsetDateTime,
    t_h: f64,
    rate: f64,
) {
    if (insulin.value_at(t_h) - rate).abs() > 1e-9 {
        insulin.set_from(t_h, rate);
        records.push(WardRecord {
            patient_id: id.to_string(),
            time,
            kind: "insulin",
            value: rate,
            unit: "U/h",
            carbs_g_per_l: None,
        });
    }
}

/// The whole ward, interleaved by time as an export would be.
pub fn ward(patients: usize, seed: u64, charts: &Charts) -> Vec<WardRecord> {
    use rayon::prelude::*;
    let mut all: Vec<WardRecord> = (0..patients).into_par_iter().flat_map_iter(|k| patient(k, seed, charts)).collect();
    all.sort_by(|a, b| (a.time, &a.patient_id, a.kind).cmp(&(b.time, &b.patient_id, b.kind)));
    all
}

/// Writes records in the loader's CSV form.
pub fn write_csv(records: &[WardRecord], out: impl std::io::Write) -> Result<(), csv::Error> {
    let mut w = csv::Writer::from_writer(out);
    w.write_record(["patient_id", "time", "kind", "value", "unit", "carbs_g_per_l"])?;
    for r in records {
        let time = rfc3339(r.time);
        let value =
            if r.kind == "bg" && r.unit == "mmol/L" { format!("{:.1}", r.value) } else { format!("{}", r.value) };
        let carbs = r.carbs_g_per_l.map(|c| c.to_string()).unwrap_or_default();
        w.write_record([r.patient_id.as_str(), &time, r.kind, &value, r.unit, &carbs])?;
    }
    w.flush()?;
    Ok(())
}
