//! The patient window: a validated 24 h history with units, on the decision time's axis.
//!
//! Parse, don't validate: [`Window::from_json`] (or [`Window::from_request`]) is the only way to
//! build a [`Window`], and it refuses anything the spec's rules (`spec/service.md` section 5)
//! refuse, naming every offending field by JSON pointer. A refused window changes nothing.
//!
//! On the window's axis, time is in hours relative to the decision time (negative in the past).
//! Only the 24 h before the decision time are used: older glucose values are ignored (and
//! counted in a warning), and the last insulin and nutrition records before the window's start
//! give the rates in force at that start.

mod error;
mod wire;

pub use error::{FieldIssue, WindowError, pointer};

pub use wire::{GlucoseRecord, InsulinRecord, NutritionRecord, TargetRequest, WindowRequest};

use serde::Serialize;
use time::OffsetDateTime;
use time::format_description::well_known::Rfc3339;

use crate::model::{Observation, PatientData, StepFunction};
use crate::protocol::{Charts, TargetRange};
use crate::units::{self, DEFAULT_CARBS_G_PER_L, DEFAULT_WEIGHT_KG};

/// Length of the window used for the fit (h): the paper's training window.
pub const WINDOW_H: f64 = 24.0;
/// Most records accepted in each of `glucose`, `insulin` and `nutrition`.
pub const MAX_RECORDS_PER_LIST: usize = 5_000;
/// Accepted BG range (mg/dL), after unit conversion.
pub const GLUCOSE_RANGE_MG_DL: (f64, f64) = (10.0, 1500.0);
/// Accepted insulin rates (U/h).
pub const INSULIN_RANGE_U_PER_H: (f64, f64) = (0.0, 100.0);
/// Accepted feed rates (mL/h).
pub const FEED_RANGE_ML_PER_H: (f64, f64) = (0.0, 500.0);
/// Accepted formula carbohydrate contents (g/L).
pub const CARBS_RANGE_G_PER_L: (f64, f64) = (0.0, 500.0);
/// Accepted body weights (kg).
pub const WEIGHT_RANGE_KG: (f64, f64) = (20.0, 350.0);
/// Accepted patient-specific targets (mg/dL): both ends inside this range.
pub const TARGET_RANGE_MG_DL: (f64, f64) = (70.0, 300.0);
/// Longest accepted `patient_id`.
pub const MAX_PATIENT_ID_LEN: usize = 128;

/// A warning about the window: the advice is still given.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Warning {
    /// Stable code.
    pub code: &'static str,
    /// Text for the clinician.
    pub message: String,
}

/// A validated patient window.
#[derive(Debug, Clone, PartialEq)]
pub struct Window {
    /// Opaque patient identifier.
    pub patient_id: String,
    /// The decision time: time 0 of the window's axis.
    pub decision_time: OffsetDateTime,
    /// The protocol id, known to the chart set it was validated against.
    pub protocol_id: String,
    /// Patient-specific target, if sent.
    pub target_override_mg_dl: Option<TargetRange>,
    /// Body weight used (kg), sent or defaulted.
    pub weight_kg: f64,
    /// Glucose (mg/dL) in the 24 h window, insulin (U/h) and nutrition (mg/dL/h), on the
    /// window's axis (h).
    pub data: PatientData,
    /// Feed rate (mL/h) on the window's axis, as recorded.
    pub feed_ml_per_h: StepFunction,
    /// Defaults applied and records ignored.
    pub warnings: Vec<Warning>,
}

impl Window {
    /// Parses and validates a JSON window.
    ///
    /// # Examples
    ///
    /// ```
    /// use glycemic_cds::{protocol::Charts, window::Window};
    /// let json = br#"{"patient_id": "p1", "decision_time": "2026-03-02T14:00:00Z", "protocol": "A",
    ///   "glucose": [{"time": "2026-03-02T13:55:00Z", "value": 10.4, "unit": "mmol/L"}]}"#;
    /// let w = Window::from_json(json, &Charts::shipped()).unwrap();
    /// assert!((w.data.glucose[0].glucose_mg_dl - 187.37).abs() < 0.01);
    /// assert_eq!(w.warnings[0].code, "defaults_applied"); // no weight: 70 kg
    /// ```
    pub fn from_json(bytes: &[u8], charts: &Charts) -> Result<Window, WindowError> {
        Window::from_request(parse_request(bytes)?, charts)
    }

    /// Validates a parsed request.
    pub fn from_request(req: WindowRequest, charts: &Charts) -> Result<Window, WindowError> {
        Validator { issues: Vec::new() }.window(req, charts)
    }

    /// The window at `decision_h` of a history on an absolute time axis (hours), for engine
    /// callers whose values are already checked (the trial, the retrospective evaluation): the
    /// 24 h before the decision, shifted so that the decision is time 0. Glucose and inputs
    /// after the decision are left out; the inputs in force at the window's start are kept.
    #[allow(clippy::too_many_arguments)]
    pub fn from_history(
        patient_id: &str,
        protocol_id: &str,
        decision_time: OffsetDateTime,
        decision_h: f64,
        weight_kg: f64,
        glucose: &[Observation],
        insulin_u_per_h: &StepFunction,
        nutrition_mg_dl_per_h: &StepFunction,
        feed_ml_per_h: &StepFunction,
    ) -> Window {
        let start = decision_h - WINDOW_H;
        let cut = |f: &StepFunction| StepFunction {
            initial: f.value_at(start),
            changes: f
                .changes
                .iter()
                .filter(|&&(t, _)| t > start && t <= decision_h)
                .map(|&(t, v)| (t - decision_h, v))
                .collect(),
        };
        Window {
            patient_id: patient_id.to_string(),
            decision_time,
            protocol_id: protocol_id.to_string(),
            target_override_mg_dl: None,
            weight_kg,
            data: PatientData {
                glucose: glucose
                    .iter()
                    .filter(|o| o.t_h >= start && o.t_h <= decision_h)
                    .map(|o| Observation { t_h: o.t_h - decision_h, glucose_mg_dl: o.glucose_mg_dl })
                    .collect(),
                insulin_u_per_h: cut(insulin_u_per_h),
                nutrition_mg_dl_per_h: cut(nutrition_mg_dl_per_h),
            },
            feed_ml_per_h: cut(feed_ml_per_h),
            warnings: Vec::new(),
        }
    }

    /// Start of the window on its axis (h): `-WINDOW_H`.
    pub fn start_h(&self) -> f64 {
        -WINDOW_H
    }

    /// The latest glucose value, if any.
    pub fn latest_glucose(&self) -> Option<Observation> {
        self.data.glucose.last().copied()
    }
}

/// Deserialises a request, turning serde's errors into field issues where it can.
pub fn parse_request(bytes: &[u8]) -> Result<WindowRequest, WindowError> {
    deserialize_with_pointer(bytes)
}

/// Deserialises any JSON body: malformed JSON is [`WindowError::Malformed`]; a wrong type, a
/// missing or unknown field is one issue at its JSON pointer.
pub fn deserialize_with_pointer<T: serde::de::DeserializeOwned>(bytes: &[u8]) -> Result<T, WindowError> {
    // Syntax first, so that a body that is not JSON is a 400 whatever fields it lacks.
    serde_json::from_slice::<serde::de::IgnoredAny>(bytes).map_err(|e| WindowError::Malformed(e.to_string()))?;
    let mut de = serde_json::Deserializer::from_slice(bytes);
    let value: T = serde_path_to_error::deserialize(&mut de).map_err(classify)?;
    de.end().map_err(|e| WindowError::Malformed(e.to_string()))?;
    Ok(value)
}

fn classify(e: serde_path_to_error::Error<serde_json::Error>) -> WindowError {
    let mut segments: Vec<String> = Vec::new();
    for seg in e.path().iter() {
        match seg {
            serde_path_to_error::Segment::Seq { index } => segments.push(index.to_string()),
            serde_path_to_error::Segment::Map { key } => segments.push(key.clone()),
            serde_path_to_error::Segment::Enum { variant } => segments.push(variant.clone()),
            serde_path_to_error::Segment::Unknown => {}
        }
    }
    let inner = e.into_inner();
    let text = inner.to_string();
    let message = text.split(" at line ").next().unwrap_or(&text).to_string();
    if message.starts_with("number out of range") {
        let p = pointer(segments.iter().map(String::as_str));
        return WindowError::single(p, "not_finite", "number is too large to be a finite value");
    }
    match inner.classify() {
        serde_json::error::Category::Data => {
            let (code, field) = if let Some(rest) = message.strip_prefix("missing field `") {
                ("required", rest.split('`').next().map(str::to_string))
            } else if let Some(rest) = message.strip_prefix("unknown field `") {
                ("unknown_field", rest.split('`').next().map(str::to_string))
            } else {
                ("wrong_type", None)
            };
            // serde_path_to_error already names an unknown field in the path; a missing one not.
            if let Some(f) = field
                && segments.last() != Some(&f)
            {
                segments.push(f);
            }
            WindowError::single(pointer(segments.iter().map(String::as_str)), code, message)
        }
        _ => WindowError::Malformed(text),
    }
}

/// Collects every issue of a request, then builds the window if there were none.
struct Validator {
    issues: Vec<FieldIssue>,
}

/// A record list's validated times: hours on the window's axis, `None` where invalid.
type Hours = Vec<Option<f64>>;

impl Validator {
    fn issue(&mut self, pointer: String, code: &'static str, message: impl Into<String>) {
        self.issues.push(FieldIssue { pointer, code, message: message.into() });
    }

    fn window(mut self, req: WindowRequest, charts: &Charts) -> Result<Window, WindowError> {
        let mut warnings = Vec::new();
        let mut defaults = Vec::new();

        let pid = req.patient_id.trim();
        if pid.is_empty() {
            self.issue("/patient_id".into(), "required", "patient_id is empty");
        } else if req.patient_id.chars().count() > MAX_PATIENT_ID_LEN {
            self.issue(
                "/patient_id".into(),
                "too_long",
                format!("patient_id is longer than {MAX_PATIENT_ID_LEN} characters"),
            );
        } else if req.patient_id.chars().any(char::is_control) {
            self.issue("/patient_id".into(), "invalid_characters", "patient_id contains control characters");
        }

        let decision = self.time("/decision_time".into(), &req.decision_time);
        let chart = charts.get(&req.protocol);
        if chart.is_none() {
            let known = charts.ids().join(", ");
            self.issue(
                "/protocol".into(),
                "unknown_protocol",
                format!("unknown protocol {:?}; known: {known}", req.protocol),
            );
        }

        let weight_kg = match req.weight_kg {
            None => {
                defaults.push(format!("weight_kg missing: {DEFAULT_WEIGHT_KG} kg assumed"));
                DEFAULT_WEIGHT_KG
            }
            Some(w) => {
                self.range("/weight_kg".into(), w, WEIGHT_RANGE_KG, "kg");
                w
            }
        };

        let target_override_mg_dl = req.target_mg_dl.map(|t| {
            let (lo, hi) = TARGET_RANGE_MG_DL;
            if !(t.low.is_finite() && t.high.is_finite() && lo <= t.low && t.low < t.high && t.high <= hi) {
                self.issue(
                    "/target_mg_dl".into(),
                    "invalid_target",
                    format!("target must have {lo} <= low < high <= {hi} mg/dL"),
                );
            }
            TargetRange { low: t.low, high: t.high }
        });

        // Times of each list, checked for offsets, order, duplicates and the decision time.
        let g_hours = self.list_times("glucose", req.glucose.iter().map(|r| r.time.as_str()), decision);
        let i_hours = self.list_times("insulin", req.insulin.iter().map(|r| r.time.as_str()), decision);
        let n_hours = self.list_times("nutrition", req.nutrition.iter().map(|r| r.time.as_str()), decision);

        let mut glucose_mg_dl = Vec::with_capacity(req.glucose.len());
        for (k, r) in req.glucose.iter().enumerate() {
            let mg_dl = match r.unit.as_str() {
                "mg/dL" => Some(r.value),
                "mmol/L" => Some(units::mmol_l_to_mg_dl(r.value)),
                other => {
                    self.issue(
                        format!("/glucose/{k}/unit"),
                        "unknown_unit",
                        format!("unit {other:?} is not \"mg/dL\" or \"mmol/L\""),
                    );
                    None
                }
            };
            if let Some(v) = mg_dl
                && self.finite_nonneg(format!("/glucose/{k}/value"), r.value)
                && !(GLUCOSE_RANGE_MG_DL.0..=GLUCOSE_RANGE_MG_DL.1).contains(&v)
            {
                self.issue(
                    format!("/glucose/{k}/value"),
                    "out_of_range",
                    format!("BG {v:.1} mg/dL is outside {}-{} mg/dL", GLUCOSE_RANGE_MG_DL.0, GLUCOSE_RANGE_MG_DL.1),
                );
            }
            glucose_mg_dl.push(mg_dl.unwrap_or(f64::NAN));
        }
        if req.glucose.is_empty() {
            self.issue("/glucose".into(), "no_glucose", "the window has no glucose value");
        }
        for (k, r) in req.insulin.iter().enumerate() {
            self.range(format!("/insulin/{k}/rate_u_per_h"), r.rate_u_per_h, INSULIN_RANGE_U_PER_H, "U/h");
        }
        let mut carbs_defaulted = 0;
        for (k, r) in req.nutrition.iter().enumerate() {
            self.range(format!("/nutrition/{k}/rate_ml_per_h"), r.rate_ml_per_h, FEED_RANGE_ML_PER_H, "mL/h");
            match r.carbs_g_per_l {
                Some(c) => self.range(format!("/nutrition/{k}/carbs_g_per_l"), c, CARBS_RANGE_G_PER_L, "g/L"),
                None => carbs_defaulted += 1,
            }
        }
        if carbs_defaulted > 0 {
            defaults.push(format!(
                "carbs_g_per_l missing on {carbs_defaulted} nutrition record(s): {DEFAULT_CARBS_G_PER_L} g/L assumed"
            ));
        }

        // With all fields valid, the 24 h cut.
        let in_window = |t: f64| t >= -WINDOW_H;
        if self.issues.is_empty() && !g_hours.iter().flatten().any(|&t| in_window(t)) {
            self.issue("/glucose".into(), "no_glucose_in_window", "no glucose value in the 24 h before decision_time");
        }
        if !self.issues.is_empty() {
            return Err(WindowError::Invalid(self.issues));
        }
        let hours = |h: &Hours| -> Vec<f64> { h.iter().map(|t| t.unwrap_or(f64::NAN)).collect() };
        let (g_hours, i_hours, n_hours) = (hours(&g_hours), hours(&i_hours), hours(&n_hours));

        let glucose: Vec<Observation> = g_hours
            .iter()
            .zip(&glucose_mg_dl)
            .filter(|(t, _)| in_window(**t))
            .map(|(&t_h, &glucose_mg_dl)| Observation { t_h, glucose_mg_dl })
            .collect();
        let old_glucose = g_hours.len() - glucose.len();
        let insulin = step_function(&i_hours, req.insulin.iter().map(|r| r.rate_u_per_h));
        let feed = step_function(&n_hours, req.nutrition.iter().map(|r| r.rate_ml_per_h));
        let nutrition = step_function(
            &n_hours,
            req.nutrition.iter().map(|r| {
                units::nutrition_mg_dl_per_h(
                    r.rate_ml_per_h,
                    r.carbs_g_per_l.unwrap_or(DEFAULT_CARBS_G_PER_L),
                    weight_kg,
                )
            }),
        );
        let old_insulin = i_hours.iter().filter(|&&t| !in_window(t)).count().saturating_sub(1);
        let old_feed = n_hours.iter().filter(|&&t| !in_window(t)).count().saturating_sub(1);
        if old_glucose + old_insulin + old_feed > 0 {
            warnings.push(Warning {
                code: "records_outside_window",
                message: format!(
                    "ignored as older than 24 h before decision_time: {old_glucose} glucose, {old_insulin} insulin and {old_feed} nutrition record(s)"
                ),
            });
        }
        for (name, times, unit) in [("insulin", &i_hours, "U/h"), ("nutrition", &n_hours, "mL/h")] {
            match times.first() {
                None if name == "nutrition" => defaults.push("no nutrition records: 0 mL/h assumed".into()),
                Some(&t) if t > -WINDOW_H => warnings.push(Warning {
                    code: "inputs_assumed_zero",
                    message: format!(
                        "no {name} record at or before the window start: 0 {unit} assumed until the first record"
                    ),
                }),
                _ => {}
            }
        }
        if !defaults.is_empty() {
            warnings.insert(0, Warning { code: "defaults_applied", message: defaults.join("; ") });
        }

        Ok(Window {
            patient_id: req.patient_id,
            decision_time: decision.unwrap_or(OffsetDateTime::UNIX_EPOCH),
            protocol_id: req.protocol,
            target_override_mg_dl,
            weight_kg,
            data: PatientData { glucose, insulin_u_per_h: insulin, nutrition_mg_dl_per_h: nutrition },
            feed_ml_per_h: feed,
            warnings,
        })
    }

    fn time(&mut self, pointer: String, text: &str) -> Option<OffsetDateTime> {
        match OffsetDateTime::parse(text, &Rfc3339) {
            Ok(t) => Some(t),
            Err(_) => {
                if looks_like_local_time(text) {
                    self.issue(
                        pointer,
                        "time_without_offset",
                        format!("time {text:?} has no UTC offset (add Z or +hh:mm)"),
                    );
                } else {
                    self.issue(pointer, "invalid_time", format!("time {text:?} is not an RFC 3339 timestamp"));
                }
                None
            }
        }
    }

    fn list_times<'a>(
        &mut self,
        list: &str,
        times: impl ExactSizeIterator<Item = &'a str>,
        decision: Option<OffsetDateTime>,
    ) -> Hours {
        if times.len() > MAX_RECORDS_PER_LIST {
            self.issue(
                format!("/{list}"),
                "too_many_records",
                format!("more than {MAX_RECORDS_PER_LIST} {list} records"),
            );
            return Vec::new();
        }
        let mut out = Vec::with_capacity(times.len());
        let mut previous: Option<OffsetDateTime> = None;
        for (k, text) in times.enumerate() {
            let at = format!("/{list}/{k}/time");
            let Some(t) = self.time(at.clone(), text) else {
                out.push(None);
                continue;
            };
            if let Some(p) = previous {
                if t < p {
                    self.issue(
                        at.clone(),
                        "unsorted_times",
                        format!("{list} records must be in time order; this one is earlier than the one before"),
                    );
                } else if t == p {
                    self.issue(at.clone(), "duplicate_time", format!("two {list} records at the same time"));
                }
            }
            previous = Some(t);
            let Some(d) = decision else {
                out.push(None);
                continue;
            };
            if t > d {
                self.issue(at, "after_decision_time", format!("{list} record after decision_time"));
            }
            out.push(Some((t - d).as_seconds_f64() / 3600.0));
        }
        out
    }

    fn finite_nonneg(&mut self, pointer: String, x: f64) -> bool {
        if !x.is_finite() {
            self.issue(pointer, "not_finite", "value is not a finite number");
            false
        } else if x < 0.0 {
            self.issue(pointer, "negative", format!("value {x} is negative"));
            false
        } else {
            true
        }
    }

    fn range(&mut self, pointer: String, x: f64, (lo, hi): (f64, f64), unit: &str) {
        if self.finite_nonneg(pointer.clone(), x) && !(lo..=hi).contains(&x) {
            self.issue(pointer, "out_of_range", format!("value {x} {unit} is outside {lo}-{hi} {unit}"));
        }
    }
}

/// A step function on the window's axis from records at `hours`: the last record before the
/// window's start gives the rate in force at the start (0 if none).
fn step_function(hours: &[f64], values: impl Iterator<Item = f64>) -> StepFunction {
    let mut f = StepFunction::constant(0.0);
    for (&t, v) in hours.iter().zip(values) {
        if t < -WINDOW_H {
            f.initial = v;
        } else {
            f.changes.push((t, v));
        }
    }
    f
}

/// A date-time without an offset, such as `2026-03-02T14:00:00` or `2026-03-02 14:00`.
fn looks_like_local_time(text: &str) -> bool {
    let b = text.as_bytes();
    let date_ok = b.len() >= 16
        && b[..4].iter().all(u8::is_ascii_digit)
        && b[4] == b'-'
        && b[7] == b'-'
        && matches!(b[10], b'T' | b't' | b' ');
    date_ok && !text[11..].contains(['Z', 'z', '+', '-'])
}

#[cfg(test)]
mod tests;
