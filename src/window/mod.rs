//! The patient window: a validated 24 h history with units, on the decision time's axis.
//!
//! Parse, don't validate: from outside, [`Window::from_json`] (or [`Window::from_request`]) is
//! the way to build a [`Window`], and it refuses anything the spec's rules (`spec/service.md`
//! section 5) refuse, naming every offending field by JSON pointer. A refused window changes
//! nothing. [`Window::from_history`] skips validation and is for engine callers (the trial, the
//! retrospective evaluation) whose values were checked when they were made or loaded.
//!
//! Values that are in range but implausible for their unit are refused too: glucose labelled
//! mg/dL that reads like mmol/L (`likely_mmol_per_l`), and the reverse (`likely_mg_per_dl`).
//!
//! On the window's axis, time is in hours relative to the decision time (negative in the past).
//! Only the 24 h before the decision time are used: older glucose values are ignored (and
//! counted in a warning), and the last insulin and nutrition records before the window's start
//! give the rates in force at that start.

mod error;
mod readings;
mod wire;

pub use error::{FieldIssue, WindowError, pointer};
pub use readings::{JUMP_MG_DL, JUMP_SHARE, jumps};

pub use wire::{
    BolusRecord, Condition, DextroseRecord, GlucoseRecord, InsulinRecord, NutritionRecord, NutritionRoute,
    RecordSource, SubcutaneousKind, SubcutaneousRecord, TargetRequest, WindowRequest,
};

use serde::Serialize;
use time::OffsetDateTime;
use time::format_description::well_known::Rfc3339;

use crate::model::{Observation, PatientData, StepFunction};
pub use crate::units::GlucoseUnit;
use crate::units::TargetRange;
use crate::units::{self, DEFAULT_CARBS_G_PER_L, DEFAULT_WEIGHT_KG};

/// Length of the window used for the fit (h): the paper's training window.
pub const WINDOW_H: f64 = 24.0;
/// Most records accepted in each of `glucose`, `insulin` and `nutrition`.
pub const MAX_RECORDS_PER_LIST: usize = 5_000;
pub use crate::units::GLUCOSE_RANGE_MG_DL;
/// Accepted insulin rates (U/h).
pub const INSULIN_RANGE_U_PER_H: (f64, f64) = (0.0, 100.0);
/// Accepted feed rates (mL/h).
pub const FEED_RANGE_ML_PER_H: (f64, f64) = (0.0, 500.0);
/// Accepted formula carbohydrate contents (g/L).
pub const CARBS_RANGE_G_PER_L: (f64, f64) = (0.0, 500.0);
/// Accepted dextrose boluses (g): a 25 g D50 rescue, up to four of them at once.
pub const DEXTROSE_BOLUS_RANGE_G: (f64, f64) = (0.0, 100.0);
/// Accepted dextrose infusion rates (g/h): D50 at 100 mL/h is 50 g/h.
pub const DEXTROSE_INFUSION_RANGE_G_PER_H: (f64, f64) = (0.0, 60.0);
/// A bolus enters the model as an infusion of its grams over this long (h): one minute, so
/// that fit, forecast and risk see it through the nutrition term exactly as they see feeds
/// (the rise it gives is within 1% of an instantaneous one for gamma up to 1/h).
pub const DEXTROSE_BOLUS_SPREAD_H: f64 = 1.0 / 60.0;
/// Accepted body weights (kg).
pub const WEIGHT_RANGE_KG: (f64, f64) = (20.0, 350.0);
/// Accepted patient-specific targets (mg/dL): both ends inside this range.
pub const TARGET_RANGE_MG_DL: (f64, f64) = (70.0, 300.0);
/// Longest accepted `patient_id`.
pub const MAX_PATIENT_ID_LEN: usize = 128;
/// Accepted IV insulin boluses (U): above 0, at most this.
pub const INSULIN_BOLUS_RANGE_U: (f64, f64) = (0.0, 50.0);
/// Accepted subcutaneous doses (U): above 0, at most this.
pub const SUBCUTANEOUS_RANGE_U: (f64, f64) = (0.0, 300.0);
/// An insulin bolus enters the model as its units over this long (h), as a dextrose bolus does.
pub const INSULIN_BOLUS_SPREAD_H: f64 = 1.0 / 60.0;
/// A planned nutrition change may lie this far after the decision time (h) (S3).
pub const PLANNED_NUTRITION_AHEAD_H: f64 = 2.0;
/// A charted insulin rate more than this many times the highest other rate in the window ...
pub const IMPLAUSIBLE_RATE_FACTOR: f64 = 3.0;
/// ... and above this (U/h) is questioned as a likely slip, as is any rate above the cap
/// (`docs/design/clinical-rules.md`, "A record that cannot be right").
pub const IMPLAUSIBLE_RATE_ABOVE_U_PER_H: f64 = 10.0;
/// A nutrition rate above this (mL/h) is questioned.
pub const IMPLAUSIBLE_FEED_ABOVE_ML_PER_H: f64 = 250.0;
/// A dextrose infusion above this (g/h) is questioned.
pub const IMPLAUSIBLE_DEXTROSE_ABOVE_G_PER_H: f64 = 50.0;
/// Readings closer than this (h) are taken at the same minute: merged or averaged (S6).
pub const SAME_MINUTE_H: f64 = 1.0 / 60.0;

/// Why a patient id given to look a patient up (a list's filter, a page's address) cannot be
/// one the service stores: windows are refused with such ids, so no query is sent for them.
pub fn patient_id_lookup_issue(id: &str) -> Option<&'static str> {
    if id.is_empty() || id.chars().count() > MAX_PATIENT_ID_LEN {
        Some("a patient id is 1-128 characters")
    } else if id.chars().any(char::is_control) {
        Some("a patient id has no control characters")
    } else {
        None
    }
}

/// The protocol ids a window may name: validation needs to know them, not the charts.
pub trait KnownProtocols {
    /// True when `id` names a loaded protocol.
    fn knows(&self, id: &str) -> bool;
    /// Every loaded id, for the refusal's message.
    fn known(&self) -> Vec<&str>;
}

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
    /// Feed rate (mL/h) on the window's axis, as recorded (planned changes included).
    pub feed_ml_per_h: StepFunction,
    /// Nutrition (mg/dL/h) without the one-minute pulses of dextrose boluses: feeds and
    /// infusions, planned changes included. What a nutrition cut is read from (S3).
    pub sustained_nutrition_mg_dl_per_h: StepFunction,
    /// IV insulin boluses on the window's axis: model input beside the infusion, never a rate
    /// in force.
    pub insulin_boluses: Vec<Bolus>,
    /// Subcutaneous insulin given (S7).
    pub subcutaneous_insulin: Vec<SubcutaneousDose>,
    /// Times (h) dextrose was given: boluses and infusion starts.
    pub dextrose_given_h: Vec<f64>,
    /// Readings sent at the same minute, merged or averaged into one (S6).
    pub merged_readings: Vec<MergedReadings>,
    /// The glucose unit of the latest reading as sent: what a nurse's surface shows.
    pub glucose_unit_sent: GlucoseUnit,
    /// Records that cannot be right (a decimal slip on a pump): left out of every input and
    /// named, the first thing a nurse reads.
    pub implausible_records: Vec<ImplausibleRecord>,
    /// The route of nutrition from each record's time on (h), as sent: how a stop is worded.
    pub nutrition_routes: Vec<(f64, NutritionRoute)>,
    /// When dextrose infusions ended (h).
    pub dextrose_infusion_ends_h: Vec<f64>,
    /// Defaults applied and records ignored.
    pub warnings: Vec<Warning>,
}

/// What kind of record could not be right.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RecordKind {
    /// An IV insulin rate (U/h).
    InsulinRate,
    /// A nutrition rate (mL/h).
    NutritionRate,
    /// A dextrose infusion (g/h).
    DextroseRate,
}

/// A record left out as implausible.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImplausibleRecord {
    /// Which record.
    pub kind: RecordKind,
    /// Its value as charted (U/h, mL/h or g/h).
    pub value: f64,
    /// Its time (h on the window's axis; before the window's start for the rate in force then).
    pub t_h: f64,
    /// The highest plausible insulin rate in the window (U/h), for an insulin record.
    pub highest_plausible_u_per_h: f64,
}

impl ImplausibleRecord {
    /// Stable code of the warning.
    pub fn code(&self) -> &'static str {
        match self.kind {
            RecordKind::InsulinRate => "confirm_insulin_rate",
            RecordKind::NutritionRate => "confirm_nutrition_rate",
            RecordKind::DextroseRate => "confirm_dextrose_rate",
        }
    }
}

/// An IV insulin bolus on the window's axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bolus {
    /// When it was given (h).
    pub t_h: f64,
    /// Units.
    pub units: f64,
}

/// A subcutaneous dose on the window's axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SubcutaneousDose {
    /// When it was given (h; may be before the window's start).
    pub t_h: f64,
    /// Units.
    pub units: f64,
    /// How long it acts.
    pub kind: SubcutaneousKind,
}

impl SubcutaneousDose {
    /// True while the dose still acts at `t_h`.
    pub fn acting_at(&self, t_h: f64) -> bool {
        t_h >= self.t_h && t_h < self.t_h + self.kind.acting_h()
    }
}

/// Readings sent at one minute and kept as one (S6).
#[derive(Debug, Clone, PartialEq)]
pub struct MergedReadings {
    /// The kept reading's time (h): the first of the group's.
    pub t_h: f64,
    /// The values sent (mg/dL), in the order sent.
    pub values_mg_dl: Vec<f64>,
}

impl MergedReadings {
    /// True when every value was the same: a duplicate, not two measurements.
    pub fn identical(&self) -> bool {
        self.values_mg_dl.windows(2).all(|w| (w[0] - w[1]).abs() < 1e-9)
    }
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
    pub fn from_json(bytes: &[u8], protocols: &impl KnownProtocols) -> Result<Window, WindowError> {
        Window::from_request(parse_request(bytes)?, protocols)
    }

    /// Validates a parsed request.
    pub fn from_request(req: WindowRequest, protocols: &impl KnownProtocols) -> Result<Window, WindowError> {
        Validator { issues: Vec::new(), simultaneous: Vec::new() }.window(req, protocols)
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
            sustained_nutrition_mg_dl_per_h: cut(nutrition_mg_dl_per_h),
            insulin_boluses: Vec::new(),
            subcutaneous_insulin: Vec::new(),
            dextrose_given_h: Vec::new(),
            merged_readings: Vec::new(),
            glucose_unit_sent: GlucoseUnit::MgDl,
            implausible_records: Vec::new(),
            nutrition_routes: Vec::new(),
            dextrose_infusion_ends_h: Vec::new(),
            warnings: Vec::new(),
        }
    }

    /// Records dextrose boluses `(t_h, grams)` on the history's axis (the one
    /// [`Window::from_history`] was cut from, with its decision at `decision_h`) that the
    /// nutrition already carries as one-minute pulses: their times are kept, and the sustained
    /// nutrition leaves the pulses out.
    pub fn with_dextrose_boluses(mut self, decision_h: f64, boluses: &[(f64, f64)]) -> Window {
        for &(t, grams) in boluses {
            let t_h = t - decision_h;
            if !(-WINDOW_H..=0.0).contains(&t_h) {
                continue;
            }
            self.dextrose_given_h.push(t_h);
            let per_h = units::dextrose_rise_mg_dl(grams, self.weight_kg) / DEXTROSE_BOLUS_SPREAD_H;
            self.sustained_nutrition_mg_dl_per_h.add_between(t_h, t_h + DEXTROSE_BOLUS_SPREAD_H, -per_h);
        }
        self
    }

    /// The insulin the model sees (U/h): the infusion, with each bolus as its units over
    /// [`INSULIN_BOLUS_SPREAD_H`].
    pub fn model_insulin_u_per_h(&self) -> StepFunction {
        let mut f = self.data.insulin_u_per_h.clone();
        for b in &self.insulin_boluses {
            // A bolus at the decision itself is spread over the minute before it.
            let start = b.t_h.min(-INSULIN_BOLUS_SPREAD_H);
            f.add_between(start, start + INSULIN_BOLUS_SPREAD_H, b.units / INSULIN_BOLUS_SPREAD_H);
        }
        f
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

/// Deserialises any JSON body in one pass: malformed JSON is [`WindowError::Malformed`]; a wrong
/// type, a missing or unknown field is one issue at its JSON pointer, in words a user
/// understands. Only on failure is the body read a second time, to tell a body that is not JSON
/// at all (400) from one with a wrong field (422).
pub fn deserialize_with_pointer<T: serde::de::DeserializeOwned>(bytes: &[u8]) -> Result<T, WindowError> {
    let mut de = serde_json::Deserializer::from_slice(bytes);
    match serde_path_to_error::deserialize(&mut de) {
        Ok(value) => {
            de.end().map_err(|e| WindowError::Malformed(e.to_string()))?;
            Ok(value)
        }
        Err(e) => {
            if let Err(syntax) = serde_json::from_slice::<serde::de::IgnoredAny>(bytes) {
                return Err(WindowError::Malformed(syntax.to_string()));
            }
            // Every body here is an object; serde would read an array as one, field by field.
            if bytes.trim_ascii_start().starts_with(b"[") {
                return Err(WindowError::single("", "wrong_type", "the body must be a JSON object, not an array"));
            }
            Err(classify(e))
        }
    }
}

/// [`deserialize_with_pointer`] for JSON already read into a value (a Bundle put together from
/// a CDS call's prefetch): refusals name the field by its JSON pointer.
pub fn deserialize_value_with_pointer<T: serde::de::DeserializeOwned>(
    value: serde_json::Value,
) -> Result<T, WindowError> {
    if value.is_array() {
        return Err(WindowError::single("", "wrong_type", "the body must be a JSON object, not an array"));
    }
    serde_path_to_error::deserialize(value).map_err(classify)
}

/// What serde calls a type, in the words of the JSON a user sent.
fn json_kind(serde_words: &str) -> String {
    let w = serde_words.trim().trim_matches('`');
    let first = w.split([' ', '`']).next().unwrap_or(w);
    match first {
        "f64" | "f32" | "i64" | "i32" | "u64" | "u32" | "usize" | "u8" | "integer" | "floating" => "a number".into(),
        "string" | "char" => "a string".into(),
        "boolean" => "true or false".into(),
        "map" => "an object".into(),
        "sequence" => "an array".into(),
        "null" | "unit" => "null".into(),
        "struct" if w.contains("TargetRequest") => "an object with \"low\" and \"high\" (mg/dL)".into(),
        "struct" => "an object".into(),
        "a" | "an" => {
            let rest = w.split_once(' ').map_or(w, |(_, r)| r);
            match rest {
                "sequence" => "an array".into(),
                "map" => "an object".into(),
                "boolean" => "true or false".into(),
                "borrowed string" | "string" => "a string".into(),
                _ => w.into(),
            }
        }
        _ => w.replace('`', "\""),
    }
}

/// A serde data error as a sentence about the field at `field` (empty for the whole body).
fn humanize(message: &str, field: &str) -> String {
    let what = if field.is_empty() { "the body".to_string() } else { field.to_string() };
    if let Some(rest) = message.strip_prefix("invalid type: ")
        && let Some((got, want)) = rest.split_once(", expected ")
    {
        return format!("{what} must be {}, not {}", json_kind(want), json_kind(got));
    }
    if message.starts_with("invalid length") {
        return format!("{what} must be a JSON object, not an array");
    }
    if let Some(rest) = message.strip_prefix("unknown variant `") {
        let got = rest.split('`').next().unwrap_or("");
        let allowed = rest.split_once("expected ").map_or(String::new(), |(_, a)| a.replace('`', "\""));
        return format!("{what} must be {allowed}, not \"{got}\"");
    }
    if let Some(rest) = message.strip_prefix("missing field `") {
        return format!("{} is required", rest.split('`').next().unwrap_or(""));
    }
    if let Some(rest) = message.strip_prefix("unknown field `") {
        let name = rest.split('`').next().unwrap_or("");
        let allowed = rest.split_once("expected ").map_or(String::new(), |(_, a)| a.replace('`', ""));
        return format!("{name} is not a field here (misspelt?); the fields are {allowed}");
    }
    format!("{what} is not valid here")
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
            let named = pointer(segments.iter().map(String::as_str)).trim_start_matches('/').to_string();
            let human = humanize(&message, &named);
            // serde_path_to_error already names an unknown field in the path; a missing one not.
            if let Some(f) = field
                && segments.last() != Some(&f)
            {
                segments.push(f);
            }
            WindowError::single(pointer(segments.iter().map(String::as_str)), code, human)
        }
        _ => WindowError::Malformed(text),
    }
}

/// Collects every issue of a request, then builds the window if there were none.
struct Validator {
    issues: Vec<FieldIssue>,
    /// Pairs of insulin or nutrition records at one time with different values (S17): the
    /// list, and the places of the earlier and the later record.
    simultaneous: Vec<(&'static str, usize, usize)>,
}

/// A record list's validated times: hours on the window's axis, `None` where invalid.
type Hours = Vec<Option<f64>>;

impl Validator {
    fn issue(&mut self, pointer: String, code: &'static str, message: impl Into<String>) {
        self.issues.push(FieldIssue { pointer, code, message: message.into() });
    }

    fn window(mut self, req: WindowRequest, protocols: &impl KnownProtocols) -> Result<Window, WindowError> {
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
        if !protocols.knows(&req.protocol) {
            let known = protocols.known().join(", ");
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
        // Readings at one time are merged below (S6); a repeated rate record is a duplicate; a
        // planned nutrition change may lie ahead (S3).
        let g_hours =
            self.list_times("glucose", req.glucose.iter().map(|r| r.time.as_str()), decision, &|_, _| true, &|_| 0.0);
        // Identical records: the same numbers as sent (an exact repeat, not a near one).
        let same = |x: f64, y: f64| x.to_bits() == y.to_bits();
        let same_rate = |a: usize, b: usize| same(req.insulin[a].rate_u_per_h, req.insulin[b].rate_u_per_h);
        let i_hours =
            self.list_times("insulin", req.insulin.iter().map(|r| r.time.as_str()), decision, &same_rate, &|_| 0.0);
        let same_feed = |a: usize, b: usize| {
            let (x, y) = (&req.nutrition[a], &req.nutrition[b]);
            same(x.rate_ml_per_h, y.rate_ml_per_h)
                && x.carbs_g_per_l.map(f64::to_bits) == y.carbs_g_per_l.map(f64::to_bits)
                && x.planned == y.planned
        };
        let planned_ahead = |k: usize| if req.nutrition[k].planned { PLANNED_NUTRITION_AHEAD_H } else { 0.0 };
        let n_hours = self.list_times(
            "nutrition",
            req.nutrition.iter().map(|r| r.time.as_str()),
            decision,
            &same_feed,
            &planned_ahead,
        );
        let insulin_boluses = self.boluses(&req.insulin_boluses, decision);
        let subcutaneous_insulin = self.subcutaneous(&req.subcutaneous_insulin, decision);
        for (k, c) in req.conditions.iter().enumerate() {
            self.issue(
                format!("/conditions/{k}"),
                "unsupported_condition",
                format!(
                    "the patient has {}: neither the chart nor the model is written for it; use the ward's {} protocol",
                    c.words(),
                    c.protocol()
                ),
            );
        }

        let unit_suspects = self.implausible_units(&req.glucose);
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
                && !unit_suspects.contains(&k)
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
        let dextrose = self.dextrose(&req.dextrose, decision);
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
        let (glucose, merged_readings) = Self::merge_readings(glucose);
        let glucose_unit_sent = match req.glucose.last().map(|r| r.unit.as_str()) {
            Some("mmol/L") => GlucoseUnit::MmolL,
            _ => GlucoseUnit::MgDl,
        };
        // Records that cannot be right are left out of every input, and named.
        let doubted = implausible_records(&req, &i_hours, &n_hours, &dextrose);
        let (i_kept, insulin_kept): (Vec<f64>, Vec<f64>) = (0..i_hours.len())
            .filter(|&k| !doubted.insulin[k])
            .map(|k| (i_hours[k], req.insulin[k].rate_u_per_h))
            .unzip();
        let (n_kept, feeds_kept): (Vec<f64>, Vec<&NutritionRecord>) =
            (0..n_hours.len()).filter(|&k| !doubted.nutrition[k]).map(|k| (n_hours[k], &req.nutrition[k])).unzip();
        let dextrose: Vec<DextroseInput> =
            dextrose.into_iter().zip(&doubted.dextrose).filter(|(_, bad)| !**bad).map(|(d, _)| d).collect();
        let implausible_records = doubted.records;
        let insulin = step_function(&i_kept, insulin_kept.into_iter());
        let feed = step_function(&n_kept, feeds_kept.iter().map(|r| r.rate_ml_per_h));
        let nutrition = step_function(
            &n_kept,
            feeds_kept.iter().map(|r| {
                units::nutrition_mg_dl_per_h(
                    r.rate_ml_per_h,
                    r.carbs_g_per_l.unwrap_or(DEFAULT_CARBS_G_PER_L),
                    weight_kg,
                )
            }),
        );
        let nutrition_routes = n_kept.iter().zip(&feeds_kept).map(|(&t, r)| (t, r.route.unwrap_or_default())).collect();
        let dextrose_infusion_ends_h =
            dextrose.iter().filter(|d| !d.bolus && d.end_h.is_finite()).map(|d| d.end_h).collect();
        let mut nutrition = nutrition;
        let mut sustained = nutrition.clone();
        for d in &dextrose {
            // Glucose input as the feeds are: mg/dL per hour in the glucose volume.
            let per_h = units::dextrose_rise_mg_dl(d.grams_per_h, weight_kg);
            nutrition.add_between(d.start_h, d.end_h, per_h);
            if !d.bolus {
                sustained.add_between(d.start_h, d.end_h, per_h);
            }
        }
        let dextrose_given_h = dextrose.iter().map(|d| d.given_h).collect();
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
        // Runs of records at one time (three at one minute are one run).
        let mut runs: Vec<(&'static str, usize, usize)> = Vec::new();
        for &(list, earlier, later) in &self.simultaneous {
            match runs.last_mut() {
                Some(run) if run.0 == list && run.2 == earlier => run.2 = later,
                _ => runs.push((list, earlier, later)),
            }
        }
        for (list, first, last) in runs {
            let (time, values, unit): (&str, Vec<f64>, &str) = match list {
                "insulin" => {
                    (&req.insulin[last].time, (first..=last).map(|k| req.insulin[k].rate_u_per_h).collect(), "U/h")
                }
                _ => (
                    &req.nutrition[last].time,
                    (first..=last).map(|k| req.nutrition[k].rate_ml_per_h).collect(),
                    "mL/h",
                ),
            };
            let taken = values[values.len() - 1];
            let others: Vec<String> = values[..values.len() - 1].iter().map(|v| format!("{v} {unit}")).collect();
            warnings.push(Warning {
                code: "simultaneous_records",
                message: format!(
                    "{} {list} records at {time} with different values: the last in the list, {taken} {unit}, is taken; {} left out",
                    values.len(),
                    others.join(" and "),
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
            sustained_nutrition_mg_dl_per_h: sustained,
            insulin_boluses,
            subcutaneous_insulin,
            dextrose_given_h,
            merged_readings,
            glucose_unit_sent,
            implausible_records,
            nutrition_routes,
            dextrose_infusion_ends_h,
            warnings,
        })
    }

    /// Glucose values whose label looks wrong (see [`UnitCheck`]): one issue per finding, and
    /// the indices it covers (they get no separate range issue).
    fn implausible_units(&mut self, glucose: &[GlucoseRecord]) -> Vec<usize> {
        let mut covered = Vec::new();
        for check in [UnitCheck::MMOL_LABELLED_MG_DL, UnitCheck::MG_DL_LABELLED_MMOL] {
            let labelled: Vec<(usize, f64)> = glucose
                .iter()
                .enumerate()
                .filter(|(_, r)| r.unit == check.label && r.value.is_finite() && r.value >= 0.0)
                .map(|(k, r)| (k, r.value))
                .collect();
            if labelled.is_empty() {
                continue;
            }
            let all = labelled.iter().all(|&(_, v)| check.all_suspect(v));
            let hits: Vec<(usize, f64)> = if all {
                labelled.clone()
            } else {
                labelled.iter().copied().filter(|&(_, v)| check.mixed_suspect(v)).collect()
            };
            let Some(&(first, _)) = hits.first() else { continue };
            let (lo, hi) = hits.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &(_, v)| (a.min(v), b.max(v)));
            let span = if hits.len() == 1 { format!("{lo}") } else { format!("{lo}-{hi}") };
            let message = if all {
                format!(
                    "{} glucose value(s) labelled {} ({span}) are not plausible in {} but are in {}; if they are {}, send \"unit\": \"{}\"",
                    hits.len(),
                    check.label,
                    check.label,
                    check.other,
                    check.other,
                    check.other
                )
            } else {
                format!(
                    "units look mixed: {} glucose value(s) labelled {} ({span}) read like {} beside others that read like {}; send each value with its own unit",
                    hits.len(),
                    check.label,
                    check.other,
                    check.label
                )
            };
            self.issue(format!("/glucose/{first}/unit"), check.code, message);
            covered.extend(hits.iter().map(|&(k, _)| k));
        }
        covered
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

    /// Each record's time on the window's axis, checked for offsets, order and the decision
    /// time. Two records at one time are refused unless `same_time_ok(k - 1, k)` (readings are
    /// merged later, S6; an identical rate record is a duplicate); record `k` may lie up to
    /// `ahead_ok_h(k)` hours after the decision (a planned nutrition change, S3).
    fn list_times<'a>(
        &mut self,
        list: &'static str,
        times: impl ExactSizeIterator<Item = &'a str>,
        decision: Option<OffsetDateTime>,
        same_time_ok: &dyn Fn(usize, usize) -> bool,
        ahead_ok_h: &dyn Fn(usize) -> f64,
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
                } else if t == p && !same_time_ok(k - 1, k) {
                    // Two rates charted at one time: the later in the list is the charting
                    // order's last word; the other is named, and the window is advised (S17).
                    self.simultaneous.push((list, k - 1, k));
                }
            }
            previous = Some(t);
            let Some(d) = decision else {
                out.push(None);
                continue;
            };
            let ahead_h = (t - d).as_seconds_f64() / 3600.0;
            let allowed_h = ahead_ok_h(k);
            if ahead_h > allowed_h {
                if allowed_h > 0.0 {
                    self.issue(
                        at,
                        "planned_too_far_ahead",
                        format!(
                            "a planned {list} change may lie at most {PLANNED_NUTRITION_AHEAD_H:.0} h after decision_time"
                        ),
                    );
                } else {
                    self.issue(at, "after_decision_time", format!("{list} record after decision_time"));
                }
            }
            out.push(Some(ahead_h));
        }
        out
    }

    /// The glucose readings, sorted, with those at one minute kept as one (S6): identical ones
    /// merged, different ones averaged, each group recorded.
    fn merge_readings(readings: Vec<Observation>) -> (Vec<Observation>, Vec<MergedReadings>) {
        let mut kept: Vec<Observation> = Vec::with_capacity(readings.len());
        let mut groups: Vec<MergedReadings> = Vec::new();
        let mut current: Vec<f64> = Vec::new();
        let mut close = |kept: &mut Vec<Observation>, current: &mut Vec<f64>| {
            if current.len() > 1
                && let Some(last) = kept.last_mut()
            {
                last.glucose_mg_dl = current.iter().sum::<f64>() / current.len() as f64;
                groups.push(MergedReadings { t_h: last.t_h, values_mg_dl: std::mem::take(current) });
            }
            current.clear();
        };
        for o in readings {
            match kept.last() {
                Some(first) if o.t_h - first.t_h < SAME_MINUTE_H - 1e-9 => current.push(o.glucose_mg_dl),
                _ => {
                    close(&mut kept, &mut current);
                    kept.push(o);
                    current.push(o.glucose_mg_dl);
                }
            }
        }
        close(&mut kept, &mut current);
        (kept, groups)
    }

    /// A list of insulin doses on the window's axis, each time and dose checked: the index,
    /// the hours and the units of each dose with a valid time.
    fn doses<'a>(
        &mut self,
        list: &'static str,
        what: &str,
        records: impl ExactSizeIterator<Item = (&'a str, f64)> + Clone,
        (lo, hi): (f64, f64),
        decision: Option<OffsetDateTime>,
    ) -> Vec<(usize, f64, f64)> {
        let times = self.list_times(list, records.clone().map(|r| r.0), decision, &|_, _| true, &|_| 0.0);
        let mut out = Vec::new();
        for (k, ((_, units), t)) in records.zip(&times).enumerate() {
            let at = format!("/{list}/{k}/units");
            if self.finite_nonneg(at.clone(), units) && !(units > lo && units <= hi) {
                self.issue(at, "out_of_range", format!("{what} of {units} U is outside 0-{hi} U (above 0)"));
            }
            if let Some(t_h) = *t {
                out.push((k, t_h, units));
            }
        }
        out
    }

    /// The IV insulin boluses on the window's axis, each checked.
    fn boluses(&mut self, records: &[BolusRecord], decision: Option<OffsetDateTime>) -> Vec<Bolus> {
        let doses = records.iter().map(|r| (r.time.as_str(), r.units));
        self.doses("insulin_boluses", "an IV insulin bolus", doses, INSULIN_BOLUS_RANGE_U, decision)
            .into_iter()
            .map(|(_, t_h, units)| Bolus { t_h, units })
            .collect()
    }

    /// The subcutaneous doses on the window's axis, each checked.
    fn subcutaneous(
        &mut self,
        records: &[SubcutaneousRecord],
        decision: Option<OffsetDateTime>,
    ) -> Vec<SubcutaneousDose> {
        let doses = records.iter().map(|r| (r.time.as_str(), r.units));
        self.doses("subcutaneous_insulin", "a subcutaneous dose", doses, SUBCUTANEOUS_RANGE_U, decision)
            .into_iter()
            .map(|(k, t_h, units)| SubcutaneousDose { t_h, units, kind: records[k].kind })
            .collect()
    }

    /// The dextrose records as glucose input on the window's axis: a bolus becomes its grams
    /// over [`DEXTROSE_BOLUS_SPREAD_H`], an infusion its rate from start to end (or on past the
    /// decision while it runs).
    fn dextrose(&mut self, records: &[DextroseRecord], decision: Option<OffsetDateTime>) -> Vec<DextroseInput> {
        if records.len() > MAX_RECORDS_PER_LIST {
            self.issue(
                "/dextrose".into(),
                "too_many_records",
                format!("more than {MAX_RECORDS_PER_LIST} dextrose records"),
            );
            return Vec::new();
        }
        let mut out = Vec::new();
        for (k, r) in records.iter().enumerate() {
            let at = |field: &str| format!("/dextrose/{k}/{field}");
            let hours = |v: &mut Self, field: &str, text: &str| -> Option<f64> {
                let t = v.time(at(field), text)?;
                let d = decision?;
                if t > d {
                    v.issue(at(field), "after_decision_time", "dextrose record after decision_time");
                    return None;
                }
                Some((t - d).as_seconds_f64() / 3600.0)
            };
            match (r, r.time.as_deref(), r.grams, r.start.as_deref(), r.grams_per_h) {
                (DextroseRecord { end: None, .. }, Some(time), Some(g), None, None) => {
                    if self.finite_nonneg(at("grams"), g) && !(g > DEXTROSE_BOLUS_RANGE_G.0 && g <= DEXTROSE_BOLUS_RANGE_G.1) {
                        self.issue(at("grams"), "out_of_range", format!("a dextrose bolus of {g} g is outside 0-{} g (above 0)", DEXTROSE_BOLUS_RANGE_G.1));
                    }
                    if let Some(t) = hours(self, "time", time) {
                        // A bolus at the decision itself is spread over the minute before it.
                        let start_h = t.min(-DEXTROSE_BOLUS_SPREAD_H);
                        out.push(DextroseInput { start_h, end_h: start_h + DEXTROSE_BOLUS_SPREAD_H, grams_per_h: g / DEXTROSE_BOLUS_SPREAD_H, given_h: t, bolus: true });
                    }
                }
                (_, None, None, Some(start), Some(rate)) => {
                    let (lo, hi) = DEXTROSE_INFUSION_RANGE_G_PER_H;
                    if self.finite_nonneg(at("grams_per_h"), rate) && !(rate > lo && rate <= hi) {
                        self.issue(at("grams_per_h"), "out_of_range", format!("a dextrose infusion of {rate} g/h is outside 0-{hi} g/h (above 0)"));
                    }
                    let s = hours(self, "start", start);
                    let e = match r.end.as_deref() {
                        Some(end) => hours(self, "end", end).map(Some),
                        None => Some(None),
                    };
                    if let (Some(s), Some(e)) = (s, e) {
                        if e.is_some_and(|e| e < s) {
                            self.issue(at("end"), "end_before_start", "the infusion ends before it starts");
                        } else {
                            out.push(DextroseInput { start_h: s, end_h: e.unwrap_or(f64::INFINITY), grams_per_h: rate, given_h: s, bolus: false });
                        }
                    }
                }
                _ => self.issue(
                    format!("/dextrose/{k}"),
                    "dextrose_shape",
                    "a dextrose record is either a bolus (time and grams) or an infusion (start, grams_per_h and, once stopped, end)",
                ),
            }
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

/// How glucose labelled in one unit can be told to be in the other. A whole window of values
/// that are implausible in their unit but plausible in the other is refused; in a window whose
/// other values fit the label, only values that are outside the accepted range *and* plausible
/// in the other unit are named, as mixed units. A single genuine low of 30 mg/dL among normal
/// values is therefore still advised on; eleven values of 11-16 "mg/dL" are not.
struct UnitCheck {
    label: &'static str,
    other: &'static str,
    code: &'static str,
    /// A whole window of values in this range is not plausible BG in its label's unit but is
    /// in the other's.
    all_within: (f64, f64),
    /// Among plausible values: outside the accepted range but plausible in the other unit.
    mixed: (f64, f64),
    /// True for mg/dL-labelled checks (suspect when low), false for mmol/L ones (when high).
    low: bool,
}

impl UnitCheck {
    /// mg/dL-labelled values of mmol/L size: a whole window under 40 mg/dL (2.2 mmol/L) is not
    /// a survivable 24 h; values from 1 to under 10 mg/dL beside normal ones read as mmol/L.
    const MMOL_LABELLED_MG_DL: UnitCheck = UnitCheck {
        label: "mg/dL",
        other: "mmol/L",
        code: "likely_mmol_per_l",
        all_within: (1.0, 40.0),
        mixed: (1.0, GLUCOSE_RANGE_MG_DL.0),
        low: true,
    };
    /// mmol/L-labelled values of mg/dL size: a whole window over 35 mmol/L (630 mg/dL), or a
    /// value beyond the accepted range that is a plausible mg/dL value.
    const MG_DL_LABELLED_MMOL: UnitCheck = UnitCheck {
        label: "mmol/L",
        other: "mg/dL",
        code: "likely_mg_per_dl",
        all_within: (35.0, GLUCOSE_RANGE_MG_DL.1),
        mixed: (GLUCOSE_RANGE_MG_DL.1 / units::MG_DL_PER_MMOL_L, GLUCOSE_RANGE_MG_DL.1),
        low: false,
    };

    fn all_suspect(&self, v: f64) -> bool {
        let (lo, hi) = self.all_within;
        if self.low { (lo..hi).contains(&v) } else { v > lo && v <= hi }
    }

    fn mixed_suspect(&self, v: f64) -> bool {
        let (lo, hi) = self.mixed;
        if self.low { (lo..hi).contains(&v) } else { v > lo && v <= hi }
    }
}

/// Dextrose as glucose input on the window's axis.
struct DextroseInput {
    start_h: f64,
    end_h: f64,
    grams_per_h: f64,
    /// When it was given as recorded (the bolus's time, the infusion's start).
    given_h: f64,
    /// A bolus (a one-minute pulse), not an infusion.
    bolus: bool,
}

/// The records that cannot be right, and which of each list's records they are.
struct Doubted {
    records: Vec<ImplausibleRecord>,
    insulin: Vec<bool>,
    nutrition: Vec<bool>,
    dextrose: Vec<bool>,
}

/// The records that cannot be right: an insulin rate above the service's cap, or more than
/// [`IMPLAUSIBLE_RATE_FACTOR`] times the highest other rate in the window and above
/// [`IMPLAUSIBLE_RATE_ABOVE_U_PER_H`]; a nutrition rate above [`IMPLAUSIBLE_FEED_ABOVE_ML_PER_H`];
/// a dextrose infusion above [`IMPLAUSIBLE_DEXTROSE_ABOVE_G_PER_H`]. Only records that give a rate
/// inside the window count (the last one before its start gives the rate at the start). One pass
/// over each list.
fn implausible_records(req: &WindowRequest, i_hours: &[f64], n_hours: &[f64], dextrose: &[DextroseInput]) -> Doubted {
    let in_force =
        |hours: &[f64], k: usize| hours[k] >= -WINDOW_H || hours.get(k + 1).is_none_or(|&next| next > -WINDOW_H);
    let counted: Vec<bool> = (0..i_hours.len()).map(|k| in_force(i_hours, k)).collect();
    // The highest rate and the highest of the others: each record's "highest other" is the
    // second when it is the only one at the top, else the first.
    let (mut top, mut tops, mut second) = (0.0_f64, 0usize, 0.0_f64);
    for v in req.insulin.iter().zip(&counted).filter(|(_, c)| **c).map(|(r, _)| r.rate_u_per_h) {
        if v > top {
            (second, top, tops) = (top, v, 1);
        } else if v.to_bits() == top.to_bits() {
            tops += 1;
        } else {
            second = second.max(v);
        }
    }
    let insulin: Vec<bool> = req
        .insulin
        .iter()
        .enumerate()
        .map(|(k, rec)| {
            let r = rec.rate_u_per_h;
            let highest_other = if r.to_bits() == top.to_bits() && tops == 1 { second } else { top };
            counted[k]
                && (r > units::MAX_RATE_U_PER_H + 1e-9
                    || (r > IMPLAUSIBLE_RATE_ABOVE_U_PER_H && r > IMPLAUSIBLE_RATE_FACTOR * highest_other + 1e-9))
        })
        .collect();
    let highest_plausible = req
        .insulin
        .iter()
        .enumerate()
        .filter(|&(k, _)| counted[k] && !insulin[k])
        .map(|(_, r)| r.rate_u_per_h)
        .fold(0.0, f64::max);
    let record =
        |kind, value, t_h| ImplausibleRecord { kind, value, t_h, highest_plausible_u_per_h: highest_plausible };
    let nutrition: Vec<bool> = (0..n_hours.len())
        .map(|k| in_force(n_hours, k) && req.nutrition[k].rate_ml_per_h > IMPLAUSIBLE_FEED_ABOVE_ML_PER_H)
        .collect();
    let dextrose_doubted: Vec<bool> =
        dextrose.iter().map(|d| !d.bolus && d.grams_per_h > IMPLAUSIBLE_DEXTROSE_ABOVE_G_PER_H).collect();
    let mut records: Vec<ImplausibleRecord> = (0..insulin.len())
        .filter(|&k| insulin[k])
        .map(|k| record(RecordKind::InsulinRate, req.insulin[k].rate_u_per_h, i_hours[k]))
        .collect();
    records.extend(
        (0..nutrition.len())
            .filter(|&k| nutrition[k])
            .map(|k| record(RecordKind::NutritionRate, req.nutrition[k].rate_ml_per_h, n_hours[k])),
    );
    records.extend(
        dextrose
            .iter()
            .zip(&dextrose_doubted)
            .filter(|(_, bad)| **bad)
            .map(|(d, _)| record(RecordKind::DextroseRate, d.grams_per_h, d.start_h)),
    );
    Doubted { records, insulin, nutrition, dextrose: dextrose_doubted }
}

/// A step function on the window's axis from records at `hours`: the last record before the
/// window's start gives the rate in force at the start (0 if none).
fn step_function(hours: &[f64], values: impl Iterator<Item = f64>) -> StepFunction {
    let mut f = StepFunction::constant(0.0);
    for (&t, v) in hours.iter().zip(values) {
        if t < -WINDOW_H {
            f.initial = v;
        } else if let Some(last) = f.changes.last_mut().filter(|last| (last.0 - t).abs() < 1e-12) {
            // A record at the time of the one before: the later in the list is taken (S17).
            last.1 = v;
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
