//! The retrospective data: one long CSV (or JSON Lines) of BG, insulin and feed records
//! (`spec/retrospective.md` section 1), read as a stream and validated row by row.
//!
//! Every bad row is reported with its line number and the reason, and left out; a unit is never
//! guessed. Rows may come in any order and patients may be interleaved: records are grouped by
//! patient and sorted by time after reading. Two records of one kind at the same instant for
//! one patient are ambiguous, and the later one in the file is refused.

use std::collections::BTreeMap;
use std::io::BufRead;

use serde::{Deserialize, Serialize};
use time::OffsetDateTime;
use time::format_description::well_known::Rfc3339;

use crate::units::MG_DL_PER_MMOL_L;
use crate::window::{
    CARBS_RANGE_G_PER_L, FEED_RANGE_ML_PER_H, GLUCOSE_RANGE_MG_DL, INSULIN_RANGE_U_PER_H, MAX_PATIENT_ID_LEN,
};

/// What a record is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RecordKind {
    /// A BG measurement (mg/dL after conversion).
    Bg,
    /// A new IV insulin rate (U/h).
    Insulin,
    /// A new feed rate (mL/h).
    Feed,
}

/// A validated record.
#[derive(Debug, Clone, PartialEq)]
pub struct Record {
    /// Opaque patient id.
    pub patient_id: String,
    /// When.
    pub time: OffsetDateTime,
    /// What.
    pub kind: RecordKind,
    /// mg/dL, U/h or mL/h.
    pub value: f64,
    /// Feed rows: the formula's carbohydrate (g/L), if given.
    pub carbs_g_per_l: Option<f64>,
    /// Line in the file (1 is the header for CSV).
    pub line: usize,
}

/// A refused row.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct RowError {
    /// Line in the file.
    pub line: usize,
    /// Why.
    pub reason: String,
}

/// One patient's records, sorted by time within each kind.
#[derive(Debug, Clone, PartialEq)]
pub struct PatientRecords {
    /// Opaque id.
    pub patient_id: String,
    /// BG (mg/dL), by time.
    pub glucose: Vec<(OffsetDateTime, f64)>,
    /// Insulin rate changes (U/h), by time.
    pub insulin: Vec<(OffsetDateTime, f64)>,
    /// Feed rate changes (mL/h, carbs g/L), by time.
    pub feed: Vec<(OffsetDateTime, f64, Option<f64>)>,
}

/// What loading gave.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Loaded {
    /// Patients, by id.
    pub patients: Vec<PatientRecords>,
    /// Refused rows, by line.
    pub rejected: Vec<RowError>,
    /// Data rows read.
    pub rows: usize,
}

/// A row as it stands in the file, before validation.
#[derive(Debug, Deserialize)]
struct RawRow {
    patient_id: Option<String>,
    time: Option<String>,
    kind: Option<String>,
    value: Option<String>,
    unit: Option<String>,
    #[serde(default)]
    carbs_g_per_l: Option<String>,
}

/// Validates one row.
fn validate(raw: RawRow, line: usize) -> Result<Record, String> {
    let field = |v: Option<String>, name: &str| {
        v.map(|s| s.trim().to_string()).filter(|s| !s.is_empty()).ok_or(format!("{name} is missing"))
    };
    let patient_id = field(raw.patient_id, "patient_id")?;
    if patient_id.chars().count() > MAX_PATIENT_ID_LEN || patient_id.chars().any(char::is_control) {
        return Err(format!("patient_id must be 1-{MAX_PATIENT_ID_LEN} characters without control characters"));
    }
    let time_text = field(raw.time, "time")?;
    let time = OffsetDateTime::parse(&time_text, &Rfc3339)
        .map_err(|_| format!("bad time {time_text:?}: an RFC 3339 timestamp with an offset is needed"))?;
    let kind_text = field(raw.kind, "kind")?;
    let kind = match kind_text.as_str() {
        "bg" => RecordKind::Bg,
        "insulin" => RecordKind::Insulin,
        "feed" => RecordKind::Feed,
        other => return Err(format!("unknown kind {other:?} (bg, insulin or feed)")),
    };
    let value_text = field(raw.value, "value")?;
    let value: f64 = value_text.parse().map_err(|_| format!("value {value_text:?} is not a number"))?;
    if !value.is_finite() {
        return Err(format!("value {value_text:?} is not finite"));
    }
    if value < 0.0 {
        return Err(format!("value {value} is negative"));
    }
    let unit = field(raw.unit, "unit")?;
    let carbs = raw.carbs_g_per_l.map(|s| s.trim().to_string()).filter(|s| !s.is_empty());
    if carbs.is_some() && kind != RecordKind::Feed {
        return Err("carbs_g_per_l belongs on feed rows only".into());
    }
    let in_range = |v: f64, (lo, hi): (f64, f64), what: &str| {
        if (lo..=hi).contains(&v) { Ok(v) } else { Err(format!("{what} {v} is outside {lo}-{hi}")) }
    };
    let value = match (kind, unit.as_str()) {
        (RecordKind::Bg, "mg/dL") => in_range(value, GLUCOSE_RANGE_MG_DL, "BG (mg/dL)")?,
        (RecordKind::Bg, "mmol/L") => in_range(value * MG_DL_PER_MMOL_L, GLUCOSE_RANGE_MG_DL, "BG (mg/dL)")?,
        (RecordKind::Insulin, "U/h") => in_range(value, INSULIN_RANGE_U_PER_H, "insulin rate (U/h)")?,
        (RecordKind::Feed, "mL/h") => in_range(value, FEED_RANGE_ML_PER_H, "feed rate (mL/h)")?,
        (k, u) => {
            let expected = match k {
                RecordKind::Bg => "mg/dL or mmol/L",
                RecordKind::Insulin => "U/h",
                RecordKind::Feed => "mL/h",
            };
            return Err(format!("unit {u:?} does not fit kind {kind_text:?} (expected {expected})"));
        }
    };
    let carbs_g_per_l = match carbs {
        None => None,
        Some(c) => {
            let v: f64 = c.parse().map_err(|_| format!("carbs_g_per_l {c:?} is not a number"))?;
            Some(
                in_range(v, CARBS_RANGE_G_PER_L, "carbs_g_per_l")
                    .map_err(|e| if v < 0.0 { format!("carbs_g_per_l {v} is negative") } else { e })?,
            )
        }
    };
    Ok(Record { patient_id, time, kind, value, carbs_g_per_l, line })
}

/// The columns a CSV file must have (`carbs_g_per_l` may be left out).
pub const REQUIRED_COLUMNS: [&str; 5] = ["patient_id", "time", "kind", "value", "unit"];

/// A CSV file whose header is not this format's: nothing in it can be read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "the CSV header lacks {missing:?}: a retrospective file needs the columns patient_id, time, kind, value, unit (and optionally carbs_g_per_l); its header reads {found:?}"
)]
pub struct HeaderError {
    /// Required columns not found.
    pub missing: Vec<&'static str>,
    /// The header as read.
    pub found: Vec<String>,
}

/// Reads the CSV form: a header naming the columns, then one record a line. A header without
/// the required columns is an error, not a file of refused rows.
pub fn read_csv(input: impl std::io::Read, mut progress: impl FnMut(usize)) -> Result<Loaded, HeaderError> {
    let mut reader = csv::ReaderBuilder::new().flexible(true).trim(csv::Trim::All).from_reader(input);
    let mut records = Vec::new();
    let mut rejected = Vec::new();
    let mut rows = 0;
    let found: Vec<String> = match reader.headers() {
        Ok(h) => h.iter().map(str::to_string).collect(),
        Err(_) => Vec::new(),
    };
    let missing: Vec<&'static str> = REQUIRED_COLUMNS.into_iter().filter(|c| !found.iter().any(|f| f == c)).collect();
    if !missing.is_empty() {
        return Err(HeaderError { missing, found });
    }
    for (k, result) in reader.deserialize::<RawRow>().enumerate() {
        rows += 1;
        let line = k + 2;
        match result.map_err(|e| format!("unreadable row: {e}")).and_then(|raw| validate(raw, line)) {
            Ok(r) => records.push(r),
            Err(reason) => rejected.push(RowError { line, reason }),
        }
        if rows % 100_000 == 0 {
            progress(rows);
        }
    }
    Ok(group(records, rejected, rows))
}

/// Reads the JSON Lines form: one object a line with the CSV's fields (`value` a number).
pub fn read_json_lines(input: impl BufRead, mut progress: impl FnMut(usize)) -> Loaded {
    let mut records = Vec::new();
    let mut rejected = Vec::new();
    let mut rows = 0;
    for (k, line) in input.lines().enumerate() {
        let line_no = k + 1;
        let Ok(text) = line else {
            rejected.push(RowError { line: line_no, reason: "not UTF-8".into() });
            continue;
        };
        if text.trim().is_empty() {
            continue;
        }
        rows += 1;
        let parsed: Result<serde_json::Map<String, serde_json::Value>, _> = serde_json::from_str(&text);
        let raw = parsed.map_err(|e| format!("not a JSON object: {e}")).map(|m| {
            let s = |k: &str| {
                m.get(k).map(|v| v.as_str().map_or_else(|| v.to_string(), str::to_string)).filter(|v| v != "null")
            };
            RawRow {
                patient_id: s("patient_id"),
                time: s("time"),
                kind: s("kind"),
                value: s("value"),
                unit: s("unit"),
                carbs_g_per_l: s("carbs_g_per_l"),
            }
        });
        match raw.and_then(|r| validate(r, line_no)) {
            Ok(r) => records.push(r),
            Err(reason) => rejected.push(RowError { line: line_no, reason }),
        }
        if rows % 100_000 == 0 {
            progress(rows);
        }
    }
    group(records, rejected, rows)
}

fn group(mut records: Vec<Record>, mut rejected: Vec<RowError>, rows: usize) -> Loaded {
    // Stable: same-instant records of one kind keep file order, so the later one is refused.
    records.sort_by(|a, b| (&a.patient_id, a.kind, a.time, a.line).cmp(&(&b.patient_id, b.kind, b.time, b.line)));
    let mut by_patient: BTreeMap<String, PatientRecords> = BTreeMap::new();
    let mut last: Option<(String, RecordKind, OffsetDateTime)> = None;
    for r in records {
        let key = (r.patient_id.clone(), r.kind, r.time);
        if last.as_ref() == Some(&key) {
            rejected.push(RowError {
                line: r.line,
                reason: format!("a second {:?} record for this patient at the same time", r.kind).to_lowercase(),
            });
            continue;
        }
        last = Some(key);
        let p = by_patient.entry(r.patient_id.clone()).or_insert_with(|| PatientRecords {
            patient_id: r.patient_id.clone(),
            glucose: Vec::new(),
            insulin: Vec::new(),
            feed: Vec::new(),
        });
        match r.kind {
            RecordKind::Bg => p.glucose.push((r.time, r.value)),
            RecordKind::Insulin => p.insulin.push((r.time, r.value)),
            RecordKind::Feed => p.feed.push((r.time, r.value, r.carbs_g_per_l)),
        }
    }
    rejected.sort_by_key(|e| e.line);
    Loaded { patients: by_patient.into_values().collect(), rejected, rows }
}

#[cfg(test)]
#[path = "loader_tests.rs"]
mod tests;
