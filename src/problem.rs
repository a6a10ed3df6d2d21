//! Problem details (RFC 9457): the one shape every refusal takes, on the command line and (in
//! the service) as `application/problem+json`.

use serde::Serialize;

use crate::window::{FieldIssue, WindowError};

/// A problem document.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Problem {
    /// URI reference naming the problem type.
    #[serde(rename = "type")]
    pub type_uri: String,
    /// Short summary of the type.
    pub title: String,
    /// HTTP status the problem maps to.
    pub status: u16,
    /// Stable machine code.
    pub code: String,
    /// This occurrence, in words.
    pub detail: String,
    /// Every offending field, for invalid input.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub errors: Vec<FieldIssue>,
}

impl Problem {
    /// A problem of the given status and code.
    pub fn new(status: u16, code: &str, title: &str, detail: impl Into<String>) -> Self {
        Problem {
            type_uri: format!("https://glycemic-cds.example/problems/{code}"),
            title: title.to_string(),
            status,
            code: code.to_string(),
            detail: detail.into(),
            errors: Vec::new(),
        }
    }
}

impl From<&WindowError> for Problem {
    fn from(e: &WindowError) -> Self {
        match e {
            WindowError::Malformed(detail) => {
                Problem::new(400, "malformed_json", "The body is not valid JSON", detail.clone())
            }
            WindowError::Invalid(issues) => Problem {
                errors: issues.clone(),
                ..Problem::new(422, "invalid_window", "The patient window is invalid", e.to_string())
            },
        }
    }
}
