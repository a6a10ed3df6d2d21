//! The in-silico trial: the paper's Algorithm 2, for one patient and one chart.
//!
//! After the training window (24 h of the group's schedule), both arms start from the same
//! state and the same measured BG:
//!
//! - **protocol arm**: at each intervention the chart gives a rate (or a hold) and the next
//!   check; the patient gets that until the check, whose BG is the next evaluation value;
//! - **controller arms** (the paper's LQG, the risk-bounded LQG, or both): interventions at the
//!   protocol arm's intervention times plus every nutrition change in between; at each, the MSG
//!   model is refitted on the 24 h before it (the training data and what this arm has measured)
//!   and the controller's rate is given until the next intervention, where BG is measured. The
//!   risk-bounded arm also measures, and decides again, at each earlier check it asks for.
//!
//! Both arms end at the protocol arm's last evaluation time, inside the evaluation window.
//! Dextrose that the chart prescribes is given in both arms: treating a low is standard care,
//! not the dosing compared. Both arms call the same chart and controller code as the service
//! ([`crate::advice::decide_with_hold`], [`Chart::advise`]). When the LQG advice is unavailable
//! at an intervention, the LQG arm follows the chart there, as a ward would; such fallbacks are
//! counted.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::Serialize;
use time::OffsetDateTime;

use super::cohort::{PatientSpec, Schedule, WINDOW_H, stream};
use super::icumm::VirtualPatient;
use crate::advice::{AdviceError, AdviceSettings, Decision, decide_with_hold};
use crate::control::{ControllerKind, Outlook, chance_below};
use crate::model::{Observation, StepFunction};
use crate::protocol::{Chart, ChartAdvice, ChartInput, Hold, NoRuleMatched};
use crate::units::nutrition_mg_dl_per_h;
use crate::units::rfc3339;
use crate::window::{DextroseRecord, GlucoseRecord, InsulinRecord, NutritionRecord, Window, WindowRequest};

/// What a meter reads (outside that, "LO" or "HI"): the range the service accepts.
const METER_RANGE_MG_DL: (f64, f64) = crate::units::GLUCOSE_RANGE_MG_DL;

/// Why a patient's trial could not be run (a defect, not an outcome).
#[derive(Debug, thiserror::Error)]
pub enum TrialError {
    /// The chart found no rule.
    #[error(transparent)]
    Chart(#[from] NoRuleMatched),
    /// The engine failed.
    #[error(transparent)]
    Advice(#[from] AdviceError),
}

/// One intervention of an arm.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Intervention {
    /// When (h from the start of the training window).
    pub t_h: f64,
    /// Rate given (U/h); 0 during a hold.
    pub rate_u_per_h: f64,
    /// Dextrose given (g D50).
    pub dextrose_g: Option<f64>,
    /// Controller arm: the chart's advice was followed because the controller's advice was
    /// unavailable.
    pub fallback: bool,
    /// Risk-bounded arm: the equilibrium cap `u_eq` at this decision (U/h).
    pub equilibrium_cap_u_per_h: Option<f64>,
    /// Controller arm: the last BG fell faster than the model expected.
    pub surprise: bool,
    /// Controller arm: the next check the controller asked for (h after this decision).
    pub next_check_h: Option<f64>,
    /// Controller arm: the first clinical rule of the envelope (S1-S5) that changed the
    /// advice, by its guard code.
    pub held_by: Option<&'static str>,
}

/// One arm's course.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Arm {
    /// Evaluation times (h), inside the evaluation window.
    pub eval_times_h: Vec<f64>,
    /// BG measured at them (mg/dL).
    pub eval_bg_mg_dl: Vec<f64>,
    /// The interventions.
    pub interventions: Vec<Intervention>,
    /// Insulin given over both windows (U/h).
    pub insulin_u_per_h: StepFunction,
    /// At each controller decision with a forecast: what the forecast said about the next
    /// measurement, and what it was (for calibration). Empty for the protocol arm.
    pub forecasts: Vec<CheckedForecast>,
    /// Controller arm: the decisions whose window was fitted, and of them those with a fitted
    /// parameter at a bound of its search (the `parameter_at_bound` warning; spec R9).
    pub fits: usize,
    /// See [`Arm::fits`].
    pub fits_at_bound: usize,
    /// Of the evaluation values, those read at nutrition changes where the arm took no BG
    /// ([`Measurement::bg_at_feed_changes`] off): scored, never seen by the controller, not
    /// BG checks.
    pub scored_unmeasured: usize,
    /// The window each controller decision was made on, in order, when
    /// [`Measurement::keep_windows`] asks for them (empty otherwise, and for the protocol arm):
    /// what a caller needs to put the trial's decisions through other mappings (the CDS card's
    /// indicator, in `tests/engine/simulate.rs`). Not written to the trial's files.
    #[serde(skip)]
    pub windows: Vec<Window>,
    /// The same decisions' windows as the service receives them (the native JSON request,
    /// with the dextrose given in the arm), kept with [`Arm::windows`]: what `simulate
    /// --write-windows` writes and `calibrate` reads. Not written to the trial's files.
    #[serde(skip)]
    pub requests: Vec<WindowRequest>,
}

/// A controller decision's forecast of the next measured BG, and the measurement.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CheckedForecast {
    /// The forecast's predicted chance of BG below 80 mg/dL before the next check (the
    /// response's `p_below_80_before_next_check` for the rate given).
    pub p_below_80: f64,
    /// The forecast's chance of a value below the one measured at the next check (the
    /// probability integral transform: within [0.05, 0.95] when the 5-95% band holds it).
    pub pit: f64,
    /// The BG measured at the next check (mg/dL).
    pub measured_mg_dl: f64,
    /// Hours between the first and last BG of the decision's window.
    pub data_h: f64,
}

/// One controller's arm.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ControllerArm {
    /// The controller.
    pub controller: ControllerKind,
    /// The course.
    pub arm: Arm,
}

impl Arm {
    /// Minimum, maximum and mean of the evaluation values (mg/dL).
    pub fn min_max_mean(&self) -> Option<(f64, f64, f64)> {
        let v = &self.eval_bg_mg_dl;
        if v.is_empty() {
            return None;
        }
        let min = v.iter().copied().fold(f64::INFINITY, f64::min);
        let max = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        Some((min, max, v.iter().sum::<f64>() / v.len() as f64))
    }
}

/// One patient under one chart: both arms.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PatientOutcome {
    /// Patient index.
    pub id: usize,
    /// Schedule index.
    pub group: usize,
    /// Chart id.
    pub protocol: String,
    /// BG measured over the training window, and at its end (mg/dL).
    pub training_bg: Vec<Observation>,
    /// The chart alone.
    pub protocol_arm: Arm,
    /// One arm per controller run, in the order asked for.
    pub controller_arms: Vec<ControllerArm>,
}

impl PatientOutcome {
    /// The arm of that controller.
    pub fn controller_arm(&self, kind: ControllerKind) -> Option<&Arm> {
        self.controller_arms.iter().find(|a| a.controller == kind).map(|a| &a.arm)
    }
}

/// How BG is measured in the arms.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Measurement {
    /// Meter noise, coefficient of variation (0: exact).
    pub meter_cv: f64,
    /// The meter reads this multiple of the true BG (1: unbiased; 0.75 reads 25% low).
    pub meter_bias: f64,
    /// In the controller arms, the first check due after `.0` h (from the start of the training
    /// window) is taken `.1` h late, the rate running on meanwhile.
    pub late_check: Option<(f64, f64)>,
    /// Keep the window of each controller decision in [`Arm::windows`], for putting the
    /// trial's decisions through other mappings. Off by default: a 10,000-patient trial would
    /// hold about half a million windows.
    pub keep_windows: bool,
    /// Whether the controller arms measure BG at the nutrition changes between the chart's
    /// times (the paper's design: every intervention is followed by an evaluation value), or
    /// decide there from the forecast of the last BG, measuring only at the chart's times and
    /// at the checks the controller asks for (the service can re-advise from the forecast; a
    /// modelling choice, not equivalent practice: many charts ask for a BG when a feed stops).
    pub bg_at_feed_changes: bool,
}

impl Measurement {
    /// An unbiased meter with noise `cv`, checks on time, no windows kept.
    pub fn with_noise(meter_cv: f64) -> Self {
        Self { meter_cv, meter_bias: 1.0, late_check: None, keep_windows: false, bg_at_feed_changes: true }
    }
}

/// A meter.
struct Meter {
    cv: f64,
    bias: f64,
    rng: ChaCha8Rng,
}

impl Meter {
    fn read(&mut self, g_mg_dl: f64) -> f64 {
        let z: f64 = if self.cv > 0.0 { StandardNormal.sample(&mut self.rng) } else { 0.0 };
        (g_mg_dl * self.bias * (1.0 + self.cv * z)).clamp(METER_RANGE_MG_DL.0, METER_RANGE_MG_DL.1)
    }
}

/// The arm's records and the patient, moving forward together.
struct Course<'a> {
    spec: &'a PatientSpec,
    schedule: &'a Schedule,
    chart: &'a Chart,
    patient: VirtualPatient,
    glucose: Vec<Observation>,
    insulin: StepFunction,
    nutrition: StepFunction,
    meter: Meter,
    arm: Arm,
    /// Whether later windows see the dextrose given (R6); off for the paper's controller, so
    /// that `--controller paper` stays the paper's method and reproduces its tables.
    dextrose_in_windows: bool,
    /// The dextrose boluses given, `(t_h, grams)`, for the windows' requests.
    dextrose: Vec<(f64, f64)>,
}

impl<'a> Course<'a> {
    /// A patient at time 0: the first BG read, the group's feed as nutrition, `insulin` so far,
    /// meter stream 0, and an empty arm.
    fn admit(
        spec: &'a PatientSpec,
        schedule: &'a Schedule,
        chart: &'a Chart,
        measurement: Measurement,
        insulin: StepFunction,
    ) -> Self {
        let (weight, carbs) = (spec.params.weight_kg, schedule.carbs_g_per_l);
        let feed = &schedule.feed_ml_per_h;
        let nutrition = StepFunction {
            initial: nutrition_mg_dl_per_h(feed.initial, carbs, weight),
            changes: feed.changes.iter().map(|&(t, f)| (t, nutrition_mg_dl_per_h(f, carbs, weight))).collect(),
        };
        let mut course = Course {
            spec,
            schedule,
            chart,
            patient: VirtualPatient::new(spec.params, spec.g0_mg_dl),
            glucose: Vec::new(),
            insulin,
            nutrition,
            meter: Meter { cv: measurement.meter_cv, bias: measurement.meter_bias, rng: stream(spec.noise_seed, 0, 0) },
            dextrose_in_windows: false,
            dextrose: Vec::new(),
            arm: Arm::default(),
        };
        course.glucose.push(Observation { t_h: 0.0, glucose_mg_dl: course.meter.read(spec.g0_mg_dl) });
        course
    }

    /// An arm starting from this course's state, with meter stream `k` of the patient.
    fn fork(&self, k: u64) -> Self {
        Course {
            spec: self.spec,
            schedule: self.schedule,
            chart: self.chart,
            patient: self.patient.clone(),
            glucose: self.glucose.clone(),
            insulin: self.insulin.clone(),
            nutrition: self.nutrition.clone(),
            meter: Meter {
                cv: self.meter.cv,
                bias: self.meter.bias,
                rng: ChaCha8Rng::seed_from_u64(self.spec.noise_seed.wrapping_add(k)),
            },
            arm: self.arm.clone(),
            dextrose_in_windows: self.dextrose_in_windows,
            dextrose: self.dextrose.clone(),
        }
    }

    /// The clock time of `t_h` on the trial's axis (the trial starts at the Unix epoch).
    fn at(t_h: f64) -> OffsetDateTime {
        OffsetDateTime::UNIX_EPOCH + time::Duration::seconds_f64((t_h * 3600.0).round())
    }

    fn window(&self, t_h: f64) -> Window {
        Window::from_history(
            &format!("virtual-{}", self.spec.id),
            self.chart.id(),
            Self::at(t_h),
            t_h,
            self.spec.params.weight_kg,
            &self.glucose,
            &self.insulin,
            &self.nutrition,
            &self.schedule.feed_ml_per_h,
        )
        .with_dextrose_boluses(t_h, &self.dextrose)
    }

    /// The window at `t_h` as a caller would send it: the last 24 h of BG, the insulin and feed
    /// rates in force at the window's start and their changes, and, when this arm records it,
    /// the dextrose given. `patient_id` names the patient's course (one per chart and arm).
    fn request(&self, t_h: f64, patient_id: String) -> WindowRequest {
        let start = t_h - crate::sim::cohort::WINDOW_H;
        let time = |t: f64| rfc3339(Self::at(t));
        // The value in force at the start, then each change; two that fall in one second of
        // the clock (a change at the window's start) are one record, the later value.
        let records = |f: &StepFunction| -> Vec<(f64, f64)> {
            let mut out: Vec<(f64, f64)> = Vec::new();
            for (t, v) in std::iter::once((start, f.value_at(start)))
                .chain(f.changes.iter().copied().filter(|&(t, _)| t > start && t <= t_h))
            {
                match out.last_mut() {
                    Some(last) if Self::at(last.0) == Self::at(t) => last.1 = v,
                    _ => out.push((t, v)),
                }
            }
            out
        };
        WindowRequest {
            patient_id,
            decision_time: time(t_h),
            protocol: self.chart.id().to_string(),
            weight_kg: Some(self.spec.params.weight_kg),
            target_mg_dl: None,
            glucose: {
                // Two readings in one second of the clock (a training sample at the end of the
                // training window) are one record, the later, as a meter's interface would send.
                let mut kept: Vec<&Observation> = Vec::new();
                for o in self.glucose.iter().filter(|o| o.t_h >= start && o.t_h <= t_h) {
                    match kept.last_mut() {
                        Some(last) if Self::at(last.t_h) == Self::at(o.t_h) => *last = o,
                        _ => kept.push(o),
                    }
                }
                kept.into_iter()
                    .map(|o| GlucoseRecord {
                        time: time(o.t_h),
                        value: o.glucose_mg_dl,
                        unit: "mg/dL".into(),
                        source: None,
                    })
                    .collect()
            },
            insulin: records(&self.insulin)
                .into_iter()
                .map(|(t, rate_u_per_h)| InsulinRecord { time: time(t), rate_u_per_h, source: None })
                .collect(),
            nutrition: records(&self.schedule.feed_ml_per_h)
                .into_iter()
                .map(|(t, rate_ml_per_h)| NutritionRecord {
                    time: time(t),
                    rate_ml_per_h,
                    carbs_g_per_l: Some(self.schedule.carbs_g_per_l),
                    source: None,
                    planned: false,
                    route: None,
                })
                .collect(),
            dextrose: self
                .dextrose
                .iter()
                .filter(|&&(t, _)| t >= start && t <= t_h)
                .map(|&(t, grams)| DextroseRecord {
                    time: Some(time(t)),
                    grams: Some(grams),
                    start: None,
                    end: None,
                    grams_per_h: None,
                    source: None,
                })
                .collect(),
            ..Default::default()
        }
    }

    fn measure(&mut self, t_h: f64, evaluation: bool) {
        self.patient.advance_through(t_h, &self.insulin, &self.schedule.feed_ml_per_h, self.schedule.carbs_g_per_l);
        let bg = self.meter.read(self.patient.glucose_mg_dl());
        self.glucose.push(Observation { t_h, glucose_mg_dl: bg });
        if evaluation {
            self.arm.eval_times_h.push(t_h);
            self.arm.eval_bg_mg_dl.push(bg);
        }
    }

    /// Reads the patient's BG at `t_h` as an evaluation value only: scored with the others,
    /// never in the window the controller sees, and not a BG check
    /// ([`Arm::scored_unmeasured`]).
    fn score_only(&mut self, t_h: f64) {
        self.patient.advance_through(t_h, &self.insulin, &self.schedule.feed_ml_per_h, self.schedule.carbs_g_per_l);
        let bg = self.meter.read(self.patient.glucose_mg_dl());
        self.arm.eval_times_h.push(t_h);
        self.arm.eval_bg_mg_dl.push(bg);
        self.arm.scored_unmeasured += 1;
    }

    /// A decision that falls back to the chart on a reading the chart has acted on already:
    /// the rate in force runs on, recorded as a fallback.
    fn keep_rate(&mut self, t_h: f64) {
        self.arm.interventions.push(Intervention {
            t_h,
            rate_u_per_h: self.insulin.value_at(t_h),
            dextrose_g: None,
            fallback: true,
            equilibrium_cap_u_per_h: None,
            surprise: false,
            next_check_h: None,
            held_by: None,
        });
    }

    fn set_rate(&mut self, t_h: f64, rate: f64) {
        self.insulin.set_from(t_h, rate);
    }

    /// Applies a chart's advice at `t_h`: rate or hold, and dextrose.
    /// One decision of the chart at `t_h` on this course's window: its rate applied and the
    /// next BG measured (an evaluation value when `evaluation`). The next check's time, or
    /// `None` (nothing applied) when it falls after `end_h`.
    fn chart_step(&mut self, t_h: f64, end_h: f64, evaluation: bool) -> Result<Option<f64>, TrialError> {
        let w = self.window(t_h);
        let input = ChartInput::from_history(&w.data.glucose, &w.data.insulin_u_per_h, w.start_h(), 0.0)
            .ok_or(AdviceError::NoGlucose)?;
        let advice = self.chart.advise(&input)?;
        let next = ((t_h + advice.next_check_after_h) * 60.0).round() / 60.0;
        if next > end_h + 1e-9 {
            return Ok(None);
        }
        self.apply_chart(t_h, &advice, false);
        self.measure(next, evaluation);
        Ok(Some(next))
    }

    fn apply_chart(&mut self, t_h: f64, advice: &ChartAdvice, fallback: bool) {
        self.set_rate(t_h, advice.rate_u_per_h);
        if let Some(Hold::Timed { minutes, then_rate_u_per_h }) = advice.hold {
            self.insulin.set_from(t_h + minutes / 60.0, then_rate_u_per_h);
        }
        self.give_dextrose(t_h, advice.dextrose_g);
        self.arm.interventions.push(Intervention {
            t_h,
            rate_u_per_h: advice.rate_u_per_h,
            dextrose_g: advice.dextrose_g,
            fallback,
            equilibrium_cap_u_per_h: None,
            surprise: false,
            next_check_h: None,
            held_by: None,
        });
    }

    /// Gives the chart's dextrose at `t_h`, and records it as the service's windows do
    /// (`risk-aware.md` R6): later decisions see it as glucose input (its grams over a minute,
    /// in the model's glucose volume), so a BG read soon after a rescue is not taken as a
    /// steady state. The decision that gives it already starts its forecast from the rise.
    fn give_dextrose(&mut self, t_h: f64, grams: Option<f64>) {
        if let Some(g) = grams {
            self.patient.give_dextrose(g);
            if !self.dextrose_in_windows {
                return;
            }
            self.dextrose.push((t_h, g));
            let spread = crate::window::DEXTROSE_BOLUS_SPREAD_H;
            let per_h = crate::units::dextrose_rise_mg_dl(g, self.spec.params.weight_kg) / spread;
            self.nutrition.add_between(t_h, t_h + spread, per_h);
        }
    }
}

/// Runs the chart's arm and one arm per controller in `controllers` for one patient under one
/// chart.
pub fn run_patient(
    spec: &PatientSpec,
    schedule: &Schedule,
    chart: &Chart,
    controllers: &[AdviceSettings],
    measurement: Measurement,
) -> Result<PatientOutcome, TrialError> {
    let end_h = 2.0 * WINDOW_H;
    let training_insulin = StepFunction {
        initial: schedule.insulin_u_per_h.initial,
        changes: schedule.insulin_u_per_h.changes.iter().copied().filter(|&(t, _)| t < WINDOW_H).collect(),
    };

    // The training window, shared by both arms, ending with a BG at its end.
    let mut course = Course::admit(spec, schedule, chart, measurement, training_insulin);
    for &t in spec.bg_times_h.iter().skip(1) {
        course.measure(t, false);
    }
    course.measure(WINDOW_H, false);
    let training_bg = course.glucose.clone();

    // Protocol arm.
    let mut p = course.fork(1);
    let mut t = WINDOW_H;
    while let Some(next) = p.chart_step(t, end_h, true)? {
        t = next;
    }
    let final_h = t;

    // Controller arms: the protocol's times plus the nutrition changes before the final time.
    let mut times: Vec<f64> = p.arm.interventions.iter().map(|i| i.t_h).collect();
    times.extend(schedule.feed_ml_per_h.change_times_between(WINDOW_H, final_h));
    times.sort_by(f64::total_cmp);
    times.dedup_by(|a, b| (*a - *b).abs() < 1e-9);
    let chart_times: Vec<f64> = p.arm.interventions.iter().map(|i| i.t_h).collect();
    let controller_arms = controller_arms(&course, chart, controllers, &times, &chart_times, final_h, measurement)?;

    p.arm.insulin_u_per_h = p.insulin.clone();
    Ok(PatientOutcome {
        id: spec.id,
        group: spec.group,
        protocol: chart.id().to_string(),
        training_bg,
        protocol_arm: p.arm,
        controller_arms,
    })
}

/// One arm per controller from the shared state `course`, each with its own meter stream.
fn controller_arms(
    course: &Course<'_>,
    chart: &Chart,
    controllers: &[AdviceSettings],
    times: &[f64],
    chart_times: &[f64],
    final_h: f64,
    measurement: Measurement,
) -> Result<Vec<ControllerArm>, TrialError> {
    controllers
        .iter()
        .map(|settings| {
            let kind = settings.controller.kind();
            // Each controller has its own meter stream, whichever others run.
            let mut fork = course.fork(kind.stream());
            fork.dextrose_in_windows = kind.sees_dextrose();
            let arm = controller_arm(fork, chart, settings, times, chart_times, final_h, measurement)?;
            Ok(ControllerArm { controller: kind, arm })
        })
        .collect()
}

/// A new admission under one chart: the chart doses from the first BG at admission (time 0);
/// the controller arms take over at the chart's first intervention at or after `admission_h`
/// hours, from the same state and records, so that their windows hold only those hours of
/// data. Every arm is evaluated on the values measured after the switch, up to 24 h after
/// `admission_h`. The group's training insulin and the patient's training BG times are not
/// used: the chart decides both from admission on.
pub fn run_admission(
    spec: &PatientSpec,
    schedule: &Schedule,
    chart: &Chart,
    controllers: &[AdviceSettings],
    measurement: Measurement,
    admission_h: f64,
) -> Result<PatientOutcome, TrialError> {
    let end_h = admission_h + WINDOW_H;
    let mut p = Course::admit(spec, schedule, chart, measurement, StepFunction::constant(0.0));
    // The chart's arm from admission; the state at the switch is kept for the controllers.
    let mut switch: Option<(f64, Course<'_>)> = None;
    let mut t = 0.0;
    loop {
        if switch.is_none() && t >= admission_h - 1e-9 {
            let mut at_switch = p.fork(0);
            at_switch.arm.interventions.clear();
            switch = Some((t, at_switch));
        }
        match p.chart_step(t, end_h, switch.is_some())? {
            Some(next) => t = next,
            None => break,
        }
    }
    let final_h = t;
    let training_bg: Vec<Observation> = match &switch {
        Some((_, c)) => c.glucose.clone(),
        None => p.glucose.clone(),
    };
    let controller_arms = match &switch {
        Some((t_switch, at_switch)) => {
            // The chart's times from the switch on, plus the nutrition changes in between.
            let mut times: Vec<f64> =
                p.arm.interventions.iter().map(|i| i.t_h).filter(|&x| x >= t_switch - 1e-9).collect();
            times.extend(schedule.feed_ml_per_h.change_times_between(*t_switch, final_h));
            times.sort_by(f64::total_cmp);
            times.dedup_by(|a, b| (*a - *b).abs() < 1e-9);
            let chart_times: Vec<f64> = p.arm.interventions.iter().map(|i| i.t_h).collect();
            controller_arms(at_switch, chart, controllers, &times, &chart_times, final_h, measurement)?
        }
        None => Vec::new(),
    };
    // The chart's arm counts, as the controllers' do, its interventions from the switch on.
    if let Some((t_switch, _)) = &switch {
        p.arm.interventions.retain(|i| i.t_h >= t_switch - 1e-9);
    }
    p.arm.insulin_u_per_h = p.insulin.clone();
    Ok(PatientOutcome {
        id: spec.id,
        group: spec.group,
        protocol: chart.id().to_string(),
        training_bg,
        protocol_arm: p.arm,
        controller_arms,
    })
}

/// One controller's arm from the shared state: decide at each of `times`, and at any earlier
/// check the controller asks for; measure at each next decision and at `final_h`, except, when
/// the measurement says so, at a decision time that is not one of `chart_times` (a nutrition
/// change), where the decision is from the forecast of the last BG.
fn controller_arm(
    mut l: Course<'_>,
    chart: &Chart,
    settings: &AdviceSettings,
    times: &[f64],
    chart_times: &[f64],
    final_h: f64,
    measurement: Measurement,
) -> Result<Arm, TrialError> {
    let mut late_check = measurement.late_check;
    let Some(&first) = times.first() else {
        l.arm.insulin_u_per_h = l.insulin.clone();
        return Ok(l.arm);
    };
    let mut t = first;
    // Whether the last BG was taken at this decision's time (else the decision is on a
    // nutrition change, from the forecast of an older one).
    let mut fresh = true;
    let measured_at = |x: f64| chart_times.iter().any(|&c| (c - x).abs() < 1e-9);
    loop {
        let scheduled = times.iter().copied().find(|&x| x > t + 1e-9).unwrap_or(final_h);
        // The controller is told when the next BG comes: the next decision under the paper's
        // design, else the chart's next time (a nutrition change cannot be known ahead).
        let next_bg = if measurement.bg_at_feed_changes {
            scheduled
        } else {
            times.iter().copied().find(|&x| x > t + 1e-9 && measured_at(x)).unwrap_or(final_h)
        };
        let w = l.window(t);
        let decision = decide_with_hold(&w, chart, settings, Some(next_bg - t), None)?;
        if let Some(fit) = &decision.fit {
            l.arm.fits += 1;
            l.arm.fits_at_bound +=
                usize::from(fit.warnings.iter().any(|w| matches!(w, crate::model::FitWarning::AtBound { .. })));
        }
        if measurement.keep_windows {
            l.arm.windows.push(w.clone());
            let course = format!("virtual-{}-{}-{}", l.spec.id, chart.id(), settings.controller.name());
            l.arm.requests.push(l.request(t, course));
        }
        let mut asked = None;
        match &decision.controller {
            Ok(advice) => {
                l.set_rate(t, advice.rate_u_per_h);
                // The chart's dextrose treats the reading it was decided on, once.
                let dextrose_g = decision.chart.dextrose_g.filter(|_| fresh);
                l.give_dextrose(t, dextrose_g);
                l.arm.interventions.push(Intervention {
                    t_h: t,
                    rate_u_per_h: advice.rate_u_per_h,
                    dextrose_g,
                    fallback: false,
                    equilibrium_cap_u_per_h: advice.bounds().map(|b| b.u_eq),
                    surprise: advice.surprise(),
                    next_check_h: Some(advice.next_check_after_h),
                    held_by: advice
                        .guards
                        .iter()
                        .find(|g| g.clinical() && !matches!(g, crate::control::Guard::Hypoglycaemia { .. }))
                        .map(|g| g.code()),
                });
                asked = Some(advice.next_check_after_h);
            }
            Err(_) if fresh => l.apply_chart(t, &decision.chart, true),
            // The chart has acted on this reading already: the rate in force runs on.
            Err(_) => l.keep_rate(t),
        }
        let early = asked.map(|h| ((t + h) * 60.0).round() / 60.0).filter(|&c| c < scheduled - 1e-9 && c > t);
        let mut next = early.unwrap_or(scheduled).min(final_h);
        let measured = measurement.bg_at_feed_changes || early.is_some() || next >= final_h - 1e-9 || measured_at(next);
        if !measured {
            // A nutrition change between checks: the arm decides there from the last BG's
            // forecast and takes none; the patient's BG there is still read and scored (never
            // shown to the controller, not a check), so that both designs are scored on the same
            // times.
            l.score_only(next);
            fresh = false;
            t = next;
            continue;
        }
        fresh = true;
        if let Some((after_h, delay_h)) = late_check.filter(|&(after_h, _)| next > after_h) {
            next = (next + delay_h).min(final_h);
            late_check = None;
            let _ = after_h;
        }
        l.measure(next, true);
        if let (Some(measured), Some(f)) = (l.glucose.last(), forecast_of(&decision, &w, settings, next - t)) {
            l.arm.forecasts.push(CheckedForecast {
                p_below_80: f.0,
                pit: f.1(measured.glucose_mg_dl),
                measured_mg_dl: measured.glucose_mg_dl,
                data_h: crate::advice::glucose_span_h(&w),
            });
        }
        if next >= final_h - 1e-9 {
            break;
        }
        t = next;
    }
    l.arm.insulin_u_per_h = l.insulin.clone();
    Ok(l.arm)
}

/// The decision's predicted chance of BG < 80 before the next check, and the forecast's CDF at
/// `after_h` under the rate given (with the uncertainty of insulin sensitivity), when the
/// controller advised.
#[allow(clippy::type_complexity)]
fn forecast_of(
    decision: &Decision,
    window: &Window,
    settings: &AdviceSettings,
    after_h: f64,
) -> Option<(f64, Box<dyn Fn(f64) -> f64>)> {
    let advice = decision.controller.as_ref().ok()?;
    let fit = decision.fit.as_ref()?;
    let estimate = decision.estimate?;
    let risk = decision.risk?;
    let belief = settings.controller.risk_settings();
    let mut start = estimate;
    if let Some(g) = decision.chart.dextrose_g {
        start.mean_mg_dl += crate::units::dextrose_bolus_forecast_rise_mg_dl(g, window.weight_kg);
    }
    let outlook = Outlook::new(
        fit.params,
        start,
        window.data.nutrition_mg_dl_per_h.value_at(0.0),
        decision.se_ln_beta.unwrap_or(0.0),
        decision.whole_fit.as_ref(),
        advice.surprise(),
        &belief,
    );
    let rate = StepFunction::constant(advice.rate_u_per_h);
    Some((risk.controller.p_below_80, Box::new(move |x| chance_below(&outlook, &rate, after_h, x))))
}
