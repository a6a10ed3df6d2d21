//! Why a window was refused: every offending field with its JSON pointer and a stable code.

use serde::Serialize;

/// One offending field.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct FieldIssue {
    /// JSON pointer (RFC 6901) of the field, e.g. `/glucose/3/unit`.
    pub pointer: String,
    /// Stable machine code, e.g. `unknown_unit`.
    pub code: &'static str,
    /// What is wrong, in words.
    pub message: String,
}

/// A refused window.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum WindowError {
    /// The body is not JSON at all (HTTP 400).
    #[error("malformed JSON: {0}")]
    Malformed(String),
    /// JSON, but not a valid window (HTTP 422), with every issue found.
    #[error("invalid window: {} issue(s), first at {}: {}", .0.len(), .0[0].pointer, .0[0].message)]
    Invalid(Vec<FieldIssue>),
}

impl WindowError {
    /// A refusal with a single issue.
    pub fn single(pointer: impl Into<String>, code: &'static str, message: impl Into<String>) -> Self {
        WindowError::Invalid(vec![FieldIssue { pointer: pointer.into(), code, message: message.into() }])
    }

    /// The issues (empty for malformed JSON).
    pub fn issues(&self) -> &[FieldIssue] {
        match self {
            WindowError::Malformed(_) => &[],
            WindowError::Invalid(issues) => issues,
        }
    }
}

/// Builds an RFC 6901 pointer from path segments.
pub fn pointer<'a>(segments: impl IntoIterator<Item = &'a str>) -> String {
    segments.into_iter().map(|s| format!("/{}", s.replace('~', "~0").replace('/', "~1"))).collect()
}
